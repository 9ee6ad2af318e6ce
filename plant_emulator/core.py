"""The plant emulator's sans-I/O core: robot, actuators, DAC, disturbances, ground, Vicon.

Time is host time in seconds, always an argument; randomness comes from the Generator given
at construction (split into independent streams for Vicon, DAC, disturbances). The rigid body
is integrated on a fixed grid t0 + n h (h = scenario.substep) with RK4 over the equations of
`robot_model.dynamics` (in the scalar form of plant_emulator.fastdyn), the stage inputs
taken from the exactly propagated actuator filters.
Discrete events (DAC cycle starts, command arrivals, Vicon captures) are processed at their
exact times; a capture between grid points interpolates the state. The grid may run up to one
substep ahead of the core clock `t`: this is causal because every command acts on the forces
only t_d later (when t_d < h, a change lands at most one substep late).

Actuator chain per module (Supplement, Simulation): the DAC latches V_amp at a cycle start;
V_sat = min(V_amp, V_max,i); f_sat = f2v_true,i^-1(V_sat) with f2v_true,i the server's
calibration scaled by (1 + err_i); f_sat enters the Butterworth filter t_d later; the filtered
forces give [F, tau_x, tau_y] through the standard allocation with the true arms.

Ground: z = 0 is the floor, a unilateral constraint. In contact the robot is held (p_z = 0,
v_z = 0) while the free vertical acceleration is not upward; Coulomb friction holds it
horizontally while the horizontal force is within mu N, and the legs hold its attitude while
|tau| <= N * foot_radius, settling it flat onto its feet (settle_time) when it rests
tilted. Touchdown is perfectly inelastic (no bounce). A crash freezes the robot where it is.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant_emulator.actuation import (
    ActuatorFilterBank,
    AmplifierChain,
    DacModel,
    LiftMaps,
    RippleModel,
)
from plant_emulator.body import ScalarDynamics
from plant_emulator.environment import AeroModel, DisturbanceProcess, TetherModel
from plant_emulator.faults import MOCAP_KINDS, Fault, FaultSchedule
from plant_emulator.scenario import Scenario
from plant_emulator.sensors import ViconModel
from protocol import (
    FLAG_ENABLE,
    FLAG_KILL,
    DecodeError,
    ViconObject,
    decode_dac_command,
    encode_dac_sync,
)
from robot_model import (
    ActuatorBank,
    DacParams,
    RobotParams,
    make_state,
    quat_mul_exp1,
    standard_map,
)

_EPS_T = 1e-12


def _settle(q: Sequence[float], a: float) -> list[float]:
    """Rotate q (4 floats) towards the flat attitude of the same heading by the fraction a of
    its tilt (a world-frame rotation about the horizontal axis body z x world z)."""
    w, x, y, z = (float(v) for v in q)
    bx, by, bz = 2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)
    s = math.hypot(bx, by)
    if s < 1e-12:
        return [w, x, y, z]
    half = 0.5 * a * math.atan2(s, bz)
    c, sn = math.cos(half), math.sin(half) / s
    rx, ry = by * sn, -bx * sn  # axis (b3 x e_z) / |.|, scaled by sin(half)
    ow, ox = c * w - rx * x - ry * y, c * x + rx * w + ry * z
    oy, oz = c * y - rx * z + ry * w, c * z + rx * y - ry * x
    n = math.sqrt(ow * ow + ox * ox + oy * oy + oz * oz)
    return [ow / n, ox / n, oy / n, oz / n]


def _tilt_deg(x: Sequence[float]) -> float:
    """Angle (deg) between body z and world z of state x (13)."""
    qx, qy = float(x[7]), float(x[8])
    r33 = 1.0 - 2.0 * (qx * qx + qy * qy)
    return math.degrees(math.acos(max(-1.0, min(1.0, r33))))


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


@dataclass(frozen=True)
class CrashInfo:
    """When (host time, s) and why the robot crashed, and its state then (m, m/s, deg)."""

    t: float
    reason: str  # "hard_impact", "tilted_impact", "tipped_over" or "left_arena"
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    tilt_deg: float
    detail: str

    def as_dict(self) -> dict[str, object]:
        return {"t": self.t, "reason": self.reason, "position": list(self.position),
                "velocity": list(self.velocity), "tilt_deg": self.tilt_deg,
                "detail": self.detail}


class PlantCore:
    """The simulated rig. See the module docstring for the model.

    bank: the server's calibration; the true maps are bank.scaled(1 + err_i) from the scenario.
    x0: initial state (13,), default resting on the floor at the origin. t0: host time (s).
    """

    def __init__(self, robot: RobotParams, bank: ActuatorBank, dac: DacParams,
                 scenario: Scenario, rng: np.random.Generator, x0: np.ndarray | None = None,
                 t0: float = 0.0) -> None:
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
        self._alloc = standard_map(self.params.arm_x, self.params.arm_y)
        lx, ly = self.params.arm_x, self.params.arm_y
        self._lx, self._ly = lx, ly
        # rate-dependent lift: per-module products of the torque arms a_i (tau_x), b_i (tau_y)
        a = (-lx, lx, lx, -lx)
        b = (-ly, -ly, ly, ly)
        self._arms = (a, b, tuple(v * v for v in a),
                      tuple(u * v for u, v in zip(a, b, strict=True)), tuple(v * v for v in b))
        self._dyn = ScalarDynamics(self.params, scenario.aero.rate_damping)
        g = scenario.ground
        self._arena = (g.arena_min, g.arena_max)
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
                                  self._lx, self._ly, dac.flap_frequency, r_ripple)
        self.faults = FaultSchedule(scenario.faults, t0)
        self.fault_counters: dict[str, int] = {}
        self._impulse_f = [0.0, 0.0, 0.0]
        self._impulse_t = [0.0, 0.0, 0.0]
        self._down_until = -math.inf
        self._last_mocap_depart = -math.inf
        self.restarts: list[dict[str, object]] = []
        self._actions: list[tuple[float, int, str, Fault]] = []
        self.thrust_factor = 1.0
        self._scale = [1.0, 1.0, 1.0, 1.0]
        self._uniform = True
        self._fe: list[float] = [0.0, 0.0, 0.0]
        self._te: list[float] = [0.0, 0.0, 0.0]
        self._va: list[float] = [0.0, 0.0, 0.0]
        self.t0 = float(t0)
        self.t = float(t0)
        self.dac = DacModel(scenario.dac, dac.period, dac.v_limit, t0)
        self.vicon = ViconModel(scenario.vicon, t0, r_vicon)
        self.disturbance = DisturbanceProcess(scenario.disturbance, scenario.wind, r_dist)
        self.filters = ActuatorFilterBank(scenario.actuator.omega_c, t0)
        self.filters.precompute(0.5 * self.h)
        # split a step at input changes when the filter settles within a fraction of a step
        self._split = scenario.actuator.omega_c * self.h > 1.0
        x = make_state() if x0 is None else np.array(x0, dtype=float)
        x[6:10] /= np.linalg.norm(x[6:10])
        # integrated states (13 floats) at the end and the start of the last substep
        self._x: list[float] = x.tolist()
        self._x_prev: list[float] = x.tolist()
        self._tp = float(t0)
        self._tp_prev = float(t0)
        self._n = 0
        self.contact = bool(x[2] <= 1e-9 and x[5] <= 0.0)
        if self.contact:
            self._x[2] = 0.0
            self._x[5] = 0.0
        self._forces = [0.0, 0.0, 0.0, 0.0]  # filtered (and delayed) lift per module, N
        self._f_sat = [0.0, 0.0, 0.0, 0.0]  # saturated lift per module at the latest latch, N
        self._u = [0.0, 0.0, 0.0]  # applied [F, tau_x, tau_y], N and N m
        self.crash: CrashInfo | None = None
        self._heap: list[tuple[float, int, MocapDelivery | SyncDelivery]] = []
        self._seq = 0
        self._inbox: deque[tuple[float, bytes]] = deque()
        self.bad_commands: dict[str, int] = {}
        self.events: list[dict[str, object]] = []
        self.takeoffs = 0
        self.touchdowns = 0
        self._n_trips = 0
        self._vicon_frame_start = scenario.vicon.frame_start
        self._started([a for ws in self.faults.windows.values() for a in ws])

    # ---------------------------------------------------------------- properties
    @property
    def x(self) -> np.ndarray:
        """True state (13,) at the core time t (flapping vibration included)."""
        return self.state_at(self.t)

    @property
    def x_mean(self) -> np.ndarray:
        """Integrated, cycle-averaged state (13,) at the end of the last substep."""
        return np.array(self._x)

    @property
    def forces(self) -> np.ndarray:
        """Filtered (and delayed) lift per module (4,), N."""
        return np.array(self._forces)

    @property
    def f_sat(self) -> np.ndarray:
        """Saturated lift per module at the latest latch (4,), N."""
        return np.array(self._f_sat)

    @property
    def wrench(self) -> np.ndarray:
        """Applied [F, tau_x, tau_y] (3,), N and N m."""
        return np.array(self._u)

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
        return self._n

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

    def _process_command(self, t: float, data: bytes) -> None:
        if t < self._down_until:
            self._count("commands_lost_down")
            return
        try:
            cmd = decode_dac_command(data)
        except DecodeError as exc:
            self.bad_commands[exc.reason] = self.bad_commands.get(exc.reason, 0) + 1
            return
        if cmd.flags & FLAG_ENABLE and self.faults.enable_time is None:
            self._started(self.faults.on_enable(t))
        changed = self.dac.on_command(cmd, t)
        if cmd.flags & FLAG_KILL and self.dac.state == "killed":
            self.events.append({"t": t, "kind": "kill", "seq": cmd.seq})
        if changed:
            self._latch(t)

    def _latch(self, t: float) -> None:
        self._f_sat = self._lift.forces(self.amplifier.voltages(self.dac.amplitudes.tolist()))
        self.filters.schedule(t + self.delay, self._f_sat)

    # ---------------------------------------------------------------- time
    def advance(self, until: float) -> list[MocapDelivery | SyncDelivery]:
        """Integrate to host time `until` (s); return outputs due in (previous until, until]."""
        until = float(until)
        if until <= self.t:
            return []
        dac = self.dac
        vicon = self.vicon
        inbox = self._inbox
        while True:
            dac = self.dac
            t_cyc = dac.next_cycle_time
            t_cap = vicon.next_capture_time
            t_in = inbox[0][0] if inbox else math.inf
            t_act = self._actions[0][0] if self._actions else math.inf
            if t_act <= t_cyc and t_act <= t_cap and t_act <= t_in and t_act <= until:
                self._physics_to(t_act)
                _, _, what, fault = heapq.heappop(self._actions)
                self._action(t_act, what, fault)
            elif t_in <= t_cyc and t_in <= t_cap and t_in <= until:
                self._physics_to(t_in)
                _, data = inbox.popleft()
                self._process_command(t_in, data)
            elif t_cyc <= t_cap and t_cyc <= until:
                self._physics_to(t_cyc)
                self._cycle()
            elif t_cap <= until:
                self._physics_to(t_cap)
                self._capture(t_cap)
            else:
                break
        self._physics_to(until)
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
        self._started([self.faults.start(fault, max(float(now), self.t) + fault.at)])

    def fire(self, name: str, now: float) -> int:
        """Fire the scenario's waiting manual faults called name ("" = all); returns how many."""
        act = self.faults.fire(name, max(float(now), self.t))
        self._started(act)
        return len(act)

    def _started(self, actives: list[Any]) -> None:
        for a in actives:
            self.events.append({"t": a.start, "kind": "fault", "fault": a.fault.kind,
                                "name": a.fault.name, "end": a.end})
            if a.fault.kind == "emulator_restart":
                self._seq += 1
                heapq.heappush(self._actions, (a.start, self._seq, "down", a.fault))
                self._seq += 1
                heapq.heappush(self._actions, (a.end, self._seq, "up", a.fault))

    def _action(self, t: float, what: str, fault: Fault) -> None:
        if what == "down":
            self._down_until = max(self._down_until, t + fault.duration)
            self._inbox.clear()
            self.dac.amplitudes = np.zeros(4)
            self.dac.pending.clear()
            self._latch(t)
            self.events.append({"t": t, "kind": "emulator_down", "until": self._down_until})
            return
        if t < self._down_until - _EPS_T:
            return  # a later restart extended the downtime
        self.restart(t)

    def restart(self, t: float) -> None:
        """The emulator comes back at host time t (s): a fresh DAC (cycle counter from 0 at
        t, idle, zero amplitudes), Vicon frame numbers from frame_start; the robot goes on."""
        old = self.dac
        d = old.counters
        self.restarts.append({"t": t, "dac_cycles": d.cycles, "dac_applied": d.applied,
                              "dac_late": d.late, "dac_missed": d.missed,
                              "watchdog_trips": len(old.trips)})
        sc = dataclasses.replace(self.scenario.dac, clock_offset=-old.rate * t)
        self.dac = DacModel(sc, old.period, old.v_limit, t)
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
        if not fs.windows or (not fs.any_started(MOCAP_KINDS) and t_cap >= self._down_until):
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
        if t_cap < self._down_until:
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
        down = dac.next_cycle_time < self._down_until
        k, t_k, changed = dac.start_cycle()
        if down:
            dac.amplitudes = np.zeros(4)
            changed = True
        if changed:
            self._latch(t_k)
        if len(dac.trips) != self._n_trips:
            self._n_trips = len(dac.trips)
            self.events.append({"t": t_k, "kind": "watchdog_trip", "cycle": k})
        if down:
            return
        if self.faults.windows and self.faults.active("dac_sync_lost", t_k):
            self._count("syncs_suppressed")
            return
        sc = self.scenario.dac
        lat = sc.sync_latency
        if sc.sync_jitter > 0.0:
            lat = max(0.0, lat + sc.sync_jitter * float(self._rng_dac.standard_normal()))
        self._push(SyncDelivery(t_k + lat, encode_dac_sync(dac.sync_message(k))))

    def state_at(self, t: float) -> np.ndarray:
        """True state (13,) at host time t within the last substep: the interpolated mean
        motion plus, while airborne, the flapping-cycle vibration (plant_emulator.ripple)."""
        return np.array(self._state(t))

    def _state(self, t: float) -> list[float]:
        """`state_at` as 13 floats."""
        x = self._mean_state_at(t)
        rp = self.ripple
        if not rp.active or self.contact or self.crash is not None:
            return x
        phase = 2.0 * math.pi * self.dac_params.flap_frequency * self.dac.dac_time(t)
        dp, dv, dth, dom = rp.offsets(phase, self._forces)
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

    def _mean_state_at(self, t: float) -> list[float]:
        """Cycle-averaged state (13 floats, a new list) at host time t within the last
        substep (interpolated)."""
        if t >= self._tp - _EPS_T or self._tp <= self._tp_prev:
            return list(self._x)
        h = self._tp - self._tp_prev
        s = (t - self._tp_prev) / h
        if s <= 0.0:
            return list(self._x_prev)
        a, b = self._x_prev, self._x
        # cubic Hermite for position (uses the velocities as end slopes)
        s2, s3 = s * s, s * s * s
        h00, h10 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s
        h01, h11 = -2 * s3 + 3 * s2, s3 - s2
        g10, g11 = h10 * h, h11 * h
        # attitude: integrate the linearly interpolated body rate from the start of the step
        tau = s * h
        c = tau * tau / (2.0 * h)
        wx, wy, wz = a[10], a[11], a[12]
        q = quat_mul_exp1(a[6:10], wx * tau + (b[10] - wx) * c, wy * tau + (b[11] - wy) * c,
                         wz * tau + (b[12] - wz) * c)
        return [h00 * a[0] + g10 * a[3] + h01 * b[0] + g11 * b[3],
                h00 * a[1] + g10 * a[4] + h01 * b[1] + g11 * b[4],
                h00 * a[2] + g10 * a[5] + h01 * b[2] + g11 * b[5],
                a[3] + s * (b[3] - a[3]), a[4] + s * (b[4] - a[4]), a[5] + s * (b[5] - a[5]),
                q[0], q[1], q[2], q[3],
                wx + s * (b[10] - wx), wy + s * (b[11] - wy), wz + s * (b[12] - wz)]

    def _physics_to(self, t: float) -> None:
        while self._tp < t - _EPS_T:
            self._substep()

    def _substep(self) -> None:
        t = self._tp
        t1 = self.t0 + (self._n + 1) * self.h
        x = self._x
        if self.crash is None:
            xn = x
            self._external(x, t, t1 - t)
            ts = self.filters.next_change_time()
            if self._split and t < ts < t1:
                # a filter much faster than the step is a near-discontinuity: step to it
                xn = self._rk4(xn, t, ts)
                t = ts
            xn = self._rk4(xn, t, t1)
        else:
            self._forces = self.filters.advance(t1)
            self._u = (self._alloc @ np.array(self._forces)).tolist()
            xn = x
        self.disturbance.step(t1 - self._tp)
        self._x_prev = x
        self._tp_prev = self._tp
        self._x = xn
        self._tp = t1
        self._n += 1

    def _external(self, x: list[float], t: float, h: float) -> None:
        """Inputs held over the substep [t, t + h] from its start state x (13 floats): the
        thrust factor (downwash, ground effect), a wrapped tether's lift loss, and the external
        force (world) and torque (body) of the random walks, the tether and impulse faults."""
        fe, te, va = self.disturbance.state()
        k = self.aero.thrust_factor(x, va, h) if self.aero.active else 1.0
        scale = [k, k, k, k]
        tether = self.tether
        if tether is not None:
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
        kap = self.scenario.aero.rate_lift_sensitivity
        if kap > 0.0:
            f0, f1, f2, f3 = self._forces
            g0, g1 = max(0.0, f0) * scale[0], max(0.0, f1) * scale[1]
            g2, g3 = max(0.0, f2) * scale[2], max(0.0, f3) * scale[3]
            a, b, aa, ab, bb = self._arms
            dyn = self._dyn
            dyn.mxx = kap * (aa[0] * g0 + aa[1] * g1 + aa[2] * g2 + aa[3] * g3)
            dyn.mxy = dyn.myx = kap * (ab[0] * g0 + ab[1] * g1 + ab[2] * g2 + ab[3] * g3)
            dyn.myy = kap * (bb[0] * g0 + bb[1] * g1 + bb[2] * g2 + bb[3] * g3)
            dyn.cfx = kap * (a[0] * g0 + a[1] * g1 + a[2] * g2 + a[3] * g3)
            dyn.cfy = kap * (b[0] * g0 + b[1] * g1 + b[2] * g2 + b[3] * g3)
        self.thrust_factor = k
        self._scale = scale
        self._uniform = scale[0] == scale[1] == scale[2] == scale[3]
        self._fe, self._te, self._va = fe, te, va

    def _wrench(self, f: list[float]) -> list[float]:
        """[F, tau_x, tau_y] of unit forces f (4 floats) by the standard allocation, true
        arms, each module's lift scaled by the substep's thrust factors."""
        f0, f1, f2, f3 = f
        sc = self._scale
        if self._uniform:
            k = sc[0]
            if k != 1.0:
                f0, f1, f2, f3 = k * f0, k * f1, k * f2, k * f3
        else:
            f0, f1, f2, f3 = sc[0] * f0, sc[1] * f1, sc[2] * f2, sc[3] * f3
        return [f0 + f1 + f2 + f3, self._lx * (-f0 + f1 + f2 - f3),
                self._ly * (-f0 - f1 + f2 + f3)]

    def _rk4(self, x: list[float], t: float, t1: float) -> list[float]:
        """One RK4 step from t to t1 with the stage inputs from the exact filter."""
        h = t1 - t
        filt = self.filters
        u0 = self._wrench(self._forces)
        um = self._wrench(filt.advance(t + 0.5 * h))
        f1 = filt.advance(t1)
        u1 = self._wrench(f1)
        te = self._te
        xn, k1 = self._dyn.rk4(x, u0, um, u1, h, self._fe, te, self._va)
        self._forces = f1
        self._u = u1
        xn = self._ground(x, xn, k1, u0, te, t1, h)
        self._check_arena(xn, t1)
        return xn

    # ---------------------------------------------------------------- ground and crashes
    def _ground(self, x: list[float], xn: list[float], k1: list[float], u0: list[float],
                te: list[float], t1: float, h: float) -> list[float]:
        """Floor contact over the step x -> xn (13 floats each; xn is changed in place) with
        k1 the derivative at its start, u0 [F, tau_x, tau_y] and te tau_ext there."""
        g = self.scenario.ground
        if self.contact:
            if k1[5] > 0.0:
                self.contact = False
                self.takeoffs += 1
                self.events.append({"t": t1, "kind": "takeoff"})
                if self.faults.takeoff_time is None:
                    self._started(self.faults.on_takeoff(t1))
                if xn[2] < 0.0:
                    xn[2] = 0.0
                return xn
            m = self.params.mass
            normal = -m * k1[5]
            xn[2] = 0.0
            xn[5] = 0.0
            vx, vy = x[3], x[4]
            fx, fy = m * k1[3], m * k1[4]
            speed = math.hypot(vx, vy)
            fmag = math.hypot(fx, fy)
            fric = g.friction * normal
            if speed < 1e-6 and fmag <= fric:
                xn[0], xn[1] = x[0], x[1]
                xn[3] = xn[4] = 0.0
            else:
                dx, dy = (vx / speed, vy / speed) if speed >= 1e-6 else (fx / fmag, fy / fmag)
                c = h / m
                nx, ny = vx + (fx - fric * dx) * c, vy + (fy - fric * dy) * c
                if nx * dx + ny * dy < 0.0 and fmag <= fric:
                    nx = ny = 0.0
                xn[3], xn[4] = nx, ny
                xn[0] = x[0] + 0.5 * (vx + nx) * h
                xn[1] = x[1] + 0.5 * (vy + ny) * h
            if math.hypot(u0[1] + te[0], u0[2] + te[1]) <= normal * g.foot_radius:
                xn[6:10] = _settle(x[6:10], min(1.0, h / g.settle_time))
                xn[10] = xn[11] = xn[12] = 0.0
            tilt = _tilt_deg(xn)
            if tilt > g.crash_tilt_deg:
                self._crash(t1, "tipped_over", xn, tilt, "tipped over while on the floor")
            return xn
        if xn[2] < 0.0:
            vz = xn[5]
            tilt = _tilt_deg(xn)
            speed = max(0.0, -vz)
            xn[2] = 0.0
            self.contact = True
            self.touchdowns += 1
            self.events.append({"t": t1, "kind": "touchdown", "speed": speed, "tilt_deg": tilt})
            if speed > g.crash_speed:
                self._crash(t1, "hard_impact", xn, tilt,
                            f"touchdown at {speed:.2f} m/s > {g.crash_speed} m/s")
            elif tilt > g.crash_tilt_deg:
                self._crash(t1, "tilted_impact", xn, tilt,
                            f"touchdown tilted {tilt:.1f} deg > {g.crash_tilt_deg} deg")
            xn[5] = 0.0
            xn[10] = xn[11] = xn[12] = 0.0
        return xn

    def _check_arena(self, xn: list[float], t1: float) -> None:
        if self.crash is not None:
            return
        lo, hi = self._arena
        x, y, z = xn[0], xn[1], xn[2]
        if (lo[0] <= x <= hi[0]) and (lo[1] <= y <= hi[1]) and (lo[2] <= z <= hi[2]):
            return
        self._crash(t1, "left_arena", xn, _tilt_deg(xn),
                    f"position {np.round(np.array(xn[0:3]), 3).tolist()} m outside the arena")
        for i in range(3):
            xn[i] = min(hi[i], max(lo[i], xn[i]))

    def _crash(self, t: float, reason: str, xn: list[float], tilt: float,
               detail: str) -> None:
        if self.crash is not None:
            return
        self.crash = CrashInfo(t, reason, (float(xn[0]), float(xn[1]), float(xn[2])),
                               (float(xn[3]), float(xn[4]), float(xn[5])), tilt, detail)
        self.events.append({"t": t, "kind": "crash", "reason": reason, "detail": detail})
        for i in (3, 4, 5, 10, 11, 12):
            xn[i] = 0.0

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
            "substeps": self._n,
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
        }
