"""The flight server's sans-I/O core: everything that happens in one 1 kHz tick.

Inputs arrive as bytes with their arrival time (`on_mocap`, `on_dac_sync`), operator requests
as (cmd, args) (`request`), and `tick(now)` advances the whole pipeline by one tick:

1. the UKF predicts to `now` with the wrench the actuators are believed to apply (the
   commanded wrench, delayed to the DAC cycle it was sent for plus the actuation delay) and
   applies the mocap poses that are due;
2. watchdogs (flight_server.core.watchdogs): DAC sync lost or restarted, mocap age, crash,
   geofence; they raise mode events, as does a tube exit;
3. the mode decides who commands: nothing on the ground, the geometric controller for
   takeoff, hover, landing, recovery and the baseline, the MLP policy (frame-aligned, tube
   monitored) for TRACKING with controller "nn"; the policy is shown the UKF's
   external-force estimate as a tilted gravity (flight_server.compensation); the
   controller runs at the feedback rate (zero-order hold between updates) while the
   estimator runs every tick; a primitive (`fly` from HOVER, flight_server.core.primitives)
   is flown translated to the hover point, the next queued one started from its end hover;
4. the wrench is allocated to four amplitudes (non-negative unit forces, tau_ext
   compensation, f2v, V_max clamp);
5. a DAC command for the next cycle whose send moment is still ahead (phase lock) is encoded
   (flight_server.core.commands);
6. a flight-log record of the tick is built (flight_server.core.report), and the /mocap and
   /dac messages of the poses accepted and the command sent since the last tick are handed
   over with it (`TickOutput.logs`).

The core never reads a clock or a file and never touches a socket: the same object runs in
the real-time service, in lockstep tests and in offline evaluation. Building it from config
files is flight_server.core.build's.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from flight_server.control import (
    AmplitudeAllocator,
    CompiledAllocator,
    CompiledGeometricController,
    CompiledPolicyRuntime,
    CompiledReferenceTrack,
    CompiledTubeMonitor,
    ControllerFileConfig,
    CPolicy,
    FloorTiltLimit,
    ForceCompensation,
    GeometricController,
    PolicyRuntime,
    PolicySlot,
    RateDivider,
    ReferenceTrack,
    TakeoffAnchor,
    ThrustGain,
    TubeMonitor,
    TubeStatus,
    hover_reference,
    landing_reference,
    takeoff_reference,
)
from flight_server.core.commands import DacSender
from flight_server.core.config import CoreConfig
from flight_server.core.library import ArtifactSources
from flight_server.core.modes import FLYING, Conditions, Event, Mode, ModeMachine, Transition
from flight_server.core.primitives import (
    Plan,
    Primitive,
    PrimitiveLibrary,
    handover_refusal,
)
from flight_server.core.report import (
    anchor_status,
    command_record,
    dac_status,
    estimate_status,
    floor_tilt_status,
    latency_status,
    library_changes,
    library_list,
    mocap_status,
    pose_record,
    queue_status,
    thrust_gain_status,
    tick_record,
)
from flight_server.core.requests import parse_fly
from flight_server.core.watchdogs import Watchdogs
from flight_server.estimator import CompiledUkf, Estimate, Ukf, UkfConfig
from flight_server.sync import MocapIngest, PhaseLock, PhaseLockConfig
from protocol import (
    DAC_TOPIC,
    MOCAP_TOPIC,
    ConfigError,
    DecodeError,
    PolicyArtifact,
    ReferenceArtifact,
    SyncGuard,
    decode_dac_sync,
    seal,
    unseal,
)
from realtime import RingStats
from robot_model import ActuatorBank, DacParams, RobotParams

READ_HORIZON_MAX_S = 0.005
"""s: a mocap read horizon older than this is ignored (the filter runs to the tick time)."""


@dataclass(frozen=True)
class TickOutput:
    """What one tick produced: `dac` the encoded DAC command to send now (or None),
    `record` one flight-log row (flat dict of numbers, short strings and lists), and `logs`
    the (topic, message) pairs of the other flight-log channels since the last tick: the
    poses accepted (/mocap) and the command sent (/dac)."""

    dac: bytes | None
    record: dict[str, Any]
    logs: tuple[tuple[str, dict[str, Any]], ...] = ()


@dataclass
class _Flight:
    """What the current mode is following: a reference track and, for TRACKING with the
    policy, its runtime and tube monitor. t0: core time at which the track's t = 0 is.
    t_end: s, track time at which TRACKING ends. primitive, offset (3,) m: the airborne part
    flown from a hover and its translation (None for a whole trajectory)."""

    track: ReferenceTrack | None = None
    t0: float = 0.0
    policy: PolicySlot | None = None
    tube: TubeMonitor | None = None
    controller: str = "baseline"
    hold: np.ndarray = field(default_factory=lambda: np.zeros(3))
    t_end: float = math.inf
    primitive: Primitive | None = None
    offset: np.ndarray | None = None


class FlightCore:
    """The 1 kHz core. Build it with `build_core(config_path)` or directly for lockstep.

    With `cfg.compiled` (the default) the UKF, the policy runtimes, the geometric controller,
    the tube monitors and the allocator are their compiled forms (CompiledUkf, ...: numba
    kernels, compiled or loaded from the cache here, before the first tick); without, the
    NumPy reference.
    """

    def __init__(
        self,
        cfg: CoreConfig,
        robot: RobotParams,
        bank: ActuatorBank,
        dac: DacParams,
        ukf_cfg: UkfConfig,
        ctrl_cfg: ControllerFileConfig,
        phase_cfg: PhaseLockConfig,
        references: dict[str, ReferenceArtifact] | None = None,
        policies: dict[str, PolicyArtifact] | None = None,
    ) -> None:
        self.cfg = cfg
        self.robot = robot
        self.bank = bank
        self.dac_params = dac
        self.ctrl_cfg = ctrl_cfg
        self.references = dict(references or {})
        self.policies = dict(policies or {})
        # the numba kernels are compiled (or loaded from their cache) here, before any tick
        self.ukf = (CompiledUkf if cfg.compiled else Ukf)(ukf_cfg, robot)
        self._policy_cls = CompiledPolicyRuntime if cfg.compiled else PolicyRuntime
        self.mocap = MocapIngest(cfg.body, frame_clock=cfg.frame_clock)
        self.phase = PhaseLock(phase_cfg)
        self.sync_guard = SyncGuard()
        self.modes = ModeMachine(0.0)
        self._tube_cls = CompiledTubeMonitor if cfg.compiled else TubeMonitor
        self._track_cls = CompiledReferenceTrack if cfg.compiled else ReferenceTrack
        self.geo = (CompiledGeometricController if cfg.compiled else GeometricController)(
            ctrl_cfg.geometric, robot, bank.f_max)
        self.alloc = (CompiledAllocator if cfg.compiled else AmplitudeAllocator)(
            bank, robot, torque_priority=ctrl_cfg.torque_priority)
        self.rate = RateDivider(cfg.feedback_rate_hz, round(cfg.tick_hz))
        self.comp = (ForceCompensation(robot.mass, robot.gravity,
                                       math.radians(ctrl_cfg.compensation_max_tilt_deg),
                                       ctrl_cfg.vertical_compensation)
                     if ctrl_cfg.force_compensation else None)
        self.thrust_gain = (ThrustGain(ctrl_cfg.thrust_gain_tau_s, cfg.tick_period,
                                       robot.weight)
                            if ctrl_cfg.thrust_gain_tau_s > 0.0 else None)
        self.anchor = (TakeoffAnchor(ctrl_cfg.anchor) if ctrl_cfg.anchor is not None
                       else None)
        self.floor_tilt = (FloorTiltLimit(ctrl_cfg.floor_tilt, robot.inertia)
                           if ctrl_cfg.floor_tilt is not None else None)
        self.flight = _Flight()
        self.u = np.zeros(3)  # commanded wrench (held between controller updates)
        self.amps = np.zeros(4)
        self.sender = DacSender(cfg, self.phase, bank, robot)
        self._last_sample_arrival: float | None = None
        self._sample_pending_send = False
        self.latency = RingStats(4096)
        self.events: list[dict[str, Any]] = []
        self._logs: list[tuple[str, dict[str, Any]]] = []
        self.counters = {"dac_sent": 0, "dac_decode_errors": 0, "tube_exits": 0,
                         "fallback_engaged": 0, "geofence": 0, "mocap_lost": 0,
                         "refused": 0, "ticks": 0, "dac_restarts": 0,
                         "dac_watchdog": 0, "dac_link": 0, "operator_lost": 0,
                         "dac_auth_rejected": 0, "dac_replayed": 0}
        self._landed_since: float | None = None
        self._last_tick: float | None = None
        self._acting_thrust = 0.0            # N, the thrust the UKF was told acts this tick
        self._mocap_read_until: float | None = None
        self._last_est: Estimate | None = None
        self._tube_status: TubeStatus | None = None
        self._ref_p: np.ndarray | None = None
        """The reference position (3,) m world this tick's control sampled, for the record."""
        self._flight_rate = cfg.feedback_rate_hz
        self.watchdogs = Watchdogs(cfg, self.mocap, self.phase, self.modes, self.counters,
                                   self._event)
        # built once: a library reference's track and its policy runtime and tube monitor
        # (the exported C policy where cfg.c_policy names one: each checked against its
        # artifact here, a ConfigError at start-up)
        self._c_libraries = cfg.c_policy.libraries()
        self._tracks, self._runtimes, self.library = self._built(self.references,
                                                                 self.policies)
        self.sources: ArtifactSources | None = None
        """Where `reload` reads the library from (set by build_core; None: no files)."""
        self._plan: Plan | None = None
        self.queue: deque[tuple[str, str, int]] = deque()
        """Primitives still to fly after the current one: (name, controller, rate Hz)."""

    def rebuilt(self, *, ukf: UkfConfig | None = None,
                ctrl: ControllerFileConfig | None = None) -> FlightCore:
        """A new core of the same configuration and library with another filter or
        controller configuration (for ablations); none of this core's state."""
        return FlightCore(self.cfg, self.robot, self.bank, self.dac_params,
                          ukf if ukf is not None else self.ukf.cfg,
                          ctrl if ctrl is not None else self.ctrl_cfg, self.phase.cfg,
                          self.references, self.policies)

    def _built(self, refs: dict[str, ReferenceArtifact], pols: dict[str, PolicyArtifact]
               ) -> tuple[dict[str, Any], dict[str, tuple[PolicySlot, TubeMonitor,
                                                         PolicyArtifact]], PrimitiveLibrary]:
        """(tracks, policy runtimes with their monitors, primitive library) of a library."""
        tracks: dict[str, Any] = {n: self._track_cls(r, self.robot) for n, r in refs.items()}
        c_runtimes = self.cfg.c_policy.runtimes(pols, self._c_libraries)
        runtimes: dict[str, tuple[PolicySlot, TubeMonitor, PolicyArtifact]] = {
            n: (c_runtimes[n] if n in c_runtimes else self._policy_cls(a),
                self._tube_cls.from_artifact(self.ctrl_cfg.tube, a), a)
            for n, a in pols.items()}
        return tracks, runtimes, PrimitiveLibrary(refs)

    def reload_refusal(self) -> str | None:
        """Why the library cannot be replaced now (None: it can): not while the actuators
        are or may soon be driven, nor with a primitive planned or queued."""
        mode = self.modes.mode
        if mode in FLYING or mode is Mode.ARMED:
            return f"reload refused in mode {self.modes.state}: land and disarm first"
        if self._plan is not None or self.queue:
            return "reload refused: primitives are still planned or queued"
        return None

    def reload(self, refs: dict[str, ReferenceArtifact], pols: dict[str, PolicyArtifact],
               now: float) -> tuple[bool, dict[str, Any] | str]:
        """Replace the library with `refs`, `pols` (read by the caller: the core does no
        I/O). Refused as `reload_refusal` says, or when a policy cannot be built (e.g. an
        exported C library that no longer matches its artifact): the old library stays."""
        why = self.reload_refusal()
        if why is not None:
            self.counters["refused"] += 1
            return False, why
        try:
            built = self._built(refs, pols)
        except (ConfigError, ValueError) as exc:
            self.counters["refused"] += 1
            return False, f"reload refused: {exc}"
        changes = library_changes(self.references, self.policies, refs, pols)
        self.references, self.policies = dict(refs), dict(pols)
        self._tracks, self._runtimes, self.library = built
        self.events.append({"t": now, "event": "reload", "from": str(self.modes.state),
                            "to": str(self.modes.state), **changes})
        return True, {**changes, "references": sorted(refs), "policies": sorted(pols)}

    @property
    def u_applied(self) -> np.ndarray:
        """[F, tau_x, tau_y] (3,) the UKF was told acts now (a copy)."""
        return self.sender.u_applied.copy()

    def applied_queue(self) -> list[tuple[float, np.ndarray]]:
        """Commanded wrenches not yet acting: (host time from which it acts, wrench (3,))."""
        return [(t, w.copy()) for t, w in self.sender.applied]

    # ------------------------------------------------------------------ inputs
    def on_mocap(self, data: bytes, t_arrival: float) -> None:
        """A Vicon datagram received at t_arrival (s, host monotonic)."""
        s = self.mocap.ingest(data, t_arrival)
        if s is None:
            return
        self._logs.append((MOCAP_TOPIC, pose_record(s, self.cfg.body)))
        reason = self.ukf.add_measurement(s.p, s.q, s.t)
        if reason is None:
            if self.floor_tilt is not None:
                self.floor_tilt.observe(s.t - self.ukf.cfg.latency_s, s.q)
            self._last_sample_arrival = s.t_arrival
            self._sample_pending_send = True

    def mocap_read_until(self, t: float) -> None:
        """Every mocap datagram that arrived before t (s, host monotonic) has been handed to
        `on_mocap`: the filter may run up to t (less its latency) without passing a pose still
        unread. Unset (lockstep, where datagrams are handed over as they arrive), the filter
        runs up to the tick time."""
        self._mocap_read_until = float(t)

    def on_dac_sync(self, data: bytes, t_arrival: float) -> None:
        """A DacSync datagram received at t_arrival (s, host monotonic). With a DAC link key
        (cfg.dac_key) it must be sealed (protocol.dac_auth) and new: a bad tag is counted in
        dac_auth_rejected, a replay in dac_replayed, and neither reaches the phase lock."""
        key = self.cfg.dac_key
        session = 0
        try:
            if key is not None:
                data, session = unseal(key, data)
            sync = decode_dac_sync(data)
        except DecodeError as exc:
            self.counters["dac_auth_rejected" if exc.reason == "unauthenticated"
                          else "dac_decode_errors"] += 1
            return
        if key is not None and self.sync_guard.check(session, sync.cycle) is not None:
            self.counters["dac_replayed"] += 1
            return
        self.phase.on_sync(sync, t_arrival)

    # ------------------------------------------------------------------ operator
    def flyable(self, controller: str) -> frozenset[str]:
        """Trajectory names that can be flown now with `controller`."""
        if controller == "nn":
            return frozenset(n for n in self.policies if n in self.references)
        return frozenset(self.references)

    def _conditions(self, est: Estimate, controller: str) -> Conditions:
        return Conditions(estimate_healthy=est.healthy, flyable=self.flyable(controller))

    def request(self, cmd: str, args: dict[str, Any], now: float) -> tuple[bool, dict | str]:
        """An operator request. Returns (True, result) or (False, reason). Every request
        but status, list and queue is the operator watchdog's heartbeat."""
        if cmd not in ("status", "list", "queue"):
            self.watchdogs.operator(now)
        if cmd == "heartbeat":
            return True, {"mode": str(self.modes.state),
                          "operator_timeout_s": self.cfg.operator_timeout}
        if cmd == "status":
            return True, self.status(now)
        if cmd == "queue":
            return True, queue_status(self.flight.primitive, self.queue)
        if cmd == "list":
            return True, library_list(self.references, self.policies)
        est = self._estimate(now)
        try:
            event = Event(cmd)
        except ValueError:
            return False, f"unknown command {cmd!r}"
        name: str | None = None
        names: tuple[str, ...] = ()
        controller = self.cfg.default_controller
        if event is Event.FLY:
            fly = parse_fly(args, controller, self.cfg.feedback_rate_hz, self.rate.base_hz)
            if isinstance(fly, str):
                return False, fly
            names, name, controller, flight_rate = fly.names, fly.name, fly.controller, \
                fly.rate_hz
            mode = self.modes.mode
            fl = self.flight
            airborne = mode is Mode.HOVER or (mode is Mode.TRACKING and fl.primitive is not None)
            why = None
            if len(names) > 1 and not airborne:
                why = "a sequence of primitives starts from HOVER (take off first)"
            elif airborne and est.healthy:   # else the mode machine gives the reason
                why = self.library.refusal(names, self.flyable(controller))
                # the whole sequence, from the hover point or the current primitive's start
                chain, hold = list(names), fl.hold
                if fl.primitive is not None and fl.offset is not None:
                    chain = [fl.primitive.name, *(n for n, _, _ in self.queue), *names]
                    hold = fl.primitive.p_start + fl.offset
                why = why or self.library.chain_refusal(
                    chain, hold, self.cfg.primitives, self.cfg.geofence_min,
                    self.cfg.geofence_max)
            if why is not None:
                self.counters["refused"] += 1
                return False, f"fly refused in mode {self.modes.state}: {why}"
            if mode is Mode.TRACKING and self.flight.primitive is not None:
                self.queue.extend((n, controller, flight_rate) for n in names)
                return True, queue_status(self.flight.primitive, self.queue)
            if mode is Mode.HOVER and name is not None and est.healthy \
                    and name in self.flyable(controller):
                plan = self._primitive_plan(name, controller, est, now)
                if isinstance(plan, str):
                    self.counters["refused"] += 1
                    return False, f"fly refused in mode {self.modes.state}: {plan}"
                self._plan = plan
            if isinstance(name, str) and name in self.references and est.healthy:
                start = self.references[name].x[0, 0:3]
                dist = float(np.linalg.norm(est.p - start))
                if self.modes.mode in (Mode.ARMED, Mode.LANDED) \
                        and dist > self.cfg.start_tolerance:
                    self.counters["refused"] += 1
                    return False, (f"fly refused in mode {self.modes.state}: robot is "
                                   f"{100 * dist:.1f} cm from the start of {name!r} "
                                   f"(tolerance {100 * self.cfg.start_tolerance:.1f} cm)")
        tr = self.modes.handle(event, self._conditions(est, controller), now, name)
        if not tr.accepted:
            self.counters["refused"] += 1
            self._plan = None
            return False, tr.reason
        if event is Event.FLY:
            # the feedback rate of this flight (the paper's rate experiment); the estimator
            # stays at the tick rate, the other modes at the configured rate
            self._flight_rate = flight_rate
        self._enter(tr, est, now, controller)
        if event is Event.FLY and tr.before.mode is Mode.HOVER:
            self.queue.extend((n, controller, flight_rate) for n in names[1:])
        return True, {"mode": str(self.modes.state), "from": str(tr.before)}

    # ------------------------------------------------------------------ primitives
    def _primitive_plan(self, name: str, controller: str, est: Estimate,
                        now: float) -> Plan | str:
        """The primitive `name` from the hover point, or why it cannot start now
        (PrimitiveLibrary.plan; with controller nn also handover_refusal)."""
        cfg = self.cfg
        plan = self.library.plan(name, cfg.primitives, cfg.geofence_min, cfg.geofence_max,
                                 now - self.flight.t0, self.flight.hold, est)
        if isinstance(plan, str) or controller != "nn":
            return plan
        policy, tube = self._runtime(name)
        why = handover_refusal(plan, policy, tube, self.comp, est, now)
        return plan if why is None else why

    def _next_in_queue(self, est: Estimate, now: float) -> None:
        """In HOVER with primitives queued: start the next one once it can start; after
        cfg.queue_wait s of hover without, refuse it and clear the queue."""
        name, controller, rate = self.queue[0]
        plan = self._primitive_plan(name, controller, est, now) if est.healthy \
            else "state estimate not healthy"
        if isinstance(plan, str):
            if now - self.flight.t0 < self.cfg.queue_wait:
                return
            self.counters["refused"] += 1
            self.queue.clear()
            st = str(self.modes.state)
            self.events.append({"t": now, "event": "fly", "from": st, "to": st,
                                "why": f"queued {name!r} refused: {plan}; queue cleared"})
            return
        self.queue.popleft()
        tr = self.modes.handle(Event.FLY, self._conditions(est, controller), now, name)
        if not tr.accepted:
            self.queue.clear()
            return
        self._flight_rate = rate
        self._plan = plan
        self._enter(tr, est, now, controller, "next in the queue")

    def _track(self, name: str) -> ReferenceTrack:
        """The library reference's track (built at start-up; on first use if added later)."""
        art = self.references[name]
        tr = self._tracks.get(name)
        if tr is None or tr.artifact is not art:
            tr = self._tracks[name] = self._track_cls(art, self.robot)
        return tr

    def _runtime(self, name: str) -> tuple[PolicySlot, TubeMonitor]:
        """The policy runtime and tube monitor of a trajectory (cached like `_track`): the
        exported C policy when the config names a library for it, else PolicyRuntime."""
        art = self.policies[name]
        rt = self._runtimes.get(name)
        if rt is None or rt[2] is not art:
            lib = self._c_libraries.get(name)
            policy: PolicySlot = (self._policy_cls(art) if lib is None
                                  else CPolicy(lib, art, self.cfg.c_policy.variant))
            rt = self._runtimes[name] = (policy,
                                         self._tube_cls.from_artifact(self.ctrl_cfg.tube, art), art)
        return rt[0], rt[1]

    # ------------------------------------------------------------------ mode entry
    def _event(self, event: Event, est: Estimate, now: float, why: str = "") -> bool:
        tr = self.modes.handle(event, self._conditions(est, self.flight.controller), now,
                               self.modes.state.trajectory)
        if tr.accepted:
            self._enter(tr, est, now, self.flight.controller, why)
        return tr.accepted

    def _enter(self, tr: Transition, est: Estimate, now: float, controller: str,
               why: str = "") -> None:
        mode = tr.after.mode
        self.events.append({"t": now, "event": tr.event.value, "from": str(tr.before),
                            "to": str(tr.after), "why": why})
        plan, self._plan = self._plan, None
        if tr.event not in (Event.FLY, Event.TRAJECTORY_DONE):
            self.queue.clear()   # land, abort, hover, a fault: the sequence ends
        if not tr.changed:
            return
        self.geo.reset()
        rate = self._flight_rate if mode is Mode.TRACKING else self.cfg.feedback_rate_hz
        if rate != self.rate.rate_hz:
            self.rate = RateDivider(rate, self.rate.base_hz)
        self.rate.reset()
        fl = _Flight(controller=controller)
        if self.anchor is not None:
            self.anchor.cancel()
        p = est.p.copy() if est.healthy else np.zeros(3)
        rc = self.ctrl_cfg.reference
        if mode is Mode.TAKEOFF:
            fl.track = self._track_cls(takeoff_reference(p, self.robot, rc), self.robot)
        elif mode is Mode.HOVER:
            prev = self.flight
            hold = p
            if prev.primitive is not None and prev.offset is not None:
                if tr.event is Event.TRAJECTORY_DONE:   # else stopped on the way: hold here
                    hold = prev.primitive.p_end + prev.offset
            elif prev.track is not None and tr.before.mode in (Mode.TAKEOFF, Mode.TRACKING):
                hold = prev.track.x_end[0:3]
            fl.hold = np.asarray(hold, dtype=float).copy()
            fl.track = self._track_cls(hover_reference(fl.hold, 1.0, self.robot, rc.dt),
                                      self.robot)
        elif mode is Mode.TRACKING:
            name = tr.after.trajectory or ""
            fl.track = self._track(name)
            fl.t_end = fl.track.duration
            if plan is not None and tr.before.mode is Mode.HOVER:
                fl.primitive, fl.offset = plan
                fl.t_end = plan[0].t_end
            if controller == "nn":
                fl.policy, fl.tube = self._runtime(name)
                fl.tube.reset()
                if self.anchor is not None and fl.primitive is None:
                    self.anchor.start(fl.track)
                if self.floor_tilt is not None:
                    self.floor_tilt.reset()
        elif mode is Mode.LANDING:
            fl.track = self._track_cls(landing_reference(p, 0.0, self.robot, rc), self.robot)
        elif mode is Mode.RECOVERY and tr.event is Event.TUBE_EXIT:
            self.counters["fallback_engaged"] += 1
        # a primitive's reference time starts at its first sample
        fl.t0 = now - (fl.primitive.t_start if fl.primitive is not None else 0.0)
        self.flight = fl
        self._landed_since = None

    # ------------------------------------------------------------------ tick
    def _estimate(self, now: float) -> Estimate:
        if self._last_est is not None and self._last_est.t == now:
            return self._last_est
        return self.ukf.estimate(now)

    def _read_horizon(self, now: float) -> float | None:
        """How far the mocap stream has been read (s), for the filter; None (up to `now`)
        when unknown or older than READ_HORIZON_MAX_S (the shell stopped reading: the filter
        must not stall with it)."""
        t = self._mocap_read_until
        if t is None or t >= now or now - t > READ_HORIZON_MAX_S:
            return None
        return t

    def tick(self, now: float) -> TickOutput:
        """Advance one tick at time `now` (s)."""
        self.counters["ticks"] += 1
        cfg = self.cfg
        dt = cfg.tick_period if self._last_tick is None else max(now - self._last_tick, 0.0)
        self._last_tick = now
        # the wrench that reaches the robot now: commanded for a cycle, acting after it starts
        acting = self.sender.acting(now)
        self._acting_thrust = float(acting[0])    # N, what the UKF is told acts
        self.ukf.step(acting, now, self._read_horizon(now))
        est = self.ukf.estimate(now)
        self._last_est = est
        self.watchdogs.check(cfg, est, now)
        # what the controllers act on: now, or the state the command about to be sent will
        # meet (cfg.predict_ahead, a Smith predictor for a loop slower than their own)
        ahead = cfg.predict_ahead
        est_c = (est if ahead <= 0.0 or not est.healthy
                 else self.ukf.estimate_ahead(now, ahead, self.sender.applied))
        mode = self.modes.mode
        gain = self.thrust_gain
        if gain is not None:   # learnt airborne, away from the ground; a new flight restarts
            if mode is Mode.HOVER or mode is Mode.TRACKING:
                if est.healthy:
                    gain.update(est.f_ext, est.q, self._acting_thrust, float(est.p[2]))
            elif mode not in FLYING and gain.updates:
                gain.reset()
        tube: TubeStatus | None = None
        self._ref_p = None
        if mode in FLYING:
            if self.rate.tick():
                tube = self._control(est_c, now, dt, est)
            else:
                tube = self._tube_status
        else:
            self.u[:] = 0.0
        mode = self.modes.mode  # the controller may have raised an event
        if mode in FLYING:
            self.alloc(self.u, est.tau_ext if est.healthy else None, out=self.amps)
        else:
            self.alloc.zero(out=self.amps)
        dac = self._dac_command(now, mode)
        logs = self._logs
        if not logs:
            return TickOutput(dac, self._record(now, est, tube))
        self._logs = []
        return TickOutput(dac, self._record(now, est, tube), tuple(logs))

    def _control(self, est: Estimate, now: float, dt: float,
                 est_now: Estimate) -> TubeStatus | None:
        """Compute self.u for the current flying mode; may raise mode events. est: what the
        geometric controller acts on (est_now, the tick's estimate, or its prediction with
        cfg.predict_ahead); the policy sees `_policy_view(est, est_now)`; touchdown is judged
        on est_now."""
        mode = self.modes.mode
        fl = self.flight
        dt_ctrl = dt * self.rate.base_hz / self.rate.rate_hz
        if self.watchdogs.blind(self.cfg, self._last_tick or 0.0, est):
            # no pose for too long: the estimate cannot be trusted; sink gently upright
            self.u[:] = (0.85 * self.robot.weight, 0.0, 0.0)
            return None
        if mode is Mode.RECOVERY:
            if now - fl.t0 > self.cfg.recovery_timeout:
                self.u[:] = 0.0
                self._event(Event.KILL, est, now, f"not recovered within "
                            f"{self.cfg.recovery_timeout:.1f} s")
                return None
            self.u[:] = self.geo.recover(est, dt_ctrl)
            if est.healthy and self.geo.is_recovered(est):
                self._event(Event.RECOVERED, est, now, "upright and rates damped")
            return None
        if mode is Mode.HOVER and self.queue:
            self._next_in_queue(est, now)
            mode, fl = self.modes.mode, self.flight
        track = fl.track
        if track is None:
            self.u[:] = self.geo.recover(est, dt_ctrl)
            return None
        ahead = self.cfg.predict_ahead
        t_traj = now + ahead - fl.t0   # the reference where the estimate is (predict_ahead)
        tube: TubeStatus | None = None
        if mode is Mode.TRACKING and fl.policy is not None:
            est_g, est = est, self._policy_view(est, est_now)   # est_g: the fallback's
            comp = self.comp
            q_in = est.q
            p_in, v_in = est.p, est.v
            anchor = self.anchor
            gain = self.thrust_gain
            if fl.offset is not None:   # a primitive: the policy flies its own place
                p_in = est.p - fl.offset
            elif anchor is not None and anchor.active:   # horizontal state from the liftoff
                x_ref = track.sample(t_traj)[0]
                self._ref_p = x_ref[0:3].copy()  # the track may reuse its buffers
                p_in, v_in = anchor.shift(t_traj, est.p, est.v, self._ref_p)
            if comp is not None:   # the external force as a tilted gravity, less what
                comp.update(est.f_ext if gain is None   # the thrust gain already corrects
                            else gain.residual(est.f_ext, est.q, self._acting_thrust))
                q_in = comp.perceive(est.q)
            fl.policy(p_in, v_in, q_in, est.omega, t_traj, out=self.u)
            if comp is not None:
                self.u[0] = comp.thrust(float(self.u[0]), est.q)
            if gain is not None:
                self.u[0] /= gain.eta
            if self.floor_tilt is not None:
                self.floor_tilt.limit(now, float(est.p[2]), self.u)
            if fl.tube is not None:
                tube = fl.tube.update(t_traj, p_in, v_in, q_in, fl.policy.omega_nn, now)
                self._tube_status = tube
                if tube.exit:
                    self.counters["tube_exits"] += 1
                    self._event(Event.TUBE_EXIT, est, now,
                                "outside the tube: " + ",".join(tube.violated))
                    self.u[:] = self.geo.recover(est_g, dt_ctrl)
                    return tube
        else:
            x_ref, u_ref, _ = track.sample(t_traj)
            if fl.offset is not None:
                x_ref[0:3] += fl.offset
            self._ref_p = x_ref[0:3].copy()  # the track may reuse its buffers
            self.u[:] = self.geo.track(est, x_ref, u_ref, dt_ctrl)
        t_now = now - fl.t0   # the flight's events keep the clock of its segments
        if mode is Mode.TAKEOFF and t_now >= track.duration:
            self._event(Event.TAKEOFF_DONE, est, now, "takeoff reference complete")
        elif mode is Mode.TRACKING and fl.primitive is not None:
            if t_now >= fl.t_end:
                self._event(Event.TRAJECTORY_DONE, est, now, "primitive complete")
        elif mode is Mode.TRACKING and t_now >= fl.t_end:
            end = track.x_end
            if t_now >= track.duration + self.cfg.settle_timeout:
                self._event(Event.LAND, est, now, "trajectory over without touchdown")
            elif end[2] <= self.cfg.landed_height:
                self._check_landed(est_now, now, force=True)
            else:
                self._event(Event.TRAJECTORY_DONE, est, now, "trajectory complete")
        elif mode in (Mode.LANDING, Mode.TRACKING):
            self._check_landed(est_now, now)
        if ahead > 0.0:
            self._ref_p = None   # the record holds the reference at `now`
        return tube

    def _policy_view(self, est: Estimate, est_now: Estimate) -> Estimate:
        """What the policy acts on: `est` itself, or with predict_policy "translation" a
        prediction (est.t past the tick) with the tick's attitude and body rate (est_now's)
        put back.
        Against the reference at est.t, the tick's attitude previews the attitude reference
        by the prediction's span: the feedforward lead the slower actuation needs, without
        the torque model's errors that a predicted rate carries."""
        if est is est_now or self.cfg.predict_policy != "translation":
            return est
        return replace(est, q=est_now.q, omega=est_now.omega)

    def _check_landed(self, est: Estimate, now: float, force: bool = False) -> None:
        """Touchdown (TRACKING only near its end): low and no longer sinking, and either the
        reference has reached the floor (cut the drive at once: a sub-gram robot left sitting
        on its legs in the position loop skids and hops, in wind especially) or that for
        landed_hold."""
        cfg = self.cfg
        fl = self.flight
        t = now - fl.t0
        if self.modes.mode is Mode.TRACKING and fl.track is not None and not force:
            if t < fl.track.duration - 0.5:
                return
        # an unhealthy estimate (no pose for too long: zeros) says nothing about touchdown
        if not est.healthy or est.p[2] > cfg.landed_height:
            self._landed_since = None
            return
        if abs(float(est.v[2])) > cfg.landed_speed:  # still sinking: not on the floor yet
            self._landed_since = None
            return
        if fl.track is not None and fl.track.sample(t)[0][2] <= 0.5 * cfg.landed_height:
            self._event(Event.LANDED, est, now, "touchdown (reference on the floor)")
            return
        if self._landed_since is None:
            self._landed_since = now
        if now - self._landed_since >= cfg.landed_hold:
            self._event(Event.LANDED, est, now, "touchdown")

    # ------------------------------------------------------------------ DAC
    def _dac_command(self, now: float, mode: Mode) -> bytes | None:
        sent = self.sender.send(now, mode, self.amps, self.alloc.forces)
        if sent is None:
            return None
        cmd, data, t_cycle, wrench = sent
        key, session = self.cfg.dac_key, self.sync_guard.session
        if key is not None:
            if session is None:   # no authenticated sync yet: no session to address
                return None
            data = seal(key, data, session)
        self.counters["dac_sent"] += 1
        self._logs.append((DAC_TOPIC, command_record(cmd, t_cycle, self.u, wrench)))
        if self._sample_pending_send and self._last_sample_arrival is not None:
            self.latency.add(now - self._last_sample_arrival)
            self._sample_pending_send = False
        return data

    # ------------------------------------------------------------------ reports
    def _record(self, now: float, est: Estimate, tube: TubeStatus | None) -> dict[str, Any]:
        """This tick's flight-log row."""
        fl = self.flight
        ref_p = None
        if self.modes.state.mode is Mode.TRACKING and fl.track is not None:
            ref_p = self._ref_p   # sampled by this tick's control, else sampled here
            if ref_p is None:
                p = fl.track.sample(now - fl.t0)[0][0:3]
                ref_p = p + fl.offset if fl.offset is not None else p
        return tick_record(now, self.modes.state, fl.t0, est, self.u, self.amps,
                           self.alloc.saturated, tube, self.mocap.age_s(now), ref_p)

    def status(self, now: float) -> dict[str, Any]:
        """Status for the control port (the service adds tick and compute timing)."""
        est = self._estimate(now)
        st = self.modes.state
        # the phase lock counts only the sends it scheduled
        sent = self.counters["dac_sent"] if self.cfg.send_every_tick else None
        return {
            "mode": str(st),
            "trajectory": st.trajectory,
            "controller": self.flight.controller if st.mode is Mode.TRACKING else None,
            "mocap": mocap_status(self.mocap, now),
            "dac": dac_status(self.phase, now, sent),
            "latency_us": latency_status(self.latency),
            "estimate": estimate_status(est),
            "ukf": dict(self.ukf.counters),
            "anchor": anchor_status(self.anchor),
            "floor_tilt": floor_tilt_status(self.floor_tilt),
            "thrust_gain": thrust_gain_status(self.thrust_gain),
            "counters": dict(self.counters),
            "operator": {"timeout_s": self.cfg.operator_timeout,
                         "age_s": self.watchdogs.operator_age(now)},
            "queue": [n for n, _, _ in self.queue],
            "events": self.events[-5:],
        }
