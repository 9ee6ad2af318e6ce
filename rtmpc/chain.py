"""The imitation-learning chain of one trajectory (what `rtmpc train TRAJ` runs).

reference -> expert demonstration with sensitivities (nominal model, no disturbance: the tube
centre) -> Monte-Carlo tube (reused from runs/tube-NAME-<hash>-s<seed>/ when `rtmpc tube` made
it with the same configuration, else built with the budget's rollouts and written there in
the same format) -> sampling augmentation -> behaviour cloning -> DAgger -> selection of the
policy to deploy by lockstep evaluation under the nominal scenario's disturbances (seeds apart
from the rollouts' and from `rtmpc eval`'s 0..N-1) -> export to OUT/NAME.npz (or
OUT/NAME_hN.npz for a hidden size other than 128). Everything intermediate goes to
runs/train-NAME-h<N>-<hash>-s<seed>/ (dataset, every intermediate policy, report.json).

For an identified rig (`rig`, an `rtmpc identify` scenario file): the expert's model has the
rig's mass, inertia and arms (NMPC, demonstration, tube centre, sensitivities, labels), the
tube's model plant also its lift errors (and with tube_family members of the file's own rig
family), and every training flight (DAgger rollouts, selection, expert envelope) flies that
scenario; the file's digest enters every run hash and the policy's provenance.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Executor
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from hil import evaluate_policy
from hil.lockstep import DEFAULT_CONFIG
from hil.runconfig import write_run_config
from hil.seeds import TRAINING_RIGS, check_training
from plant_emulator import load_scenario, write_derived
from protocol import REPO, PolicyArtifact, ReferenceArtifact, load_policy, residual_table
from robot_model import load_robot_params
from rtmpc.artifact import build_artifact, excursion_envelope, export_policy, unit_quaternions
from rtmpc.budgets import BUDGETS, Budget
from rtmpc.evaluation import expert_excursions
from rtmpc.expert import (
    Demonstration,
    KktSensitivity,
    ModelPlant,
    Nmpc,
    build_tube,
    demo_summary,
    input_scale,
    load_nmpc_config,
    run_demonstration,
    save_tube_run,
    tube_digest,
    tube_settings,
)
from rtmpc.expert.family import RigFile, load_rig_file
from rtmpc.identify import server_core_for
from rtmpc.imitation import (
    AugmentConfig,
    BcConfig,
    DaggerConfig,
    Dataset,
    ExactConfig,
    FitResult,
    Weights,
    canonical_nominal,
    demo_dataset,
    exact_dataset,
    find_phase_map,
    fit,
    phased,
)
from rtmpc.imitation.augment import augment
from rtmpc.imitation.dagger import dagger
from rtmpc.problem import default_sets
from rtmpc.reference import resolve_reference
from rtmpc.workspace import BC_CODE, EXPERT_CODE, config_hash, get_executor, run_dir

SHIPPED_HIDDEN = 128
ATTITUDE_DRAWS = "tilt"
"""How the augmentation draws attitudes (rtmpc.augment: tilts only), in the run hashes so no
BC cached from the former yaw-and-tilt draws is reused."""
SELECT_SEED = 500


@dataclass
class TrainReport:
    name: str
    hidden: int
    budget: str
    policy_path: Path
    run_dir: Path
    selected: int
    expert_solves: int
    seconds: dict[str, float]
    candidates: list[dict[str, Any]]
    scenario: str = "nominal"

    def as_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["policy_path"] = str(self.policy_path)
        d["run_dir"] = str(self.run_dir)
        return d


def budget_key(b: Budget) -> dict[str, Any]:
    """The budget's fields for the configuration hash. `rigs`, `tube_family`, `anchored`,
    `envelope_rigs`, `dagger_snags` and `tube_snags` enter only when set, so the runs cached
    before they existed keep their hash."""
    d = asdict(b)
    for key in ("rigs", "tube_family", "anchored", "envelope_rigs", "dagger_snags",
                "tube_snags"):
        if not d.get(key):
            d.pop(key, None)
    return d


def snag_scenario(scenario: str, rate: float, folder: Path) -> str:
    """A scenario file in `folder` extending `scenario` (a name or a path) with tether snags
    at `rate` (1/s), its path as a string; `scenario` itself when rate is 0."""
    if rate <= 0.0:
        return scenario
    return str(write_derived(folder / "dagger_snags.toml", scenario, "dagger_snags",
                             f"the DAgger rollouts' scenario: tether snags at {rate:g}/s",
                             {"tether": {"snag_rate": float(rate)}}))


def training_rigs(b: Budget) -> list[int | None]:
    """The rigs the training flights fly in turn: b.rigs training rigs, else the rig as
    written."""
    return list(TRAINING_RIGS[:b.rigs]) if b.rigs else [None]


ENVELOPE_RIG_SEED = 300
"""Emulator seed of the first expert-envelope flight on a training rig (Budget.envelope_rigs):
flight k flies training rig k with seed ENVELOPE_RIG_SEED + k, apart from the envelope's
flights on the rig as written (seeds 0..envelope_seeds-1), the DAgger rollouts
(dagger_base_seed) and the selection flights."""


def envelope_flights(b: Budget) -> tuple[list[int], list[int | None]]:
    """(emulator seeds, rigs) of the chain's expert-envelope flights: b.envelope_seeds on the
    training rigs (training_rigs), then b.envelope_rigs on training rigs 0, 1, ..."""
    seeds = list(range(b.envelope_seeds))
    rigs = _cycle(training_rigs(b), len(seeds))
    seeds += [ENVELOPE_RIG_SEED + k for k in range(b.envelope_rigs)]
    rigs += list(TRAINING_RIGS[:b.envelope_rigs])
    return seeds, rigs


def _cycle(rigs: list[int | None], n: int) -> list[int | None]:
    return [rigs[k % len(rigs)] for k in range(n)]


def dagger_base_seed(seed: int) -> int:
    """DaggerConfig.seed of the chain for training seed `seed` (the rollouts' base)."""
    return 1000 + 100 * seed


def selection_seeds(n: int, seed: int) -> list[int]:
    """The emulator seeds of the policy selection's n flights for training seed `seed`.

    Raises hil.seeds.SeedLeak if one of them is held out for evaluation.
    """
    seeds = [SELECT_SEED + 10 * seed + k for k in range(n)]
    check_training([None], seeds)
    return seeds


def expert_demo(ref: ReferenceArtifact, params: Any, nmpc: Any, runs: Path, seed: int,
                log: Callable[[str], None], progress: bool = True,
                duration: float | None = None, rig: str = "") -> tuple[Demonstration, Path]:
    """The nominal expert demonstration with K, cached as `rtmpc expert` writes it.

    rig: the digest of the identified rig whose `params` these are (RigFile), "" for none."""
    opts: dict[str, Any] = {"plant": "model", "scenario": None, "disturbed": False,
                            "duration": duration, "sensitivity": True}
    if rig:
        opts["rig"] = rig
    digest = config_hash(ref, opts, EXPERT_CODE)
    d = runs / f"expert-{ref.name}-{digest}-s{seed}"
    f = d / "demo.npz"
    if f.exists():
        with np.load(f) as z:
            demo = Demonstration(name=ref.name, dt=0.005, t=z["t"], x_mpc=z["x_mpc"],
                                 u_mpc=z["u_mpc"], K=z["K"], iterations=z["iterations"],
                                 solve_time=z["solve_time"], success=z["success"] > 0.5,
                                 x_final=z["x_final"], wrench=z["wrench"])
        log(f"expert demonstration: cached {d}")
        return demo, d
    sens = KktSensitivity(nmpc.problem, nmpc.cfg.active_tol)
    total = ref.duration if duration is None else duration
    steps = int(np.floor(total / 0.005 + 1e-9))
    with tqdm(total=steps, desc=f"expert {ref.name}", unit="step", leave=False,
              disable=not progress) as bar:
        demo = run_demonstration(nmpc, ref, ModelPlant(params), np.random.default_rng(seed),
                                 sensitivity=sens, duration=duration,
                                 progress=lambda _k: bar.update(1))
    d = run_dir(runs, "expert", ref.name, digest, seed)
    arrays: dict[str, Any] = {**demo.arrays(), "ref_t": ref.t, "ref_x": ref.x, "ref_u": ref.u}
    np.savez_compressed(d / "demo.npz", **arrays)
    summary = {"trajectory": ref.name, "seed": seed, "config_hash": digest, **opts,
               **demo_summary(demo, ref)}
    (d / "summary.json").write_text(json.dumps(summary, indent=2))
    log(f"expert demonstration: {demo.t.size} steps, {demo.failures} failed solves, "
        f"rms {summary['rms_position_cm']:.2f} cm -> {d}")
    return demo, d


@contextmanager
def _executor(executor: Executor | None) -> Iterator[Executor]:
    """`executor`, or a process pool made here and shut down on leaving."""
    if executor is not None:
        yield executor
        return

    ex = get_executor(None)
    try:
        yield ex
    finally:
        ex.shutdown()


def get_tube(ref: ReferenceArtifact, params: Any, nominal: Demonstration, rollouts: int,
             executor: Executor | None, runs: Path, seed: int, log: Callable[[str], None],
             progress: bool = True, duration: float | None = None,
             mapping_error: float = 0.0, wraps: float = 0.0,
             family: int = 0, rig: RigFile | None = None,
             snags: float = 0.0) -> dict[str, np.ndarray]:
    """dx (13,), dxp (12,), du (3,) of the tube: a cached `rtmpc tube` run (default rollouts
    first, then this budget's) or a new one with `rollouts`. With a mapping error (fraction)
    W also holds per-module calibration errors up to it and at least
    rtmpc.expert.MAPPING_ROLLOUTS rollouts fly the corners of that box; with wraps
    (probability per flip) W also holds tether wraps (rtmpc.expert.DisturbanceSet); with a
    family (count) the rollouts fly that many training rigs of the rig family
    (rtmpc.expert.family); with an identified `rig` (params its body) the plant has its lift
    errors and the family is the rig file's; with snags (1/s) W also holds tether snags at
    that rate."""
    path, digest_of_rig = ("", "") if rig is None else (rig.path, rig.digest)
    _, default = tube_settings(ref, seed=seed, mapping_error=mapping_error, wraps=wraps,
                               family=family, rig=path, snags=snags)
    _, tcfg = tube_settings(ref, rollouts, seed, mapping_error, wraps, family, path, snags)
    for n in dict.fromkeys((default.rollouts, tcfg.rollouts)):
        digest = tube_digest(ref, n, seed, duration, mapping_error=mapping_error,
                             wraps=wraps, family=family, rig_digest=digest_of_rig,
                             snags=snags)
        f = runs / f"tube-{ref.name}-{digest}-s{seed}" / "tube.npz"
        if f.exists():
            with np.load(f) as z:
                log(f"tube: cached {f.parent} ({n} rollouts)")
                return {k: z[k] for k in ("dx", "dxp", "du")}
    digest = tube_digest(ref, tcfg.rollouts, seed, duration, mapping_error=mapping_error,
                         wraps=wraps, family=family, rig_digest=digest_of_rig, snags=snags)
    sets = default_sets(params)

    def bar(it: Any, total: int) -> Any:
        return tqdm(it, total=total, desc=f"tube {ref.name}", unit="rollout", leave=False,
                    disable=not progress)

    with _executor(executor) as ex:
        res = build_tube(load_nmpc_config(), tcfg, params, ref, ex, sets=sets,
                         nominal=nominal, duration=duration, progress=bar)
    d = run_dir(runs, "tube", ref.name, digest, seed)
    extra: dict[str, object] = {"duration": duration, "mapping_error": mapping_error,
                                "wraps": wraps, "rig_family": family}
    if rig is not None:
        extra["rig"] = {"file": rig.path, "sha256": rig.digest}
    if snags > 0:
        extra["snags"] = snags
    save_tube_run(d, res, ref, seed=seed, config_hash=digest, extra=extra)
    log(f"tube: {tcfg.rollouts} rollouts, {len(res.violations)} violations -> {d}")
    return {"dx": res.dx, "dxp": res.dxp, "du": res.du}


def exact_data(ref: ReferenceArtifact, nmpc_cfg: Any, params: Any, demo: Demonstration,
               dx: np.ndarray, u_set: tuple[np.ndarray, np.ndarray], u_scale: np.ndarray,
               cfg: ExactConfig, x_nom: np.ndarray, phase: Any, executor: Executor | None,
               runs: Path, seed: int, meta: dict[str, Any], log: Callable[[str], None],
               progress: bool = True, rig: str = "") -> tuple[Dataset, int]:
    """The NMPC-labelled dataset (rtmpc.exact_labels) and its expert solves: a cached run
    folder of the same demonstration, tube, draws and network conventions (and identified
    rig's digest `rig`), or a new one."""
    key = {"exact": asdict(cfg), "dx": np.asarray(dx).tolist(), "demo_steps": int(demo.t.size),
           "x_nominal": hashlib.sha256(np.ascontiguousarray(x_nom).tobytes()).hexdigest(),
           "phase": None if phase is None else
           [phase.start, phase.period, phase.repeats], "attitude_draws": ATTITUDE_DRAWS}
    if rig:
        key["rig"] = rig
    d = run_dir(runs, "exact", ref.name, config_hash(ref, key, BC_CODE), seed)
    f = d / "dataset.npz"
    if f.exists():
        data = Dataset.load(f)
        log(f"nmpc-labelled draws: cached {d} ({data.size} rows)")
        return data, int(data.meta["solves"])
    with _executor(executor) as ex, tqdm(desc=f"nmpc labels {ref.name}", unit="solve",
                                         leave=False, disable=not progress) as bar:
        data, solves = exact_dataset(ref, nmpc_cfg, params, demo.t, demo.x_mpc, demo.u_mpc,
                                     dx, demo.dt, u_set, u_scale, cfg, ex, x_nominal=x_nom,
                                     phase=phase, meta=meta, progress=bar.update)
    data.save(f)
    log(f"nmpc-labelled draws: {data.meta['labelled_steps']} steps x {cfg.samples_per_step} "
        f"(half in {cfg.scale:g} x the tube), {solves} solves, {data.meta['failed']} failed, "
        f"{data.size} rows -> {d}")
    return data, solves


REFERENCE_ROWS = 100_000


def bc_schedule(b: Budget, rows: int) -> tuple[int, int]:
    """(epochs, patience) for a dataset of `rows`: the budget's figures up to REFERENCE_ROWS
    (a 5 s trajectory at 100 samples per step), then scaled down so the number of gradient
    steps stays the budget's (a 34 s hover has 6.7x the rows per epoch)."""
    f = min(1.0, REFERENCE_ROWS / max(rows, 1))
    return max(min(30, b.bc_epochs), round(b.bc_epochs * f)), max(min(10, b.bc_patience),
                                                                   round(b.bc_patience * f))


def policy_file(out: Path, name: str, hidden: int) -> Path:
    return out / (f"{name}.npz" if hidden == SHIPPED_HIDDEN else f"{name}_h{hidden}.npz")


def score(metrics: dict[str, Any]) -> tuple[int, float]:
    """Selection order: successful flights first, then the smaller RMS position error."""
    rms = metrics.get("rms_position_cm")
    rms = math.inf if rms is None or not math.isfinite(rms) else float(rms)
    return (0 if metrics.get("success") else 1, rms)


def train_options(hidden: int, b: Budget, activation: str, seed: int,
                  duration: float | None, rig: RigFile | None = None) -> dict[str, Any]:
    """The options of the train run folder's configuration hash; the identified rig's
    digest only when there is one (and the server settings flown for it, when it asks for
    any), so the runs without it keep their hash."""
    opts: dict[str, Any] = {"hidden": hidden, "budget": budget_key(b),
                            "activation": activation, "seed": seed, "duration": duration,
                            "attitude_draws": ATTITUDE_DRAWS}
    if rig is not None:
        opts["rig"] = rig.digest
        core = rig_server_core(rig)
        if core:
            opts["server_core"] = core
    return opts


def rig_server_core(rig: RigFile) -> dict[str, float]:
    """The server's [core] delay settings for the rig (rtmpc.identify.server_core_for its
    [actuator] delay and cutoff): {} for a loop like nominal's."""
    act = load_scenario(rig.path).actuator
    return server_core_for(act.delay, act.cutoff_hz)


def rig_server_config(core: dict[str, float], rd: Path) -> Path:
    """The server config every training flight flies: configs/emulator.toml's, or with a
    rig's [core] delay settings (rig_server_core) its copy written into rd, as the lab flies
    that rig (docs/bringup.md, step 4)."""
    if not core:
        return DEFAULT_CONFIG
    return write_run_config(rd / "server", core=core).config


def train(traj: str | ReferenceArtifact, *, hidden: int = SHIPPED_HIDDEN,
          budget: str | Budget = "full", executor: Executor | None = None,
          out: Path = REPO / "policies", runs: Path = REPO / "runs", seed: int = 0,
          activation: str = "tanh", duration: float | None = None, threads: int = 2,
          progress: bool = True, log: Callable[[str], None] = print,
          rig: str | Path | None = None) -> TrainReport:
    """Run the whole chain for one trajectory and export the selected policy.

    rig: an identified rig's scenario file (`rtmpc identify`) to train for, None for the
    rig as written in configs/ (module docstring)."""
    b = BUDGETS[budget] if isinstance(budget, str) else budget
    if b.anchored and (b.canonical_q or b.body_inputs):
        raise ValueError("--anchored takes the expert's sensitivity on the aligned state "
                         "with the expert's quaternion sign: not with --canonical-q or "
                         "--body-inputs")
    if b.body_inputs and (b.dagger_align or b.exact_samples):
        raise ValueError("--body-inputs (a network that sees the yaw) goes with neither "
                         "--dagger-align nor --exact-samples (both label at aligned states)")
    ref = traj if isinstance(traj, ReferenceArtifact) else resolve_reference(traj)
    phase = None
    if b.phase_time:
        if ref.flips and not b.canonical_q:  # else each full turn flips the input's q sign
            raise ValueError(f"{ref.name}: --phase-time on a trajectory with flips needs "
                             "--canonical-q")
        phase = find_phase_map(ref)
        if phase is None:
            raise ValueError(f"{ref.name}: --phase-time needs a reference of repeated blocks; "
                             "it has none")
        log(f"phase time: {phase.repeats} repeats of {phase.period:.3f} s from "
            f"{phase.start:.3f} s share the first one's time input")
    robot = load_robot_params()
    rf = None if rig is None else load_rig_file(rig)
    params = robot if rf is None else rf.model.params(robot)  # the expert's model
    scenario = "nominal" if rf is None else rf.path  # what every training flight flies
    rig_digest = "" if rf is None else rf.digest
    if rf is not None:
        log(f"rig {rf.path} ({rf.digest}): mass {params.mass:.4g} kg, inertia "
            f"{', '.join(f'{i:.4g}' for i in params.inertia)} kg m^2, lift errors "
            f"{', '.join(f'{e:+.3f}' for e in rf.model.lift_error)}")
    cfg = load_nmpc_config()
    sets = default_sets(params)
    u_set = (sets.u_mpc.G, sets.u_mpc.h)
    u_scale = input_scale(params)
    nmpc = Nmpc(cfg, params, u_set)
    digest = config_hash(ref, train_options(hidden, b, activation, seed, duration, rf))
    rd = run_dir(runs, "train", f"{ref.name}-h{hidden}", digest, seed)
    server_core = {} if rf is None else rig_server_core(rf)
    server = rig_server_config(server_core, rd)
    if rf is not None and server_core:
        log(f"rig {rf.path}: every training flight flies the server with [core] "
            f"{server_core} (docs/bringup.md, step 4)")
    secs: dict[str, float] = {}
    t0 = time.monotonic()

    def lap(key: str, start: float) -> float:
        now = time.monotonic()
        secs[key] = round(now - start, 1)
        return now

    demo, _ = expert_demo(ref, params, nmpc, runs, seed, log, progress, duration, rig_digest)
    t1 = lap("demonstration", t0)
    tube = get_tube(ref, params, demo, b.tube_rollouts, executor, runs, seed, log, progress,
                    duration, b.tube_mapping_error, b.tube_wraps, b.tube_family, rf,
                    b.tube_snags)
    t1 = lap("tube", t1)
    aug_cfg = AugmentConfig(samples_per_step=b.samples_per_step, seed=seed,
                            wide_scale=b.wide_scale)
    # the trajectory the artifact carries for the network's alignment and quaternion sign
    x_nom = canonical_nominal(demo.x_mpc) if b.canonical_q else demo.x_mpc
    x_art = unit_quaternions(x_nom)  # as the artifact carries it
    k_anchor = demo.K if b.anchored else None
    data_meta = {"config_hash": digest, "seed": seed, "trajectory": ref.name}
    exact_solves = 0
    if b.exact_samples > 0:
        data, exact_solves = exact_data(ref, cfg, params, demo, tube["dx"], u_set, u_scale,
                                        ExactConfig(b.exact_samples, b.exact_scale, seed),
                                        x_nom, phase, executor, runs, seed, data_meta, log,
                                        progress, rig_digest)
    else:
        data = augment(demo.t, demo.x_mpc, demo.u_mpc, demo.K, tube["dx"], u_set, u_scale,
                       aug_cfg, x_nominal=x_nom, meta=data_meta, aligned=not b.body_inputs)
        log(f"augmentation: {data.size} rows ({b.samples_per_step} per step, "
            f"{data.meta['steps_with_K']}/{data.meta['steps']} steps with K)")
    data.save(rd / "dataset.npz")
    t1 = lap("augmentation", t1)
    epochs, patience = bc_schedule(b, data.size)
    bc_cfg = BcConfig(hidden=hidden, activation=activation, epochs=epochs, patience=patience,
                      batch=b.batch, seed=seed, max_seconds=b.bc_max_seconds, threads=threads)
    # BC depends on the demonstration, the tube and these options only, not on what follows
    bc_opts = {"hidden": hidden, "activation": activation, "seed": seed, "duration": duration,
               "tube_rollouts": b.tube_rollouts, "samples_per_step": b.samples_per_step,
               "bc_epochs": b.bc_epochs, "bc_patience": b.bc_patience,
               "bc_max_seconds": b.bc_max_seconds, "batch": b.batch,
               "attitude_draws": ATTITUDE_DRAWS}
    if b.tube_mapping_error > 0:
        bc_opts["tube_mapping_error"] = b.tube_mapping_error
    if b.tube_wraps > 0:
        bc_opts["tube_wraps"] = b.tube_wraps
    if b.tube_family > 0:
        bc_opts["tube_family"] = b.tube_family
    if b.tube_snags > 0:
        bc_opts["tube_snags"] = b.tube_snags
    if b.canonical_q:
        bc_opts["canonical_q"] = b.canonical_q
    if b.phase_time:
        bc_opts["phase_time"] = b.phase_time
    if b.wide_scale > 1.0:
        bc_opts["wide_scale"] = b.wide_scale
    if b.body_inputs:
        bc_opts["body_inputs"] = b.body_inputs
    if b.residual:
        bc_opts["residual"] = b.residual
    if b.anchored:
        bc_opts["anchored"] = b.anchored
    if b.exact_samples > 0:
        bc_opts["exact"] = [b.exact_samples, b.exact_scale]
    if rf is not None:
        bc_opts["rig"] = rf.digest
    env: np.ndarray | None = None
    exc: np.ndarray | None = None
    env_seeds, env_rigs = envelope_flights(b)

    def artifact(w: Weights, extra: dict[str, Any] | None = None) -> PolicyArtifact:
        prov = {"config_hash": digest, "seed": seed, "trajectory": ref.name,
                "budget": b.name, **(extra or {})}
        if rf is not None:
            prov["rig"] = rf.provenance(robot)
            if server_core:   # fly it so: trained on the predicted state
                prov["rig"]["server_core"] = server_core
        return build_artifact(ref.name, w, demo.dt, x_nom, demo.u_mpc, tube["dxp"], prov,
                              env, env_seeds, phase, aligned=not b.body_inputs,
                              k_mpc=k_anchor, envelope_rigs=env_rigs, excursions=exc)

    bc_dir = run_dir(runs, "bc", f"{ref.name}-h{hidden}", config_hash(ref, bc_opts, BC_CODE),
                     seed)
    cached_bc = bc_dir / "policy_0.npz"
    if cached_bc.exists():  # same configuration hash: the same BC result (seeded)
        res = FitResult(Weights.from_artifact(load_policy(cached_bc)), 0, 0, math.nan, math.nan,
                        0.0)
        log(f"bc: cached {cached_bc}")
    else:
        nominal = (demo.dt, residual_table(x_art, demo.u_mpc, k_anchor)) \
            if b.residual or b.anchored else None
        res = fit(phased(data.X, phase), data.Y, data.step, bc_cfg, nominal=nominal,
                  progress="bc" if progress else False)
        log(f"bc: {res.epochs} epochs ({res.best_epoch} best), val {res.val_loss:.2e}, "
            f"{res.seconds:.0f} s")
        # cached at once (only its weights are read back), before any flight that could fail
        export_policy(cached_bc, artifact(res.weights, {"stage": "bc"}))
    t1 = lap("bc", t1)
    solves = [int(demo.t.size) + exact_solves]  # expert solves spent up to each candidate

    if env_seeds:  # the expert's own excursions on the emulator widen the monitor's tube
        exc = expert_excursions(ref, artifact(res.weights), env_seeds, scenario=scenario,
                                rig_seeds=env_rigs, params=params, log=log, config=server)
        env = excursion_envelope(exc)
        log(f"expert envelope on the emulator ({len(env_seeds)} flights): "
            f"{np.array2string(env, precision=3)}, scaled by "
            f"{artifact(res.weights).provenance['monitor_margins']['envelope_scale']:.3f}")

    candidates: list[Weights] = [res.weights]
    export_policy(rd / "policy_0.npz", artifact(res.weights, {"stage": "bc"}))
    dcfg = DaggerConfig(iterations=b.dagger_iterations, epochs=b.ft_epochs,
                        patience=b.ft_patience, seed=dagger_base_seed(seed), lr=b.ft_lr,
                        lr_final=0.1 * b.ft_lr, samples_per_step=b.dagger_samples,
                        rollouts=b.dagger_rollouts, gate=b.dagger_gate,
                        keep_initial=bool(b.ft_keep_initial), align=bool(b.dagger_align),
                        body_inputs=bool(b.body_inputs),
                        scenario=snag_scenario(scenario, b.dagger_snags, rd),
                        rigs=tuple(r for r in training_rigs(b) if r is not None),
                        config=None if server == DEFAULT_CONFIG else str(server))

    def keep(step: Any) -> None:
        candidates.append(step.weights)
        solves.append(solves[-1] + step.solves)
        export_policy(rd / f"policy_{step.index}.npz",
                      artifact(step.weights, {"stage": f"dagger {step.index}"}))

    sens = None
    if dcfg.samples_per_step > 0:
        sens = KktSensitivity(nmpc.problem, nmpc.cfg.active_tol)
    dres = dagger(ref, nmpc, res.weights, artifact, x_nom, u_set, u_scale, dcfg, bc_cfg,
                  on_step=keep, log=log, progress=progress, tube_dx=tube["dx"],
                  sensitivity=sens, phase=phase, initial=data)
    t1 = lap("dagger", t1)
    rows: list[dict[str, Any]] = []
    seeds = selection_seeds(b.select_seeds, seed)
    for i, w in enumerate(tqdm(candidates, desc="selection", unit="policy", leave=False,
                               disable=not progress)):
        m = evaluate_policy(ref, artifact(w), scenario=scenario, seeds=seeds,
                            rig_seeds=_cycle(training_rigs(b), len(seeds)), config=server)
        roll = dres.steps[i].rollout_metrics if i < len(dres.steps) else {}
        rows.append({"index": i, "stage": "bc" if i == 0 else f"dagger {i}",
                     "expert_solves": solves[i], "success": m["success"],
                     "rms_position_cm": m["rms_position_cm"],
                     "tube_exits": m["tube_exits"],
                     "rollout_rms_position_cm": roll.get("rms_position_cm")})
        log(f"candidate {i}: success {m['success']}, rms {m['rms_position_cm']} cm, "
            f"tube exits {m['tube_exits']} ({solves[i]} expert solves)")
    best = min(range(len(rows)), key=lambda i: score(rows[i]))
    t1 = lap("selection", t1)
    path = policy_file(out, ref.name, hidden)
    total_solves = solves[-1]
    export_policy(path, artifact(candidates[best], {
        "stage": rows[best]["stage"], "selected": best, "expert_solves_total": total_solves,
        "expert_solves_selected": solves[best], "selection_seeds": seeds,
        "selection_rms_position_cm": rows[best]["rms_position_cm"]}))
    lap("total", t0)
    rep = TrainReport(ref.name, hidden, b.name, path, rd, best, total_solves, secs, rows,
                      scenario)
    (rd / "report.json").write_text(json.dumps(rep.as_json(), indent=2, default=float))
    log(f"selected candidate {best} ({rows[best]['stage']}) -> {path} "
        f"[{secs['total']:.0f} s, {total_solves} expert solves]")
    return rep


def dataset_from_demos(demos: list[Demonstration], x_nominal: np.ndarray,
                       u_set: tuple[np.ndarray, np.ndarray], u_scale: np.ndarray) -> Dataset:
    """Plain demonstration pairs (no augmentation) of several demonstrations."""
    parts = []
    for j, d in enumerate(demos):
        ds = demo_dataset(d.t, d.x_mpc, d.u_mpc, x_nominal, d.dt, u_set, u_scale)
        parts.append(Dataset(ds.X, ds.Y, ds.step + 100_000 * j, ds.meta))
    return Dataset.concat(parts, {"kind": "demonstrations", "count": len(demos)})
