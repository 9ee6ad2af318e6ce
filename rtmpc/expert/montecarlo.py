"""Monte-Carlo tube of the expert RTMPC (Methods, "Tube construction").

The nominal closed loop (no disturbance, x0 = x_ref(0)) gives X_mpc, U_mpc. Each rollout flies
the same reference with the NMPC on the model plant under a random disturbance realisation in
W and a random initial state; its largest deviation from the nominal, per component, gives
the axis-aligned, time-invariant tube half-widths

    dx (13)  in x  = [p, v, q, omega] (quaternions sign-aligned with the nominal),
    dx' (12) in x' = [p, v, theta, omega_nn] (the tube monitor's coordinates,
             flight_server.tube.tube_coordinates; omega_nn aligned to the nominal body x-axis),
    du (3)   in u  = [F, tau_x, tau_y],

the maximum over rollouts. With W's rig_family the rollouts fly training rigs of the rig
family (rtmpc.expert.family): the tube then contains the robots, not only the disturbances.
With an identified rig's file (TubeConfig.rig, `rtmpc train --rig`) the model plant carries
that rig's lift errors, and the family drawn is the file's own (its fitted uncertainty).
Every rollout is checked against the constraint sets X_mpc, U_mpc
(rtmpc.sets) and its violations are reported. Rollouts run through an Executor; rollout i draws
its randomness from SeedSequence(seed).spawn(rollouts)[i], so results do not depend on where
it ran.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from concurrent.futures import Executor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flight_server.control import align, tube_coordinates
from protocol import ReferenceArtifact, Section, load_toml
from robot_model import RobotParams, load_robot_params, quat_exp, quat_mul, quat_to_rotmat
from rtmpc.expert.demonstrations import (
    CONTROL_DT,
    Demonstration,
    DisturbanceSet,
    ModelPlant,
    run_demonstration,
)
from rtmpc.expert.family import rig_model, scenario_rig
from rtmpc.expert.nmpc import DEFAULT_CONFIG, Nmpc, NmpcConfig
from rtmpc.problem import ConstraintSets

XP_NAMES = ("px", "py", "pz", "vx", "vy", "vz", "theta_x", "theta_y", "theta_z",
            "wx_nn", "wy_nn", "wz_nn")


@dataclass(frozen=True)
class TubeConfig:
    """Monte-Carlo settings: rollouts, control step (s), seed, W, initial-state spread.

    x0_position (m), x0_velocity (m/s), x0_tilt (rad, about body x and y), x0_rate (rad/s):
    half-widths of uniform perturbations of x_ref(0). rig: absolute path of an identified
    rig's scenario file (rtmpc.expert.family.RigFile), "" for none: the rollouts' plant
    delivers its per-module lift errors (W's calibration corners added to them), and W's
    rig_family draws members of its `[rig]` family, their bodies from configs/robot.toml
    (the params given are then the rig's own).
    """

    rollouts: int = 64
    control_dt: float = CONTROL_DT
    seed: int = 0
    disturbance: DisturbanceSet = field(default_factory=DisturbanceSet)
    x0_position: float = 0.005
    x0_velocity: float = 0.0
    x0_tilt: float = 0.03
    x0_rate: float = 0.0
    rig: str = ""


def tube_config_from_table(sec: Section) -> TubeConfig:
    sec.unknown_keys(["rollouts", "control_dt", "seed", "force_max", "force_sigma",
                      "torque_max", "torque_sigma", "x0_position", "x0_velocity", "x0_tilt",
                      "x0_rate"])

    def f3(key: str) -> tuple[float, float, float]:
        v = sec.floats(key, 3, lo=0.0)
        return (v[0], v[1], v[2])

    return TubeConfig(
        rollouts=sec.int("rollouts", lo=1, hi=100000),
        control_dt=sec.float("control_dt", lo=1e-4, lo_open=False, hi=0.1),
        seed=sec.int("seed", lo=0),
        disturbance=DisturbanceSet(force_max=f3("force_max"), force_sigma=f3("force_sigma"),
                                   torque_max=f3("torque_max"),
                                   torque_sigma=f3("torque_sigma")),
        x0_position=sec.float("x0_position", lo=0.0, hi=1.0),
        x0_velocity=sec.float("x0_velocity", lo=0.0, hi=10.0),
        x0_tilt=sec.float("x0_tilt", lo=0.0, hi=1.0),
        x0_rate=sec.float("x0_rate", lo=0.0, hi=100.0),
    )


def load_tube_config(path: str | Path = DEFAULT_CONFIG) -> TubeConfig:
    """The [tube] section of configs/rtmpc.toml."""
    return tube_config_from_table(Section(load_toml(path), str(path)).sub("tube"))


def perturbed_start(x_ref0: np.ndarray, cfg: TubeConfig, rng: np.random.Generator,
                    ground: bool = True) -> np.ndarray:
    """x_ref(0) with uniform perturbations of position, velocity, tilt and rate."""
    x = np.asarray(x_ref0, dtype=float).copy()
    x[0:3] += rng.uniform(-1, 1, 3) * cfg.x0_position
    x[3:6] += rng.uniform(-1, 1, 3) * cfg.x0_velocity
    tilt = np.array([*rng.uniform(-1, 1, 2) * cfg.x0_tilt, 0.0])
    x[6:10] = quat_mul(x[6:10], quat_exp(tilt))
    x[10:13] += rng.uniform(-1, 1, 3) * cfg.x0_rate
    if ground and x[2] < 0.0:
        x[2] = 0.0
    return x


def body_x_axis(q: np.ndarray) -> np.ndarray:
    """First column of R(q), the body x-axis in the world, (..., 4) -> (..., 3)."""
    return quat_to_rotmat(q)[..., :, 0]


def to_tube_coordinates(x: np.ndarray, x_nominal: np.ndarray) -> np.ndarray:
    """x' (T, 12) of states x (T, 13), omega_nn aligned to the nominal's body x-axis."""
    _, w_nn, _ = align(x[:, 6:10], x[:, 10:13], body_x_axis(x_nominal[:, 6:10]))
    return tube_coordinates(x[:, 0:3], x[:, 3:6], x[:, 6:10], w_nn)


def deviations(x: np.ndarray, u: np.ndarray, x_nom: np.ndarray,
               u_nom: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Largest |deviation| from the nominal per component: dx (13,), dx' (12,), du (3,)."""
    x = x.copy()
    flip = np.sum(x[:, 6:10] * x_nom[:, 6:10], axis=1) < 0.0
    x[flip, 6:10] *= -1.0
    dx = np.max(np.abs(x - x_nom), axis=0)
    dxp = np.max(np.abs(to_tube_coordinates(x, x_nom) - to_tube_coordinates(x_nom, x_nom)),
                 axis=0)
    du = np.max(np.abs(u - u_nom), axis=0)
    return dx, dxp, du


@dataclass(frozen=True)
class RolloutTask:
    """Everything one rollout needs (picklable). seed: a SeedSequence for this rollout."""

    index: int
    seed: np.random.SeedSequence
    nmpc_cfg: NmpcConfig
    params: RobotParams
    ref: ReferenceArtifact
    tube_cfg: TubeConfig
    u_set: tuple[np.ndarray, np.ndarray] | None
    x_nominal: np.ndarray
    u_nominal: np.ndarray
    sets: ConstraintSets | None


@dataclass(frozen=True)
class RolloutResult:
    index: int
    dx: np.ndarray
    dxp: np.ndarray
    du: np.ndarray
    violations: tuple[str, ...]
    solver_failures: int
    max_position_error: float


_NMPC_CACHE: dict[tuple[object, ...], Nmpc] = {}


def _nmpc_for(cfg: NmpcConfig, params: RobotParams,
              u_set: tuple[np.ndarray, np.ndarray] | None) -> Nmpc:
    """One Nmpc per (config, params, U_mpc) per process: building it costs ~0.5 s."""
    key: tuple[object, ...] = (cfg, params, None if u_set is None else
                               (u_set[0].tobytes(), u_set[1].tobytes()))
    if key not in _NMPC_CACHE:
        _NMPC_CACHE[key] = Nmpc(cfg, params, u_set)
    return _NMPC_CACHE[key]


def run_rollout(task: RolloutTask) -> RolloutResult:
    """One disturbed closed-loop rollout and its deviations from the nominal (a task)."""
    rng = np.random.default_rng(task.seed)
    nmpc = _nmpc_for(task.nmpc_cfg, task.params, task.u_set)
    w = task.tube_cfg.disturbance
    rig_file = task.tube_cfg.rig
    if w.rig_family > 0:  # a training rig of the family: its body and its calibration
        rig = rig_model(task.index % w.rig_family, rig_file or "nominal")
        body = load_robot_params() if rig_file else task.params  # the file's scales: absolute
        plant = ModelPlant(rig.params(body), w, lift_error=np.array(rig.lift_error))
    else:
        lift = None if not rig_file else np.array(scenario_rig(rig_file).lift_error)
        if w.mapping_error > 0:  # a corner of the calibration box, around the rig's own
            lift = w.mapping_vertex(task.index) + (0.0 if lift is None else lift)
        plant = ModelPlant(task.params, w, lift_error=lift)
    x0 = perturbed_start(task.ref.x[0], task.tube_cfg, rng)
    steps = task.x_nominal.shape[0]
    demo = run_demonstration(nmpc, task.ref, plant, rng, x0=x0, dt=task.tube_cfg.control_dt,
                             duration=steps * task.tube_cfg.control_dt)
    dx, dxp, du = deviations(demo.x_mpc, demo.u_mpc, task.x_nominal, task.u_nominal)
    viol: list[str] = []
    if task.sets is not None:
        viol += task.sets.x_mpc.violations(demo.t, demo.x_mpc)
        viol += task.sets.u_mpc.violations(demo.t, demo.u_mpc)
    ref_idx = np.minimum(np.round(demo.t / task.ref.dt).astype(int), task.ref.t.size - 1)
    err = float(np.max(np.linalg.norm(demo.x_mpc[:, 0:3] - task.ref.x[ref_idx, 0:3], axis=1)))
    return RolloutResult(index=task.index, dx=dx, dxp=dxp, du=du, violations=tuple(viol),
                         solver_failures=demo.failures, max_position_error=err)


@dataclass(frozen=True)
class TubeResult:
    """The tube: nominal demonstration, half-widths and every rollout's figures.

    dx (13,), dxp (12,), du (3,): maxima over rollouts; per_rollout_* (R, ...) in rollout
    order; violations: (rollout index, message); nominal_violations: of the nominal itself;
    per_rollout_max_error (R,) m: each rollout's largest position error from the reference.
    """

    nominal: Demonstration
    dx: np.ndarray
    dxp: np.ndarray
    du: np.ndarray
    per_rollout_dx: np.ndarray
    per_rollout_dxp: np.ndarray
    per_rollout_du: np.ndarray
    violations: tuple[tuple[int, str], ...]
    nominal_violations: tuple[str, ...]
    solver_failures: int
    per_rollout_max_error: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def xp_nominal(self) -> np.ndarray:
        """Tube centre x'_mpc (T, 12)."""
        return to_tube_coordinates(self.nominal.x_mpc, self.nominal.x_mpc)

    def summary(self) -> dict[str, object]:
        """JSON-ready figures (cm, cm/s, deg, deg/s for the tube in x')."""
        conv = np.array([100.0] * 6 + [np.degrees(1.0)] * 6)
        return {"rollouts": int(self.per_rollout_dx.shape[0]),
                "dxp": {n: float(v) for n, v in zip(XP_NAMES, self.dxp, strict=True)},
                "dxp_display": {n: float(v) for n, v in zip(XP_NAMES, self.dxp * conv,
                                                            strict=True)},
                "du": [float(v) for v in self.du],
                "dx": [float(v) for v in self.dx],
                "violations": [f"rollout {i}: {m}" for i, m in self.violations],
                "nominal_violations": list(self.nominal_violations),
                "solver_failures": self.solver_failures,
                "rollout_max_position_error_cm": (float(100 * self.per_rollout_max_error.max())
                                                  if self.per_rollout_max_error.size
                                                  else None)}


def build_tube(nmpc_cfg: NmpcConfig, tube_cfg: TubeConfig, params: RobotParams,
               ref: ReferenceArtifact, executor: Executor, *,
               sets: ConstraintSets | None = None,
               u_set: tuple[np.ndarray, np.ndarray] | None = None,
               duration: float | None = None, rollouts: int | None = None,
               nominal: Demonstration | None = None,
               progress: Callable[[Iterable[object], int], Iterable[object]] | None = None
               ) -> TubeResult:
    """Nominal closed loop here, then `rollouts` disturbed ones through `executor`.

    `progress(iterable, total)` wraps the completion iterator (e.g. tqdm).
    """
    if u_set is None and sets is not None:
        u_set = (sets.u_mpc.G, sets.u_mpc.h)
    if nominal is None:
        nmpc = _nmpc_for(nmpc_cfg, params, u_set)
        nominal = run_demonstration(nmpc, ref, ModelPlant(params), np.random.default_rng(0),
                                    dt=tube_cfg.control_dt, duration=duration)
    n = tube_cfg.rollouts if rollouts is None else rollouts
    seeds = np.random.SeedSequence(tube_cfg.seed).spawn(n)
    tasks = [RolloutTask(index=i, seed=seeds[i], nmpc_cfg=nmpc_cfg, params=params, ref=ref,
                         tube_cfg=tube_cfg, u_set=u_set, x_nominal=nominal.x_mpc,
                         u_nominal=nominal.u_mpc, sets=sets) for i in range(n)]
    futures = [executor.submit(run_rollout, t) for t in tasks]
    done: Iterable[object] = as_completed(futures)
    if progress is not None:
        done = progress(done, n)
    for _ in done:
        pass
    results = sorted((f.result() for f in futures), key=lambda r: r.index)
    pdx = np.array([r.dx for r in results])
    pdxp = np.array([r.dxp for r in results])
    pdu = np.array([r.du for r in results])
    nom_viol: list[str] = []
    if sets is not None:
        nom_viol += sets.x_mpc.violations(nominal.t, nominal.x_mpc)
        nom_viol += sets.u_mpc.violations(nominal.t, nominal.u_mpc)
    return TubeResult(nominal=nominal, dx=pdx.max(axis=0), dxp=pdxp.max(axis=0),
                      du=pdu.max(axis=0), per_rollout_dx=pdx, per_rollout_dxp=pdxp,
                      per_rollout_du=pdu,
                      violations=tuple((r.index, m) for r in results for m in r.violations),
                      nominal_violations=tuple(nom_viol),
                      solver_failures=sum(r.solver_failures for r in results)
                      + nominal.failures,
                      per_rollout_max_error=np.array([r.max_position_error for r in results]))


# ---------------------------------------------------------------- run folders

TUBE_NPZ = "tube.npz"
TUBE_JSON = "tube.json"


@dataclass(frozen=True)
class TubeRun:
    """A tube run folder loaded back (runs/tube-NAME-<config hash>-s<seed>/).

    t (T,) s; x_mpc (T, 13), u_mpc (T, 3): the nominal closed loop (tube centre) on the model
    plant; K (T, 3, 13): its sensitivities (NaN where not computed); xp_mpc (T, 12): the
    centre in x' = [p, v, theta, omega_nn]; dx (13,), dxp (12,), du (3,): half-widths (SI);
    per_rollout_* (R, ...); ref_t, ref_x, ref_u: the reference flown; summary: tube.json.
    """

    path: Path
    trajectory: str
    seed: int
    config_hash: str
    rollouts: int
    t: np.ndarray
    x_mpc: np.ndarray
    u_mpc: np.ndarray
    K: np.ndarray
    xp_mpc: np.ndarray
    dx: np.ndarray
    dxp: np.ndarray
    du: np.ndarray
    per_rollout_dx: np.ndarray
    per_rollout_dxp: np.ndarray
    per_rollout_du: np.ndarray
    ref_t: np.ndarray
    ref_x: np.ndarray
    ref_u: np.ndarray
    summary: dict[str, object]

    @property
    def violations(self) -> list[str]:
        v = self.summary.get("violations", [])
        return list(v) if isinstance(v, list) else []


def save_tube_run(folder: Path, res: TubeResult, ref: ReferenceArtifact, *, seed: int,
                  config_hash: str, extra: dict[str, object] | None = None) -> dict[str, object]:
    """Write tube.npz and tube.json into `folder`; returns the JSON summary."""
    folder.mkdir(parents=True, exist_ok=True)
    nom = res.nominal
    k = nom.K if nom.K.size else np.full((nom.t.size, 3, 13), np.nan)
    np.savez_compressed(folder / TUBE_NPZ, t=nom.t, x_mpc=nom.x_mpc, u_mpc=nom.u_mpc, K=k,
                        xp_mpc=res.xp_nominal, dx=res.dx, dxp=res.dxp, du=res.du,
                        per_rollout_dx=res.per_rollout_dx,
                        per_rollout_dxp=res.per_rollout_dxp,
                        per_rollout_du=res.per_rollout_du, ref_t=ref.t, ref_x=ref.x,
                        ref_u=ref.u)
    summary: dict[str, object] = {"trajectory": ref.name, "seed": seed,
                                  "config_hash": config_hash, **(extra or {}),
                                  **res.summary()}

    (folder / TUBE_JSON).write_text(json.dumps(summary, indent=2))
    return summary


def load_tube_run(path: str | Path) -> TubeRun:
    """Load a tube run folder written by `rtmpc tube` (save_tube_run)."""
    folder = Path(path)
    summary = json.loads((folder / TUBE_JSON).read_text())
    with np.load(folder / TUBE_NPZ) as z:
        a = {k: np.asarray(z[k]) for k in z.files}
    t = a["t"]
    k = a.get("K", np.full((t.size, 3, 13), np.nan))
    return TubeRun(path=folder, trajectory=str(summary["trajectory"]),
                   seed=int(summary["seed"]), config_hash=str(summary["config_hash"]),
                   rollouts=int(summary["rollouts"]), t=t, x_mpc=a["x_mpc"],
                   u_mpc=a["u_mpc"], K=k, xp_mpc=a["xp_mpc"], dx=a["dx"], dxp=a["dxp"],
                   du=a["du"], per_rollout_dx=a["per_rollout_dx"],
                   per_rollout_dxp=a["per_rollout_dxp"], per_rollout_du=a["per_rollout_du"],
                   ref_t=a.get("ref_t", np.zeros(0)), ref_x=a.get("ref_x", np.zeros((0, 13))),
                   ref_u=a.get("ref_u", np.zeros((0, 3))), summary=summary)


def find_tube_runs(trajectory: str, runs: str | Path, *, seed: int | None = None,
                   config_hash: str | None = None) -> list[Path]:
    """Complete tube run folders of `trajectory` under `runs`, most rollouts first.

    Filters on seed and config hash when given (the folder name is
    tube-NAME-<config hash>-s<seed>).
    """
    found: list[tuple[int, Path]] = []
    for d in Path(runs).glob(f"tube-{trajectory}-*-s*"):
        j = d / TUBE_JSON
        if not (j.exists() and (d / TUBE_NPZ).exists()):
            continue
        s = json.loads(j.read_text())
        if s.get("trajectory") != trajectory:
            continue
        if seed is not None and s.get("seed") != seed:
            continue
        if config_hash is not None and s.get("config_hash") != config_hash:
            continue
        found.append((int(s.get("rollouts", 0)), d))
    return [d for _, d in sorted(found, key=lambda r: (-r[0], str(r[1])))]
