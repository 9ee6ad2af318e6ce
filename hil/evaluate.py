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

from flight_server.core import FlightCore, Mode, build_core
from hil.lockstep import DEFAULT_CONFIG, LockstepResult, Step, make_pair, run_lockstep
from hil.metrics import FlightRecord, aggregate, flight_metrics, plant_events
from protocol import PolicyArtifact, ReferenceArtifact

ARM_AT = 0.5
FLY_AT = 1.0
SETTLE = 0.3  # s on the ground after LANDED before the flight is judged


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
        core: FlightCore | None = None, rig_seed: int | None = None,
        flown_by: str = "nn") -> Flight:
    """One lockstep flight of `ref` with a policy artifact (or a controller in its slot).

    rig_seed: member of the scenario's rig family, None for the rig as written.
    flown_by: the `fly` request's controller, "nn" (the policy slot) or "baseline" (the
    server's geometric controller, as an operator would pick it).
    """
    if core is None:
        core = build_core(config)
    core.references[ref.name] = ref
    if policy is not None:
        core.policies[ref.name] = policy
    elif ref.name not in core.policies and flown_by == "nn":
        raise ValueError(f"no policy for {ref.name!r}: give policy= (controller= replaces it "
                         "after takeoff, but `fly` needs one to accept), or fly it with "
                         "flown_by='baseline'")
    _install(core, controller, tube)
    core, plant = make_pair(scenario, seed, core=core, rig_seed=rig_seed)
    if flown_by not in ("nn", "baseline"):
        raise ValueError(f"flown_by must be 'nn' or 'baseline', got {flown_by!r}")
    steps = [Step(ARM_AT, "arm"),
             Step(FLY_AT, "fly", {"name": ref.name, "controller": flown_by})]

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
    except ValueError:  # the flight ended before the maneuver segment
        nan = float("nan")
        m = {"success": False, "rms_lateral_cm": nan, "rms_altitude_cm": nan,
             "rms_position_cm": nan, "max_speed_cms": nan, "mean_speed_cms": nan,
             "max_accel_ms2": nan, "max_body_angle_deg": nan, "max_angular_speed_dps": nan,
             "tube_exits": rec.tube_exits, "fallback_engaged": rec.fallback_engaged,
             "tick_late_p99_us": None, "dac_missed": None, "flips_completed": 0,
             "crash": crash,   # None unless the plant saw one: a fallback may have landed
             "error": "ended before the maneuver segment"}
    m["plant_events"] = plant_events(plant.drain_events(), ts)
    return Flight(ref.name, seed, scenario, m, res, ts)


def evaluate_policy(ref: ReferenceArtifact, policy: PolicyArtifact, *, scenario: str = "nominal",
                    seeds: list[int], tube: bool = True,
                    progress: Callable[[int], None] | None = None,
                    controller: Callable[[FlightCore], Any] | None = None,
                    label: str = "nn",
                    rig_seeds: list[int | None] | None = None,
                    config: Path = DEFAULT_CONFIG) -> dict[str, Any]:
    """metrics.json contents (hil.metrics.aggregate) of the policy over `seeds`. With
    `controller`, that controller flies in the policy's slot (with its tube monitor), named
    `label` in the metrics. rig_seeds: the rig of each flight (None: the rig as written).
    config: the server's configuration."""
    rigs: list[int | None] = [None] * len(seeds) if rig_seeds is None else list(rig_seeds)
    if len(rigs) != len(seeds):
        raise ValueError(f"{len(rigs)} rig seeds for {len(seeds)} flights")
    runs = []
    for s, rig in zip(seeds, rigs, strict=True):
        runs.append(fly(ref, policy=policy, controller=controller, scenario=scenario, seed=s,
                        tube=tube, rig_seed=rig, config=config).metrics)
        if progress is not None:
            progress(s)
    return aggregate(runs, trajectory=ref.name, scenario=scenario, controller=label,
                     rate_hz=1000.0)


