"""NMPC demonstrations: closed-loop lockstep rollouts of the ancillary NMPC (Methods).

At every control step (0.005 s, the paper's) the NMPC is solved from the plant's true state,
u*_0 is applied for one step, and the step records x_mpc, u_mpc, the sensitivity K_t and the
solve statistics. The plant is pluggable (`Plant`): `ModelPlant` is the tube setting of the
paper (the nominal model with bounded random-walk disturbances w in W); `EmulatorPlant`
runs the emulator's core (plant_emulator.core.PlantCore) fed through the flight server's
amplitude allocator and the DAC command codec.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from flight_server.control import AmplitudeAllocator
from plant_emulator import CrashInfo, PlantCore, load_scenario
from protocol import FLAG_ENABLE, DacCommand, ReferenceArtifact, encode_dac_command
from robot_model import (
    DEFAULT_ACTUATORS_TOML,
    NU,
    NX,
    RobotParams,
    allocate_unit_forces,
    forces_to_wrench,
    load_actuators,
    rk4_step,
)
from rtmpc.expert.nmpc import Nmpc, NmpcSolution
from rtmpc.expert.sensitivity import KktSensitivity, SensitivityError

CONTROL_DT = 0.005  # s, the paper's control / simulation step

WRAP_DURATION = 0.5
"""s, mean time a wrapped tether stays on the airframe (configs/scenarios/nominal.toml)."""
WRAP_LIFT_LOSS = 0.15
"""Lift fraction one module loses to wing-tether collisions while wrapped (nominal.toml)."""
WRAP_TORQUE = 3.0e-6
"""N m, the wrapped wire's pull at the airframe's edge: ~0.2 mN (the ~17 mg of wire the robot
carries plus its drag) at the 1.5 cm wrap lever of nominal.toml."""
SNAG_FORCE = 1.5e-3
"""N, the largest pull of a tether snag towards its anchor (configs/scenarios/nominal.toml)."""
SNAG_DURATION = 0.03
"""s, mean time a snag holds (configs/scenarios/nominal.toml)."""
SNAG_ANCHOR = (0.0, 0.2, 1.0)
"""m (world), the tether's anchor, where a snag pulls towards (configs/scenarios/nominal.toml)."""


class Plant(Protocol):
    """A simulated robot advanced in lockstep with the controller."""

    def reset(self, x0: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Start at x0 (13,) with randomness from rng; returns the true state."""
        ...

    def step(self, u: np.ndarray, dt: float) -> np.ndarray:
        """Hold u = [F, tau_x, tau_y] for dt (s); returns the true state (13,)."""
        ...


@dataclass(frozen=True)
class DisturbanceSet:
    """W: bounded random walks of F_ext (world, N) and tau_ext (body, N m), per axis, a bound
    on the per-module lift calibration error, and tether wraps after body flips.

    Each wrench component walks with std sigma (per sqrt(s)) and is reflected at +-max, as the
    emulator's disturbances (plant_emulator.scenario.DisturbanceScenario). mapping_error
    (dimensionless, >= 0): each module's true lift may be (1 + e_i) x the calibrated one with
    |e_i| <= mapping_error, as the emulator's actuator mapping error; the tube's rollouts fly
    the corners of that box (`mapping_vertex`).

    Tether wraps (the paper's power tether "wrapped around the airframe during the second and
    sixth flips"; the emulator's [tether] wraps): each completed body flip (body z through
    inverted and back upright) starts a wrap with probability wrap_probability; for an
    exponential time of mean wrap_duration (s) a random module loses wrap_lift_loss of its
    lift and the wire, pulling at the airframe's edge, adds a body torque of wrap_torque (N m)
    about a random horizontal body axis.

    Tether snags (the emulator's [tether] snags): Poisson events at snag_rate (1/s); each
    pulls towards snag_anchor (m, world) with a uniform [0.5, 1] x snag_force (N) for an
    exponential time of mean snag_duration (s). The emulator's rate is one a minute; a tube
    raises it so that its rollouts meet snags at every phase of the trajectory.

    rig_family (count, 0: none): the tube's rollout i flies training rig i mod rig_family of
    the nominal scenario's rig family (rtmpc.expert.family): its mass, inertia, arms and
    per-module calibration errors, in place of the mapping_error corners.
    """

    force_max: tuple[float, float, float] = (0.0, 0.0, 0.0)
    force_sigma: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_max: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_sigma: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mapping_error: float = 0.0
    wrap_probability: float = 0.0
    wrap_duration: float = WRAP_DURATION
    wrap_lift_loss: float = WRAP_LIFT_LOSS
    wrap_torque: float = WRAP_TORQUE
    rig_family: int = 0
    snag_rate: float = 0.0
    snag_force: float = SNAG_FORCE
    snag_duration: float = SNAG_DURATION
    snag_anchor: tuple[float, float, float] = SNAG_ANCHOR

    def __post_init__(self) -> None:
        if self.rig_family < 0:
            raise ValueError(f"rig_family must be >= 0 rigs, got {self.rig_family}")
        if self.rig_family and self.mapping_error > 0:
            raise ValueError("rig_family draws each rig's own calibration errors: give it or "
                             "mapping_error, not both")
        if not 0.0 <= self.mapping_error < 1.0:
            raise ValueError(f"mapping_error must be in [0, 1), got {self.mapping_error}")
        if not 0.0 <= self.wrap_probability <= 1.0:
            raise ValueError(f"wrap_probability must be in [0, 1], got {self.wrap_probability}")
        if not self.wrap_duration > 0.0:
            raise ValueError(f"wrap_duration must be > 0 s, got {self.wrap_duration}")
        if not 0.0 <= self.wrap_lift_loss < 1.0:
            raise ValueError(f"wrap_lift_loss must be in [0, 1), got {self.wrap_lift_loss}")
        if not self.wrap_torque >= 0.0:
            raise ValueError(f"wrap_torque must be >= 0 N m, got {self.wrap_torque}")
        if not 0.0 <= self.snag_rate <= 100.0:
            raise ValueError(f"snag_rate must be in [0, 100] per s, got {self.snag_rate}")
        if not self.snag_force >= 0.0:
            raise ValueError(f"snag_force must be >= 0 N, got {self.snag_force}")
        if not self.snag_duration > 0.0:
            raise ValueError(f"snag_duration must be > 0 s, got {self.snag_duration}")

    def mapping_vertex(self, index: int) -> np.ndarray:
        """Per-module lift errors e (4,) of corner `index` mod 16 of the box |e_i| <=
        mapping_error: bit i of the index set gives e_i = -mapping_error, clear +."""
        k = index % 16
        return np.array([-1.0 if (k >> i) & 1 else 1.0 for i in range(4)]) * self.mapping_error

    @property
    def is_zero(self) -> bool:
        return not any(self.force_max) and not any(self.torque_max)

    def sample_start(self, rng: np.random.Generator) -> np.ndarray:
        """Initial [F_ext, tau_ext] (6,), uniform in the box."""
        hi = np.concatenate((self.force_max, self.torque_max))
        return rng.uniform(-1.0, 1.0, 6) * hi

    def walk(self, w: np.ndarray, dt: float, rng: np.random.Generator) -> np.ndarray:
        """One random-walk step of [F_ext, tau_ext] (6,), reflected into the box."""
        hi = np.concatenate((self.force_max, self.torque_max))
        sig = np.concatenate((self.force_sigma, self.torque_sigma))
        w = w + sig * np.sqrt(dt) * rng.standard_normal(6)
        # reflect at +-hi (zero-width components stay at zero)
        span = np.where(hi > 0, 4.0 * hi, 1.0)
        y = np.mod(w + hi, span)
        return np.where(hi > 0, np.where(y > 2 * hi, 4 * hi - y, y) - hi, 0.0)


class ModelPlant:
    """The nominal model (robot_model RK4) with disturbances w in W and a flat floor at z = 0.

    The floor: a step that would end below z = 0 ends on it, at rest (v = 0, omega = 0,
    attitude kept): a resting robot on its legs. `substeps` RK4 steps per control step.
    lift_error (4,) or None: per-module calibration errors e_i; the command u is split into
    unit forces as the flight server's allocator does (robot_model.allocation), each module
    delivers (1 + e_i) x its force, and the plant feels the wrench of those. W's tether wraps
    (DisturbanceSet) act likewise on the wrapped module, and their edge pull as a body torque;
    `wraps` lists them as (t, module, duration) (s, index, s). W's tether snags add their pull
    to F_ext; `snags` lists them as (t, force, duration) (s, N, s).
    """

    def __init__(self, params: RobotParams, disturbance: DisturbanceSet | None = None,
                 substeps: int = 1, ground: bool = True,
                 lift_error: np.ndarray | None = None) -> None:
        self.params = params
        self.disturbance = disturbance or DisturbanceSet()
        self.substeps = substeps
        self.ground = ground
        self.lift_gain: np.ndarray | None = None
        if lift_error is not None:
            e = np.asarray(lift_error, dtype=float)
            if e.shape != (4,) or np.any(e <= -1.0):
                raise ValueError(f"lift_error must be 4 errors > -1, got {lift_error!r}")
            self.lift_gain = 1.0 + e
        self.x = np.zeros(NX)
        self.w = np.zeros(6)
        self._rng = np.random.default_rng(0)
        self._reset_wraps()

    def _reset_wraps(self) -> None:
        self.t = 0.0
        self._inverted = False
        self._wrap_until = -np.inf
        self._wrap_module = -1
        self._wrap_tau = np.zeros(3)
        self.wraps: list[tuple[float, int, float]] = []
        self._snag_until = -np.inf
        self._snag_force = 0.0
        self._next_snag = self._draw_snag(0.0)
        self.snags: list[tuple[float, float, float]] = []

    def _draw_snag(self, after: float) -> float:
        """Start time (s) of the next snag after `after`; no draw when W has none."""
        d = self.disturbance
        if d.snag_rate <= 0.0 or d.snag_force <= 0.0:
            return np.inf
        return after + float(self._rng.exponential(1.0 / d.snag_rate))

    def _snag_events(self) -> None:
        """Snags starting by now (self.t) begin: a force and a duration each."""
        d = self.disturbance
        while self.t >= self._next_snag:
            start = self._next_snag
            dur = float(self._rng.exponential(d.snag_duration))
            self._snag_force = d.snag_force * float(self._rng.uniform(0.5, 1.0))
            self._snag_until = start + dur
            self.snags.append((start, self._snag_force, dur))
            self._next_snag = self._draw_snag(start)

    @property
    def snagged(self) -> bool:
        """Whether a tether snag pulls now."""
        return self.t < self._snag_until

    def reset(self, x0: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        self.x = np.asarray(x0, dtype=float).copy()
        self._rng = rng
        self.w = self.disturbance.sample_start(rng)
        self._reset_wraps()
        return self.x.copy()

    @property
    def wrench(self) -> np.ndarray:
        """Current [F_ext (world, N), tau_ext (body, N m)] (6,), a wrap's edge pull and a
        snag's pull towards the anchor included."""
        w = self.w.copy()
        if self.wrapped:
            w[3:] += self._wrap_tau
        if self.snagged:
            r = np.asarray(self.disturbance.snag_anchor) - self.x[0:3]
            n = float(np.linalg.norm(r))
            if n > 0.0:
                w[:3] += self._snag_force * r / n
        return w

    @property
    def wrapped(self) -> bool:
        """Whether a tether wrap acts now."""
        return self.t < self._wrap_until

    def delivered(self, u: np.ndarray) -> np.ndarray:
        """The wrench [F, tau_x, tau_y] the modules deliver for the command u (3,)."""
        gain = self.lift_gain
        if self.wrapped:
            gain = (np.ones(4) if gain is None else gain.copy())
            gain[self._wrap_module] *= 1.0 - self.disturbance.wrap_lift_loss
        if gain is None:
            return np.asarray(u, dtype=float)
        p = self.params
        f = allocate_unit_forces(u, p.arm_x, p.arm_y) * gain
        return forces_to_wrench(f, p.arm_x, p.arm_y)

    def _flip_events(self) -> None:
        """A completed flip (body z through inverted and back upright) may start a wrap."""
        d = self.disturbance
        bzz = 1.0 - 2.0 * (self.x[7] ** 2 + self.x[8] ** 2)  # world z of body z
        if not self._inverted and bzz < -0.5:
            self._inverted = True
        elif self._inverted and bzz > 0.5:
            self._inverted = False
            if d.wrap_probability > 0.0 and self._rng.random() < d.wrap_probability:
                dur = float(self._rng.exponential(d.wrap_duration))
                ang = float(self._rng.uniform(0.0, 2.0 * np.pi))
                self._wrap_module = int(self._rng.integers(0, 4))
                self._wrap_tau = d.wrap_torque * np.array([np.cos(ang), np.sin(ang), 0.0])
                self._wrap_until = self.t + dur
                self.wraps.append((self.t, self._wrap_module, dur))

    def step(self, u: np.ndarray, dt: float) -> np.ndarray:
        h = dt / self.substeps
        self._snag_events()
        x = self.x
        u = self.delivered(u)
        for _ in range(self.substeps):
            w = self.wrench
            x = rk4_step(x, u, h, self.params, f_ext=w[:3], tau_ext=w[3:])
            if not self.disturbance.is_zero:
                self.w = self.disturbance.walk(self.w, h, self._rng)
        if self.ground and x[2] < 0.0:
            x = x.copy()
            x[2] = 0.0
            x[3:6] = 0.0
            x[10:13] = 0.0
        self.x = x
        self.t += dt
        self._flip_events()
        return x.copy()


@dataclass(frozen=True)
class Demonstration:
    """One closed-loop rollout. T steps of dt (s).

    t (T,); x_mpc (T, 13) the true state at each step; u_mpc (T, 3) the applied u*_0;
    K (T, 3, 13) sensitivities (NaN where not computed); iterations (T,), solve_time (T,) s,
    success (T,) bool; x_final (13,); wrench (T, 6) the plant's [F_ext, tau_ext] if known;
    sensitivity_time (T,) s, wall time of each K evaluation (NaN where not computed).
    """

    name: str
    dt: float
    t: np.ndarray
    x_mpc: np.ndarray
    u_mpc: np.ndarray
    K: np.ndarray
    iterations: np.ndarray
    solve_time: np.ndarray
    success: np.ndarray
    x_final: np.ndarray
    wrench: np.ndarray
    notes: tuple[str, ...] = field(default=())
    sensitivity_time: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def failures(self) -> int:
        return int(np.sum(~self.success))

    def arrays(self) -> dict[str, np.ndarray]:
        """Everything as named arrays (for .npz files)."""
        return {"t": self.t, "x_mpc": self.x_mpc, "u_mpc": self.u_mpc, "K": self.K,
                "iterations": self.iterations, "solve_time": self.solve_time,
                "success": self.success.astype(np.float64), "x_final": self.x_final,
                "wrench": self.wrench, "sensitivity_time": self.sensitivity_time}


def _fallback_input(prev: NmpcSolution | None, t: float, ref: ReferenceArtifact,
                    step: float) -> np.ndarray:
    """The previous plan's input at t, else the reference input (when a solve fails)."""
    if prev is not None:
        k = min(int((t - prev.t) / step), prev.U.shape[0] - 1)
        return prev.U[max(k, 0)].copy()
    i = min(round(t / ref.dt), ref.t.size - 1)
    return ref.u[i].copy()


def run_demonstration(nmpc: Nmpc, ref: ReferenceArtifact, plant: Plant,
                      rng: np.random.Generator, *, x0: np.ndarray | None = None,
                      sensitivity: KktSensitivity | None = None, dt: float = CONTROL_DT,
                      duration: float | None = None,
                      progress: Callable[[int], None] | None = None) -> Demonstration:
    """Fly `ref` with the NMPC on `plant` in lockstep for `duration` s (default: the whole ref).

    x0 defaults to the reference's first state. `progress(k)` is called after every step.
    A failed solve applies the previous plan's input (recorded as a failure).
    """
    nmpc.reset()
    total = ref.duration if duration is None else duration
    steps = int(np.floor(total / dt + 1e-9))
    x = plant.reset(ref.x[0] if x0 is None else np.asarray(x0, dtype=float), rng)
    t_arr = dt * np.arange(steps)
    xs = np.empty((steps, NX))
    us = np.empty((steps, NU))
    ks = np.full((steps, NU, NX), np.nan)
    its = np.zeros(steps, dtype=np.int64)
    tms = np.zeros(steps)
    ok = np.zeros(steps, dtype=bool)
    wr = np.full((steps, 6), np.nan)
    st = np.full(steps, np.nan)
    notes: list[str] = []
    last_good: NmpcSolution | None = None
    for k in range(steps):
        t = float(t_arr[k])
        xs[k] = x
        if isinstance(plant, ModelPlant):
            wr[k] = plant.wrench
        sol = nmpc.solve(x, t, ref)
        its[k] = sol.stats.iterations
        tms[k] = sol.stats.time
        ok[k] = sol.stats.success
        if sol.stats.success:
            u = sol.u0
            last_good = sol
            if sensitivity is not None:
                t0 = time.perf_counter()  # a measurement for reports, not a control input
                try:
                    ks[k] = sensitivity(sol).K
                except SensitivityError as exc:
                    notes.append(str(exc))
                st[k] = time.perf_counter() - t0
        else:
            u = _fallback_input(last_good, t, ref, nmpc.cfg.step)
            notes.append(f"t={t:.3f} s: {sol.stats.status}")
        us[k] = u
        x = plant.step(u, dt)
        if progress is not None:
            progress(k)
    return Demonstration(name=ref.name, dt=dt, t=t_arr, x_mpc=xs, u_mpc=us, K=ks,
                         iterations=its, solve_time=tms, success=ok, x_final=x, wrench=wr,
                         notes=tuple(notes), sensitivity_time=st)


class EmulatorPlant:
    """The emulator's sans-I/O core (plant_emulator.core.PlantCore) as a lockstep plant.

    Each step turns u into four amplitudes with the flight server's allocator
    (flight_server.amplitudes.AmplitudeAllocator, the server's calibration), sends one DAC
    command for the next flapping cycle and advances the emulator by dt. The state returned is
    the emulator's true state; actuator filter, delay, saturation, mapping error,
    disturbances and the floor are the scenario's. `commands` counts the DAC commands sent,
    `last_amplitudes` (4,) V holds the latest ones; `crash` is the core's crash record.
    """

    def __init__(self, params: RobotParams, scenario: str = "nominal",
                 actuators: str | None = None) -> None:
        self.params = params
        self.scenario = load_scenario(scenario)
        self.bank, self.dac = load_actuators(actuators or DEFAULT_ACTUATORS_TOML)
        self.core: PlantCore | None = None
        self.t = 0.0
        self.seq = 0
        self.last_amplitudes = np.zeros(4)

    @property
    def commands(self) -> int:
        return self.seq

    @property
    def crash(self) -> CrashInfo | None:
        """The emulator core's crash record or None."""
        return None if self.core is None else self.core.crash

    def reset(self, x0: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        self.core = PlantCore(self.params, self.bank, self.dac, self.scenario, rng,
                              x0=np.asarray(x0, dtype=float), t0=0.0)
        self._alloc = AmplitudeAllocator(self.bank, self.params)
        self.t = 0.0
        self.seq = 0
        self.last_amplitudes = np.zeros(4)
        return np.asarray(self.core.x, dtype=float).copy()

    def step(self, u: np.ndarray, dt: float) -> np.ndarray:
        core = self.core
        if core is None:
            raise RuntimeError("EmulatorPlant.step before reset")
        amps = self._alloc(np.asarray(u, dtype=float))
        self.last_amplitudes = np.array(amps, dtype=float)
        self.seq += 1
        cmd = DacCommand(seq=self.seq, cycle=core.dac.k_next,
                         amplitudes=(float(amps[0]), float(amps[1]), float(amps[2]),
                                     float(amps[3])),
                         flags=FLAG_ENABLE, sent_at=self.t)
        core.receive_command(encode_dac_command(cmd), self.t)
        self.t += dt
        core.advance(self.t)
        return np.asarray(core.x, dtype=float).copy()
