"""Closed-loop lockstep evaluation of a policy or of the NMPC expert (rtmpc.lockstep).

A flight: the server core (UKF in the loop, tube monitor, fallback, allocation, phase lock)
against the emulator core of a scenario on a virtual clock: `arm` at 0.5 s, `fly NAME` at
1.0 s from rest at the start point, until 0.3 s after LANDED (or KILLED, or a crash, or a
timeout of the trajectory's duration + 4 s). The random seed drives the emulator (Vicon
noise and timing, disturbance walks, wind gusts).

- A policy flies as the server flies it: `fly NAME controller=nn` with the artifact loaded into
  the core (PolicyRuntime at the core's feedback rate, 1 kHz, tube monitor on unless asked).
- The expert flies in the same place: an `NmpcController` takes the policy's slot in the core
  (same estimate in, same wrench out, same allocation, delays and plant), solving the NMPC
  from the UKF estimate every `expert_period` s (0.005 s: the expert's 200 Hz rate, the one
  its demonstrations were recorded at) and holding u between solves, with no tube monitor.
- `AlignedNmpcController` is the same NMPC fed what the network is fed: the attitude and body
  rates turned about body z onto the expert's heading (frame alignment), its torque turned
  back into the body frame. A policy that imitated the expert perfectly flies like this one,
  not like the NMPC that sees the yaw.
Both are measured with rtmpc.metrics over the trajectory's maneuver segments; each flight's
metrics also list the emulator's disturbance events (`plant_events`: tether wraps and snags,
injected faults, a crash) at trajectory time, so a failure can be put next to its cause.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flight_server.core import FlightCore, build_core
from flight_server.modes import Mode
from protocol.artifacts import PolicyArtifact, ReferenceArtifact
from rtmpc.lockstep import DEFAULT_CONFIG, LockstepResult, Step, make_pair, run_lockstep
from rtmpc.metrics import FlightRecord, aggregate, flight_metrics, plant_events

ARM_AT = 0.5
FLY_AT = 1.0
SETTLE = 0.3  # s on the ground after LANDED before the flight is judged


class NmpcController:
    """The NMPC in the policy's slot of the core: same call as PolicyRuntime.

    Solves at t_traj = 0, period, 2 period, ... from the estimate (warm-started along the
    flight) and holds u in between. `solves` counts them, `failures` the unsuccessful ones
    (the previous plan's input is applied then).
    """

    def __init__(self, nmpc: Any, ref: ReferenceArtifact, period: float = 0.005) -> None:
        self.nmpc = nmpc
        self.ref = ref
        self.period = period
        self.omega_nn = np.zeros(3)
        self.u = np.zeros(3)
        self._next = 0.0
        self._last: Any = None
        self.solves = 0
        self.failures = 0
        nmpc.reset()

    def __call__(self, p: np.ndarray, v: np.ndarray, q: np.ndarray, omega: np.ndarray,
                 t: float, out: np.ndarray | None = None) -> np.ndarray:
        self.omega_nn[:] = omega
        if t >= self._next - 1e-9 and t <= self.ref.duration + self.period:
            k = round(t / self.period)
            tk = k * self.period
            x = np.concatenate((p, v, q / np.linalg.norm(q), omega))
            sol = self.nmpc.solve(x, min(tk, self.ref.duration), self.ref)
            self.solves += 1
            if sol.stats.success:
                self.u[:] = sol.u0
                self._last = sol
            else:
                self.failures += 1
                if self._last is not None:
                    j = min(int((tk - self._last.t) / self.nmpc.cfg.step),
                            self._last.U.shape[0] - 1)
                    self.u[:] = self._last.U[max(j, 0)]
            self._next = tk + self.period
        if out is None:
            out = np.empty(3)
        out[:] = self.u
        return out


class AlignedNmpcController(NmpcController):
    """The NMPC in a policy's slot, beside the policy's tube monitor: `omega_nn` (what the
    monitor checks) is the body rate turned about body z onto r1 (T, 3), the expert's body
    x-axis on the grid of step `dt` s (a policy artifact's r1_mpc), as for the MLP. With
    `aligned` (default) the NMPC is also fed that state (q, omega turned onto r1, as
    flight_server.alignment does for the network) and its torque, in that frame, is turned
    back into the body frame (tau = R_match^T tau_nn): it cannot see or regulate the yaw, as
    the network cannot. Without, it is fed the state itself."""

    def __init__(self, nmpc: Any, ref: ReferenceArtifact, r1: np.ndarray, dt: float,
                 period: float = 0.005, aligned: bool = True) -> None:
        super().__init__(nmpc, ref, period)
        self.r1 = np.asarray(r1, dtype=float)
        self.dt = float(dt)
        self.aligned = aligned
        self._u_nn = np.zeros(3)

    def __call__(self, p: np.ndarray, v: np.ndarray, q: np.ndarray, omega: np.ndarray,
                 t: float, out: np.ndarray | None = None) -> np.ndarray:
        from flight_server.alignment import align

        k = int(np.clip(round(t / self.dt), 0, self.r1.shape[0] - 1))
        q_nn, w_nn, r_match = align(np.asarray(q, dtype=float)[None],
                                    np.asarray(omega, dtype=float)[None], self.r1[k][None])
        if out is None:
            out = np.empty(3)
        if not self.aligned:
            super().__call__(p, v, q, omega, t, out)
            self.omega_nn[:] = w_nn[0]
            return out
        super().__call__(p, v, q_nn[0], w_nn[0], t, self._u_nn)
        tau = r_match[0].T @ np.array([self._u_nn[1], self._u_nn[2], 0.0])
        out[0] = self._u_nn[0]
        out[1] = tau[0]
        out[2] = tau[1]
        return out


@dataclass
class Flight:
    """One lockstep flight and its metrics (rtmpc.metrics keys + flips, crash)."""

    name: str
    seed: int
    scenario: str
    metrics: dict[str, Any]
    result: LockstepResult
    t_start: float | None
    extra: dict[str, Any] = field(default_factory=dict)

    def tracking_samples(self, dt: float, duration: float) -> tuple[np.ndarray, np.ndarray]:
        """(t_traj (M,), truth x (M, 13)) every dt s of trajectory time while TRACKING."""
        if self.t_start is None:
            return np.zeros(0), np.zeros((0, 13))
        tt = self.result.t - self.t_start
        modes = self.result.modes()
        keep = []
        nxt = 0.0
        for i, m in enumerate(modes):
            if not m.startswith("TRACKING") or tt[i] < nxt - 1e-9:
                continue
            if tt[i] > duration + 1e-9:
                break
            keep.append(i)
            nxt = round(tt[i] / dt) * dt + dt
        idx = np.asarray(keep, dtype=int)
        return np.round(tt[idx] / dt) * dt, self.result.x[idx]


def _install(core: FlightCore, make: Callable[[FlightCore], Any] | None, tube: bool) -> None:
    """After `fly` is accepted, put `make(core)` in the policy slot and/or drop the monitor."""
    orig = core.request

    def request(cmd: str, args: dict[str, Any], now: float) -> tuple[bool, dict | str]:
        ok, res = orig(cmd, args, now)
        if ok and cmd == "fly" and core.modes.mode is Mode.TRACKING:
            if make is not None:
                core.flight.policy = make(core)
            if not tube:
                core.flight.tube = None
        return ok, res

    core.request = request  # type: ignore[method-assign]


def fly(ref: ReferenceArtifact, *, policy: PolicyArtifact | None = None,
        controller: Callable[[FlightCore], Any] | None = None, scenario: str = "nominal",
        seed: int = 0, tube: bool = True, config: Path = DEFAULT_CONFIG,
        core: FlightCore | None = None) -> Flight:
    """One lockstep flight of `ref` with a policy artifact (or a controller in its slot)."""
    if core is None:
        core = build_core(config)
    core.references[ref.name] = ref
    if policy is not None:
        core.policies[ref.name] = policy
    elif ref.name not in core.policies:
        raise ValueError(f"no policy for {ref.name!r}: give policy= (controller= replaces it "
                         "after takeoff, but `fly` needs one to accept)")
    _install(core, controller, tube)
    core, plant = make_pair(scenario, seed, core=core)
    steps = [Step(ARM_AT, "arm"), Step(FLY_AT, "fly", {"name": ref.name, "controller": "nn"})]

    landed_at: list[float] = []

    def stop(c: FlightCore, p: Any) -> bool:
        # settle for SETTLE s on the ground before judging "landed upright and at rest"
        if c.modes.mode is Mode.LANDED:
            if not landed_at:
                landed_at.append(float(p.t))
            return float(p.t) - landed_at[0] >= SETTLE
        return c.modes.mode is Mode.KILLED or p.crash is not None

    res = run_lockstep(core, plant, steps, FLY_AT + ref.duration + 4.0, stop=stop)
    ts = res.t_mode_start("TRACKING")
    t_traj = res.column("t_traj")
    modes = res.modes()
    tracked = max((float(tt) for tt, m in zip(t_traj, modes, strict=True)
                   if m.startswith("TRACKING")), default=-1.0)
    seg_end = max(b for _, b in ref.segments)
    completed = core.modes.mode is Mode.LANDED and tracked >= seg_end
    crash = None if plant.crash is None else str(plant.crash)
    rec = FlightRecord(res.t, res.x, ts if ts is not None else FLY_AT, crash, completed,
                       core.counters["tube_exits"], core.counters["fallback_engaged"] > 0)
    try:
        m = flight_metrics(rec, ref)
    except ValueError:  # the flight ended before the maneuver segment (a crash)
        nan = float("nan")
        m = {"success": False, "rms_lateral_cm": nan, "rms_altitude_cm": nan,
             "rms_position_cm": nan, "max_speed_cms": nan, "mean_speed_cms": nan,
             "max_accel_ms2": nan, "max_body_angle_deg": nan, "max_angular_speed_dps": nan,
             "tube_exits": rec.tube_exits, "fallback_engaged": rec.fallback_engaged,
             "tick_late_p99_us": None, "dac_missed": None, "flips_completed": 0,
             "crash": crash or "no maneuver flown"}
    m["plant_events"] = plant_events(plant.drain_events(), ts)
    return Flight(ref.name, seed, scenario, m, res, ts)


def evaluate_policy(ref: ReferenceArtifact, policy: PolicyArtifact, *, scenario: str = "nominal",
                    seeds: list[int], tube: bool = True,
                    progress: Callable[[int], None] | None = None,
                    controller: Callable[[FlightCore], Any] | None = None,
                    label: str = "nn") -> dict[str, Any]:
    """metrics.json contents (rtmpc.metrics.aggregate) of the policy over `seeds`; with
    `controller`, that controller flies in the policy's slot (with its tube monitor), named
    `label` in the metrics."""
    runs = []
    for s in seeds:
        runs.append(fly(ref, policy=policy, controller=controller, scenario=scenario, seed=s,
                        tube=tube).metrics)
        if progress is not None:
            progress(s)
    return aggregate(runs, trajectory=ref.name, scenario=scenario, controller=label,
                     rate_hz=1000.0)


def placeholder_policy(ref: ReferenceArtifact, x_mpc: np.ndarray | None = None,
                       u_mpc: np.ndarray | None = None) -> PolicyArtifact:
    """A zero-weight artifact that outputs u_ref(0): lets `fly` accept before the expert
    takes the policy slot (it never commands: the expert is installed with the request)."""
    from rtmpc.bc import Normalization, Weights
    from rtmpc.export import build_artifact

    n = 8
    x = ref.x if x_mpc is None else x_mpc
    u = ref.u if u_mpc is None else u_mpc
    layers = (np.zeros((n, 14)), np.zeros(n), np.zeros((n, n)), np.zeros(n), np.zeros((3, n)),
              np.zeros(3))
    norm = Normalization(np.zeros(14), np.ones(14), u[0].astype(float), np.ones(3))
    return build_artifact(ref.name, Weights(layers, norm, "tanh"), ref.dt, x, u,
                          np.ones(12), {"placeholder": True})


def evaluate_expert(ref: ReferenceArtifact, *, scenario: str = "nominal", seeds: list[int],
                    period: float = 0.005,
                    progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """metrics.json contents of the NMPC expert flown in the policy's slot (see the module)."""
    return _nmpc_flights(ref, placeholder_policy(ref),
                         lambda nmpc: NmpcController(nmpc, ref, period), label="expert",
                         scenario=scenario, seeds=seeds, tube=False, period=period,
                         progress=progress)


def evaluate_nmpc_in_slot(ref: ReferenceArtifact, policy: PolicyArtifact, *, aligned: bool,
                          scenario: str = "nominal", seeds: list[int], tube: bool = True,
                          period: float = 0.005,
                          progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """metrics.json contents of the NMPC flown in `policy`'s slot with its tube monitor (unless
    `tube` is false): seeing the full state, or with `aligned` the state the network sees
    (AlignedNmpcController, on the policy's r1_mpc). Controller label "expert" or
    "expert-aligned"; `expert_solves` / `expert_failures` count the solves."""
    return _nmpc_flights(
        ref, policy,
        lambda nmpc: AlignedNmpcController(nmpc, ref, policy.r1_mpc, policy.dt, period, aligned),
        label="expert-aligned" if aligned else "expert", scenario=scenario, seeds=seeds,
        tube=tube, period=period, progress=progress)


def _nmpc_flights(ref: ReferenceArtifact, policy: PolicyArtifact,
                  controller: Callable[[Any], NmpcController], *, label: str, scenario: str,
                  seeds: list[int], tube: bool, period: float,
                  progress: Callable[[int], None] | None) -> dict[str, Any]:
    """Flights of one NMPC (default configuration) in `policy`'s slot, a fresh
    `controller(nmpc)` per flight; metrics at the NMPC's rate with its solves counted."""
    from robot_model.params import load_robot_params
    from rtmpc.nmpc import Nmpc, load_nmpc_config

    nmpc = Nmpc(load_nmpc_config(), load_robot_params())
    ctl: list[NmpcController] = []

    def make(_core: FlightCore) -> NmpcController:
        ctl.append(controller(nmpc))
        return ctl[-1]

    out = evaluate_policy(ref, policy, scenario=scenario, seeds=seeds, tube=tube,
                          progress=progress, controller=make, label=label)
    out["rate_hz"] = 1.0 / period
    out["expert_solves"] = sum(c.solves for c in ctl)
    out["expert_failures"] = sum(c.failures for c in ctl)
    return out
