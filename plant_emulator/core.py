"""The plant emulator's sans-I/O core: the event heap and the composer of its deliveries.

Time is host time in seconds, always an argument; randomness comes from the Generator given
at construction (split into independent streams for Vicon, DAC, disturbances). The rigid body
is integrated on a fixed grid t0 + n h (h = scenario.substep) by
`plant_emulator.body.integrator`, the floor and the crash judge are
`plant_emulator.body.ground`, and faults fire by `plant_emulator.faults.FaultFirer`.
Discrete events (DAC cycle starts, command arrivals, Vicon captures, restarts) are processed at
their exact times; a capture between grid points interpolates the state. The grid may run up to
one substep ahead of the core clock `t`: this is causal because every command acts on the
forces only t_d later (when t_d < h, a change lands at most one substep late).

Actuator chain per module (Supplement, Simulation): the DAC latches V_amp at a cycle start;
V_sat = min(V_amp, V_max,i); f_sat = f2v_true,i^-1(V_sat) with f2v_true,i the server's
calibration scaled by (1 + err_i); f_sat enters the Butterworth filter t_d later; the filtered
forces give [F, tau_x, tau_y] through the standard allocation with the true arms.

With a DAC target (`dac_target`: plant_emulator.actuation.target.TargetDac) the latch is the
target's: its amplitude reports (`receive_amplitudes`) are the cycle starts, at their host
times, and the chain above starts from their amplitudes; the core then neither decodes
commands nor sends syncs, and the DAC's clock is the target's.

`[plant] model = "wing_resolved"` replaces the chain after the amplifiers and the rigid body by
the wing-resolved plant: the drive waveform and a second-order stroke per module
(plant_emulator.actuation.wing_drive), quasi-steady blade elements
(plant_emulator.body.blade_element) and a rigid body integrated through every wingbeat
(plant_emulator.body.wing_integrator). The DAC, the amplifiers, the floor, the tether, the
thrust factor, the disturbances, the Vicon and the faults are shared; the ripple layer and
the averaged aero layer's rate terms are not used (the wingbeat and the counter-torque are
resolved).
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import secrets
from collections import deque
from dataclasses import dataclass

import numpy as np

from plant_emulator.actuation import (
    ActuatorFilterBank,
    AmplifierChain,
    DacModel,
    LiftMaps,
    RippleModel,
)
from plant_emulator.actuation.target import TargetDac
from plant_emulator.actuation.wing_drive import WingActuators
from plant_emulator.body import BodyIntegrator, CrashInfo, GroundContact, SubstepInputs
from plant_emulator.body.blade_element import BladeElementModel
from plant_emulator.body.wing_integrator import WingBodyIntegrator
from plant_emulator.environment import AeroModel, DisturbanceProcess, TetherModel
from plant_emulator.faults import MOCAP_KINDS, Fault, FaultFirer
from plant_emulator.scenario import Scenario
from plant_emulator.sensors import ViconModel
from protocol import (
    FLAG_ENABLE,
    FLAG_KILL,
    CommandGuard,
    DecodeError,
    ViconObject,
    decode_dac_command,
    encode_dac_sync,
    seal,
    unseal,
)
from robot_model import (
    ActuatorBank,
    DacParams,
    RobotParams,
    make_state,
    quat_mul_exp1,
)


@dataclass(frozen=True)
class MocapDelivery:
    """An encoded Vicon datagram due at host time deliver_at (s), with its frame number."""

    deliver_at: float
    data: bytes
    frame: int


@dataclass(frozen=True)
class SyncDelivery:
    """An encoded protocol.dac.DacSync due at host time deliver_at (s)."""

    deliver_at: float
    data: bytes


class PlantCore:
    """The simulated rig. See the module docstring for the model.

    bank: the server's calibration; the true maps are bank.scaled(1 + err_i) from the scenario.
    x0: initial state (13,), default resting on the floor at the origin. t0: host time (s).
    dac_target: an external DAC target's stand-in (None: the scenario's DacModel).
    dac_key: the DAC link's key (protocol.dac_auth; None: a plain link). With it, commands
    must be sealed for the DAC's session (`dac_session`, drawn anew at each restart) and
    later than the last accepted; syncs go out sealed.
    """

    def __init__(self, robot: RobotParams, bank: ActuatorBank, dac: DacParams,
                 scenario: Scenario, rng: np.random.Generator, x0: np.ndarray | None = None,
                 t0: float = 0.0, dac_target: TargetDac | None = None,
                 dac_key: bytes | None = None) -> None:
        if dac_key is not None and dac_target is not None:
            raise ValueError("dac_key is the emulator's own DAC's: a DAC target checks its "
                             "commands itself (dac_target --key-file / --key-env)")
        self._dac_key = dac_key
        self._cmd_guard = CommandGuard(secrets.randbits(64))
        self.scenario = scenario
        pl = scenario.plant
        self.params = robot.perturbed(pl.mass_scale, pl.inertia_scale, pl.arm_scale)
        self.calibration = bank
        self.true_bank = bank.scaled(tuple(1.0 + e for e in scenario.actuator.mapping_error))
        self.v_max = bank.v_max
        self._lift = LiftMaps(self.true_bank, self.v_max)  # true lift of saturated voltages
        self.dac_params = dac
        self.h = scenario.substep
        self.delay = scenario.actuator.delay
        self.events: list[dict[str, object]] = []
        # independent streams; the first three are those of earlier versions (spawn order)
        r_vicon, r_dac, r_dist, r_tether, r_fault, r_ripple = rng.spawn(6)
        self._rng_vicon = r_vicon
        self._rng_dac = r_dac
        self._rng_fault = r_fault
        self.amplifier = AmplifierChain(scenario.amplifier, dac.amplifier_gain,
                                        dac.dac_full_scale)
        self.aero = AeroModel(scenario.aero)
        self.tether = (TetherModel(scenario.tether, self.params.gravity, r_tether, t0)
                       if scenario.tether.enabled else None)
        self.ripple = RippleModel(scenario.ripple, self.params.mass, self.params.inertia,
                                  self.params.arm_x, self.params.arm_y, dac.flap_frequency,
                                  r_ripple)
        self.firer = FaultFirer(scenario.faults, t0, self._emit)
        self.faults = self.firer.schedule
        self.fault_counters: dict[str, int] = {}
        self._impulse_f = [0.0, 0.0, 0.0]
        self._impulse_t = [0.0, 0.0, 0.0]
        self._last_mocap_depart = -math.inf
        self.restarts: list[dict[str, object]] = []
        self.thrust_factor = 1.0
        self.t0 = float(t0)
        self.t = float(t0)
        self.dac = (DacModel(scenario.dac, dac.period, dac.v_limit, t0) if dac_target is None
                    else dac_target)
        self._target = dac_target
        self.vicon = ViconModel(scenario.vicon, t0, r_vicon)
        self.disturbance = DisturbanceProcess(scenario.disturbance, scenario.wind, r_dist)
        self.filters = ActuatorFilterBank(scenario.actuator.omega_c, t0)
        self.filters.precompute(0.5 * self.h)
        x = make_state() if x0 is None else np.array(x0, dtype=float)
        x[6:10] /= np.linalg.norm(x[6:10])
        self.ground = GroundContact(scenario.ground, self.params.mass,
                                    bool(x[2] <= 1e-9 and x[5] <= 0.0), self._emit,
                                    self.firer.on_takeoff)
        self.wing: WingActuators | None = None
        if pl.model == "wing_resolved":
            assert scenario.wing is not None  # the scenario loader checks it
            self.wing = WingActuators(scenario.wing.drive, dac.flap_frequency,
                                      self._dac_time, t0, 0.5 * self.h)
            self.body: BodyIntegrator = WingBodyIntegrator(
                self.params, self.wing,
                BladeElementModel(scenario.wing.blade, self.params.arm_x, self.params.arm_y),
                self.ground, x.tolist(), t0, self.h, 1e-3, self._external,
                self.disturbance.step)
        else:
            self.body = BodyIntegrator(
                self.params, self.filters, self.ground, x.tolist(), t0, self.h,
                # split a step at input changes when the filter settles within a fraction of
                # one
                scenario.actuator.omega_c * self.h > 1.0,
                scenario.aero.rate_damping, scenario.aero.rate_lift_sensitivity,
                self._external, self.disturbance.step)
        if self.ground.contact:
            self.body.x[2] = 0.0
            self.body.x[5] = 0.0
        self._f_sat = [0.0, 0.0, 0.0, 0.0]  # saturated lift per module at the latest latch, N
        self._heap: list[tuple[float, int, MocapDelivery | SyncDelivery]] = []
        self._seq = 0
        self._inbox: deque[tuple[float, bytes]] = deque()
        self.bad_commands: dict[str, int] = {}
        self._n_trips = 0
        self._vicon_frame_start = scenario.vicon.frame_start

    @property
    def dac_session(self) -> int:
        """The DAC's session (u64, protocol.dac_auth): drawn at start and at each restart."""
        return self._cmd_guard.session

    def _emit(self, event: dict[str, object]) -> None:
        self.events.append(event)

    def _dac_time(self, t: float) -> float:
        """The DAC clock (s) at host time t (s), of the DAC in use now."""
        return self.dac.dac_time(t)

    # ---------------------------------------------------------------- properties
    @property
    def x(self) -> np.ndarray:
        """True state (13,) at the core time t (flapping vibration included)."""
        return self.state_at(self.t)

    @property
    def x_mean(self) -> np.ndarray:
        """Integrated, cycle-averaged state (13,) at the end of the last substep (the
        wing-resolved plant: the integrated state itself, wingbeat included)."""
        return np.array(self.body.x)

    @property
    def forces(self) -> np.ndarray:
        """Filtered (and delayed) lift per module (4,), N."""
        return np.array(self.body.forces)

    @property
    def f_sat(self) -> np.ndarray:
        """Saturated lift per module at the latest latch (4,), N."""
        return np.array(self._f_sat)

    @property
    def wrench(self) -> np.ndarray:
        """Applied [F, tau_x, tau_y] (3,), N and N m."""
        return np.array(self.body.u)

    @property
    def amplitudes(self) -> np.ndarray:
        """Amplitudes (V) the DAC drives now, (4,)."""
        return self.dac.amplitudes

    @property
    def f_ext(self) -> np.ndarray:
        """External force (N, world) now: random walk + tether + impulse faults."""
        f = self.disturbance.f_ext + np.asarray(self._impulse_f)
        return f + self.tether.force if self.tether is not None else f

    @property
    def tau_ext(self) -> np.ndarray:
        """External torque (N m, body) now: random walk + tether + impulse faults."""
        tq = self.disturbance.tau_ext + np.asarray(self._impulse_t)
        return tq + self.tether.torque if self.tether is not None else tq

    @property
    def v_air(self) -> np.ndarray:
        return self.disturbance.v_air

    @property
    def substeps(self) -> int:
        return self.body.n

    @property
    def contact(self) -> bool:
        """Whether the robot is on the floor."""
        return self.ground.contact

    @property
    def crash(self) -> CrashInfo | None:
        """The crash, None while the robot has not crashed."""
        return self.ground.crash

    @property
    def takeoffs(self) -> int:
        return self.ground.takeoffs

    @property
    def touchdowns(self) -> int:
        return self.ground.touchdowns

    def next_event_time(self) -> float:
        """Earliest host time (s) at which an output can become due."""
        return min(self.next_source_time(), self.next_output_time())

    def next_source_time(self) -> float:
        """Host time (s) of the next event that creates outputs (cycle start or capture)."""
        return min(self.dac.next_cycle_time, self.vicon.next_capture_time)

    def next_output_time(self) -> float:
        """deliver_at (s) of the earliest output already created, inf if none."""
        return self._heap[0][0] if self._heap else math.inf

    # ---------------------------------------------------------------- inputs
    def receive_command(self, data: bytes, now: float) -> None:
        """A DAC command datagram arrives at host time now (s). Bad ones are counted."""
        self._inbox.append((max(float(now), self.t), data))

    def receive_amplitudes(self, data: bytes, now: float) -> None:
        """An amplitude report of the DAC target arrives at host time now (s); it starts its
        cycle at the cycle's host start (or the core time, if later). Bad ones are counted."""
        if self._target is None:
            raise RuntimeError("receive_amplitudes needs a core built with a dac_target")
        self._target.receive(data, float(now), self.t)

    def _process_command(self, t: float, data: bytes) -> None:
        if t < self.firer.down_until:
            self._count("commands_lost_down")
            return
        key = self._dac_key
        try:
            if key is not None:
                data, session = unseal(key, data)
            cmd = decode_dac_command(data)
        except DecodeError as exc:
            self.bad_commands[exc.reason] = self.bad_commands.get(exc.reason, 0) + 1
            return
        if key is not None and self._cmd_guard.check(session, cmd.sent_at) is not None:
            why = "other_session" if session != self.dac_session else "replayed"
            self.bad_commands[why] = self.bad_commands.get(why, 0) + 1
            return
        if cmd.flags & FLAG_ENABLE:
            self.firer.on_enable(t)
        changed = self.dac.on_command(cmd, t)
        if cmd.flags & FLAG_KILL and self.dac.state == "killed":
            self.events.append({"t": t, "kind": "kill", "seq": cmd.seq})
        if changed:
            self._latch(t)

    def _latch(self, t: float, cycle_start: bool = False) -> None:
        volts = self.amplifier.voltages(self.dac.amplitudes.tolist())
        self._f_sat = self._lift.forces(volts)
        self.filters.schedule(t + self.delay, self._f_sat)
        if self.wing is not None:
            self.wing.schedule(t, volts, cycle_start)

    # ---------------------------------------------------------------- time
    def advance(self, until: float) -> list[MocapDelivery | SyncDelivery]:
        """Integrate to host time `until` (s); return outputs due in (previous until, until]."""
        until = float(until)
        if until <= self.t:
            return []
        dac = self.dac
        vicon = self.vicon
        inbox = self._inbox
        body = self.body
        firer = self.firer
        while True:
            dac = self.dac
            t_cyc = dac.next_cycle_time
            t_cap = vicon.next_capture_time
            t_in = inbox[0][0] if inbox else math.inf
            t_act = firer.next_action_time()
            if t_act <= t_cyc and t_act <= t_cap and t_act <= t_in and t_act <= until:
                body.run_to(t_act)
                what = firer.pop_action()
                if what == "down":
                    self._go_down(t_act)
                elif what == "up":
                    self.restart(t_act)
            elif t_in <= t_cyc and t_in <= t_cap and t_in <= until:
                body.run_to(t_in)
                _, data = inbox.popleft()
                self._process_command(t_in, data)
            elif t_cyc <= t_cap and t_cyc <= until:
                body.run_to(t_cyc)
                self._cycle()
            elif t_cap <= until:
                body.run_to(t_cap)
                self._capture(t_cap)
            else:
                break
        body.run_to(until)
        self.t = until
        out: list[MocapDelivery | SyncDelivery] = []
        heap = self._heap
        while heap and heap[0][0] <= until:
            out.append(heapq.heappop(heap)[2])
        return out

    def pop_due(self, now: float) -> list[MocapDelivery | SyncDelivery]:
        """Outputs already created whose delivery time has come (deliver_at <= now, s),
        without integrating: the real-time shell sends them before it advances the physics,
        so a send does not wait for the integration (each output is built when its capture
        or cycle start is reached, ahead of its delivery). `advance` returns only the rest."""
        out: list[MocapDelivery | SyncDelivery] = []
        heap = self._heap
        while heap and heap[0][0] <= now:
            out.append(heapq.heappop(heap)[2])
        return out

    # ---------------------------------------------------------------- faults
    def inject(self, fault: Fault, now: float) -> None:
        """Start `fault` at host time now + fault.at (s), whatever its trigger."""
        self.firer.inject(fault, max(float(now), self.t))

    def fire(self, name: str, now: float) -> int:
        """Fire the scenario's waiting manual faults called name ("" = all); returns how many."""
        return self.firer.fire(name, max(float(now), self.t))

    def _go_down(self, t: float) -> None:
        """The emulator goes down at host time t (s): commands lost, DAC outputs zero."""
        self._inbox.clear()
        self.dac.amplitudes = np.zeros(4)
        self.dac.pending.clear()
        self._latch(t)
        self.events.append({"t": t, "kind": "emulator_down", "until": self.firer.down_until})

    def restart(self, t: float) -> None:
        """The emulator comes back at host time t (s): a fresh DAC (cycle counter from 0 at
        t, idle, zero amplitudes), Vicon frame numbers from frame_start; the robot goes on."""
        old = self.dac
        d = old.counters
        self.restarts.append({"t": t, "dac_cycles": d.cycles, "dac_applied": d.applied,
                              "dac_late": d.late, "dac_missed": d.missed,
                              "watchdog_trips": len(old.trips)})
        if self._target is None:  # a DAC target is not the emulator's: it runs on
            sc = dataclasses.replace(self.scenario.dac, clock_offset=-old.rate * t)
            self.dac = DacModel(sc, old.period, old.v_limit, t)
            self._cmd_guard = CommandGuard(secrets.randbits(64))   # a new DAC session
        self._latch(t)
        self.vicon.frame = self._vicon_frame_start
        self._n_trips = 0
        self.events.append({"t": t, "kind": "emulator_restart", "cycle": self.dac.k_next})

    def _count(self, key: str, n: int = 1) -> None:
        self.fault_counters[key] = self.fault_counters.get(key, 0) + n

    def _capture(self, t_cap: float) -> None:
        """One Vicon frame at its capture time, through the mocap faults."""
        vicon = self.vicon
        xc = self._state(t_cap)
        fs = self.faults
        down_until = self.firer.down_until
        if not fs.windows or (not fs.any_started(MOCAP_KINDS) and t_cap >= down_until):
            for when, data, frame in vicon.capture(xc[0:3], xc[6:10], self._rng_vicon):
                self._push(MocapDelivery(when, data, frame))
            return
        sb = fs.active("second_body", t_cap)
        if sb:
            f = sb[0]
            p = f.body_position
            vicon.extra = ViconObject(f.body_name, (p[0] * 1e3, p[1] * 1e3, p[2] * 1e3),
                                      (0.0, 0.0, 0.0))
        else:
            vicon.extra = None
        outs = vicon.capture(xc[0:3], xc[6:10], self._rng_vicon)
        if t_cap < down_until:
            self._count("mocap_down", len(outs))
            return
        if fs.active("mocap_outage", t_cap):
            self._count("mocap_outage", len(outs))
            return
        rng = self._rng_fault
        for f in fs.active("mocap_loss", t_cap):
            if outs and float(rng.random()) < f.probability:
                self._count("mocap_loss", len(outs))
                return
        extra = sum(f.delay for f in fs.active("mocap_delay", t_cap))
        if extra > 0.0:
            self._count("mocap_delayed")
        reo = 0.0
        for f in fs.active("mocap_reorder", t_cap):
            if float(rng.random()) < f.probability:
                reo += f.delay
        if reo > 0.0:
            self._count("mocap_reordered")
        dups = fs.active("mocap_duplicate", t_cap)
        for when, data, frame in outs:
            when += extra
            if extra > 0.0 or fs.last_end("mocap_delay") > t_cap - 1.0:
                when = max(when, self._last_mocap_depart)  # a delay spike keeps the order
            self._last_mocap_depart = max(self._last_mocap_depart, when)
            self._push(MocapDelivery(when + reo, data, frame))
            for f in dups:
                if float(rng.random()) < f.probability:
                    for j in range(f.count):
                        self._push(MocapDelivery(when + reo + (j + 1) * f.delay, data, frame))
                    self._count("mocap_duplicates", f.count)

    def _push(self, item: MocapDelivery | SyncDelivery) -> None:
        self._seq += 1
        heapq.heappush(self._heap, (item.deliver_at, self._seq, item))

    def _cycle(self) -> None:
        dac = self.dac
        down = dac.next_cycle_time < self.firer.down_until
        k, t_k, changed = dac.start_cycle()
        if down:
            dac.amplitudes = np.zeros(4)
            changed = True
        if changed:
            self._latch(t_k, not down)
        if len(dac.trips) != self._n_trips:
            self._n_trips = len(dac.trips)
            self.events.append({"t": t_k, "kind": "watchdog_trip", "cycle": k})
        if down:
            return
        if self._target is not None:
            self._target_cycle(k, t_k, changed)
            return
        if self.faults.windows and self.faults.active("dac_sync_lost", t_k):
            self._count("syncs_suppressed")
            return
        sc = self.scenario.dac
        lat = sc.sync_latency
        if sc.sync_jitter > 0.0:
            lat = max(0.0, lat + sc.sync_jitter * float(self._rng_dac.standard_normal()))
        data = encode_dac_sync(dac.sync_message(k))
        if self._dac_key is not None:
            data = seal(self._dac_key, data, self.dac_session)
        self._push(SyncDelivery(t_k + lat, data))

    def _target_cycle(self, k: int, t_k: float, changed: bool) -> None:
        """What a DAC target's cycle k (started at host time t_k, s) brings besides the latch:
        the "enable" faults, the kill event, and whether the physics had already passed the
        moment its changed amplitudes act (they then act from the filter's present time)."""
        tg = self._target
        assert tg is not None
        if tg.enabled_at is not None:
            self.firer.on_enable(tg.enabled_at)
        if tg.killed_at is not None:
            self.events.append({"t": tg.killed_at, "kind": "kill", "cycle": k})
            tg.killed_at = None
        behind = self.filters.t - (t_k + self.delay)
        if changed and behind > 1e-12:
            tg.link.late_for_physics += 1
            tg.link.max_late_for_physics = max(tg.link.max_late_for_physics, behind)

    def state_at(self, t: float) -> np.ndarray:
        """True state (13,) at host time t within the last substep: the interpolated mean
        motion plus, while airborne, the flapping-cycle vibration (plant_emulator.ripple)."""
        return np.array(self._state(t))

    def _state(self, t: float) -> list[float]:
        """`state_at` as 13 floats."""
        x = self.body.mean_state_at(t)
        rp = self.ripple
        ground = self.ground
        if (not rp.active or ground.contact or ground.crash is not None
                or self.wing is not None):
            return x
        phase = 2.0 * math.pi * self.dac_params.flap_frequency * self.dac.dac_time(t)
        dp, dv, dth, dom = rp.offsets(phase, self.body.forces)
        qw, qx, qy, qz = x[6], x[7], x[8], x[9]
        # body to world rotation of the mean attitude
        r00, r01 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz)
        r02, r10 = 2 * (qx * qz + qw * qy), 2 * (qx * qy + qw * qz)
        r11, r12 = 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
        r20, r21 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx)
        r22 = 1 - 2 * (qx * qx + qy * qy)
        x[0] += r00 * dp[0] + r01 * dp[1] + r02 * dp[2]
        x[1] += r10 * dp[0] + r11 * dp[1] + r12 * dp[2]
        x[2] += r20 * dp[0] + r21 * dp[1] + r22 * dp[2]
        x[3] += r00 * dv[0] + r01 * dv[1] + r02 * dv[2]
        x[4] += r10 * dv[0] + r11 * dv[1] + r12 * dv[2]
        x[5] += r20 * dv[0] + r21 * dv[1] + r22 * dv[2]
        x[6:10] = quat_mul_exp1((qw, qx, qy, qz), dth[0], dth[1], dth[2])
        x[10] += dom[0]
        x[11] += dom[1]
        x[12] += dom[2]
        return x

    # ---------------------------------------------------------------- inputs of the body
    def _external(self, x: list[float], t: float, h: float) -> SubstepInputs:
        """Inputs held over the substep [t, t + h] (s) from its start state x (13 floats): the
        per-module lift scale of the thrust factor (downwash, ground effect) and a wrapped
        tether's lift loss, the external force (world) and torque (body) of the random walks,
        the tether and impulse faults, and the air velocity."""
        fe, te, va = self.disturbance.state()
        k = self.aero.thrust_factor(x, va, h) if self.aero.active else 1.0
        scale = [k, k, k, k]
        tether = self.tether
        if tether is not None:
            if "tether_snag" in self.faults.windows:
                tether.fault_pull = sum(fl.pull for fl in self.faults.active("tether_snag", t))
            tether.update(x, t)
            if tether.events:
                self.events.extend(tether.events)
                tether.events.clear()
            i, lf = tether.lift_scale(t)
            if i >= 0:
                scale[i] *= lf
            tf, tt = tether.wrench(x, t, va)
            fe = [fe[0] + tf[0], fe[1] + tf[1], fe[2] + tf[2]]
            te = [te[0] + tt[0], te[1] + tt[1], te[2] + tt[2]]
        if self.faults.windows and "impulse" in self.faults.windows:
            imp_f = [0.0, 0.0, 0.0]
            imp_t = [0.0, 0.0, 0.0]
            for fl in self.faults.active("impulse", t):
                for j in range(3):
                    imp_f[j] += fl.force[j]
                    imp_t[j] += fl.torque[j]
            self._impulse_f, self._impulse_t = imp_f, imp_t
            fe = [fe[j] + imp_f[j] for j in range(3)]
            te = [te[j] + imp_t[j] for j in range(3)]
        self.thrust_factor = k
        return scale, fe, te, va

    # ---------------------------------------------------------------- reporting
    def drain_events(self) -> list[dict[str, object]]:
        """Events since the last call (takeoff, touchdown, watchdog_trip, kill, crash)."""
        ev, self.events = self.events, []
        return ev

    def summary(self) -> dict[str, object]:
        """Counters for the summary JSON."""
        v = self.vicon.counters
        d = self.dac.counters
        return {
            "scenario": self.scenario.name,
            "sim_time": self.t - self.t0,
            "substeps": self.body.n,
            "vicon": {"frames": v.frames, "sent": v.sent, "dropped": v.dropped,
                      "duplicated": v.duplicated, "reordered": v.reordered,
                      "stalls": v.stalls, "stalled_frames": v.stalled_frames},
            "dac": {"cycles": d.cycles, "commands": d.commands, "applied": d.applied,
                    "late": d.late, "missed": d.missed, "too_early": d.too_early,
                    "superseded": d.superseded, "ignored_killed": d.ignored_killed,
                    "kills": d.kills, "bad": dict(self.bad_commands), "state": self.dac.state},
            "watchdog": {"trips": len(self.dac.trips),
                         "events": [tr.as_dict() for tr in self.dac.trips]},
            "takeoffs": self.takeoffs,
            "touchdowns": self.touchdowns,
            "crash": None if self.crash is None else self.crash.as_dict(),
            "tether": None if self.tether is None else {
                "flips": self.tether.flips, "wraps": self.tether.wraps,
                "snags": self.tether.snags},
            "faults": {"started": list(self.faults.log), "counters": dict(self.fault_counters),
                       "waiting": [f.name for f in self.faults.waiting]},
            "restarts": list(self.restarts),
        } | ({} if self._target is None else {"dac_target": self._target.link_summary()})
