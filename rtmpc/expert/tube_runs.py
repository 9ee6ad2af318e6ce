"""One Monte-Carlo tube of the expert NMPC, saved to a run folder."""

from __future__ import annotations

import json
from concurrent.futures import Executor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from protocol import REPO, ReferenceArtifact
from robot_model import load_robot_params
from rtmpc.expert.demonstrations import ModelPlant, run_demonstration
from rtmpc.expert.montecarlo import (
    TUBE_JSON,
    TUBE_NPZ,
    _nmpc_for,
    build_tube,
    load_tube_config,
    save_tube_run,
)
from rtmpc.expert.nmpc import load_nmpc_config
from rtmpc.expert.sensitivity import KktSensitivity
from rtmpc.problem import default_sets
from rtmpc.reference import resolve_reference
from rtmpc.workspace import EXPERT_CODE, config_hash, get_executor

MAPPING_ROLLOUTS = 16
"""Fewest tube rollouts when W holds a calibration error: one per corner of the 4-module box."""
WRAP_ROLLOUTS = 16
"""Fewest tube rollouts when W holds tether wraps (random events: a few per rollout)."""
SNAG_ROLLOUTS = 16
"""Fewest tube rollouts when W holds tether snags (random events at random phases)."""
FAMILY_ROLLOUTS = 2
"""Rollouts per rig when the tube flies the rig family: each rig under two realisations of
the random-walk disturbances."""


def tube_digest(ref: Any, rollouts: int, seed: int, duration: float | None,
                sensitivity: bool = True, mapping_error: float = 0.0,
                wraps: float = 0.0, family: int = 0, rig_digest: str = "",
                snags: float = 0.0) -> str:
    """The config hash of a tube run folder (configs, reference, options; the mapping error,
    the wraps, the rig family, the snag rate and an identified rig's file digest
    (rtmpc.expert.family.RigFile) only when there are any, so tubes without them keep their
    hashes)."""
    extra: dict[str, Any] = {"rollouts": rollouts, "duration": duration, "seed": seed}
    if not sensitivity:
        extra["sensitivity"] = False
    if mapping_error > 0:
        extra["mapping_error"] = mapping_error
    if wraps > 0:
        extra["wraps"] = wraps
    if family > 0:
        extra["rig_family"] = family
    if rig_digest:
        extra["rig"] = rig_digest
    if snags > 0:
        extra["snags"] = snags
    return config_hash(ref, extra, EXPERT_CODE)


def tube_settings(traj: str | Any, rollouts: int | None = None, seed: int | None = None,
                  mapping_error: float = 0.0, wraps: float = 0.0,
                  family: int = 0, rig: str = "", snags: float = 0.0) -> tuple[Any, Any]:
    """(reference, TubeConfig) for a tube of `traj` (a name, path or ReferenceArtifact) with
    [tube] overridden by the arguments. family: training rigs of the rig family the rollouts
    fly (FAMILY_ROLLOUTS each at least); rig: an identified rig's scenario file (absolute
    path, TubeConfig.rig), "" for none; snags: tether snags per second in W (1/s,
    DisturbanceSet.snag_rate)."""
    tcfg = load_tube_config()
    if rig:
        tcfg = replace(tcfg, rig=rig)
    if seed is not None:
        tcfg = replace(tcfg, seed=seed)
    for option, field, value in (("--mapping-error", "mapping_error", mapping_error),
                                 ("--wraps", "wrap_probability", wraps),
                                 ("--family", "rig_family", family),
                                 ("--snags", "snag_rate", snags)):
        if value:
            change: dict[str, Any] = {field: value}
            try:
                w = replace(tcfg.disturbance, **change)
            except ValueError as e:
                raise SystemExit(f"{option}: {e}") from None
            tcfg = replace(tcfg, disturbance=w)
    if rollouts is not None:
        if rollouts < 1:
            raise SystemExit("--rollouts must be >= 1")
        tcfg = replace(tcfg, rollouts=rollouts)
    if mapping_error > 0:  # every corner of the calibration box flown at least once
        tcfg = replace(tcfg, rollouts=max(tcfg.rollouts, MAPPING_ROLLOUTS))
    if wraps > 0:
        tcfg = replace(tcfg, rollouts=max(tcfg.rollouts, WRAP_ROLLOUTS))
    if snags > 0:
        tcfg = replace(tcfg, rollouts=max(tcfg.rollouts, SNAG_ROLLOUTS))
    if family > 0:
        tcfg = replace(tcfg, rollouts=max(tcfg.rollouts, FAMILY_ROLLOUTS * family))
    return (traj if isinstance(traj, ReferenceArtifact) else resolve_reference(traj)), tcfg


def tube_folder(traj: str, *, rollouts: int | None = None, seed: int | None = None,
                duration: float | None = None, sensitivity: bool = True,
                out: Path = REPO / "runs", mapping_error: float = 0.0,
                wraps: float = 0.0, family: int = 0, snags: float = 0.0) -> Path:
    """Where the tube run of these settings lives (it may not exist yet)."""
    ref, tcfg = tube_settings(traj, rollouts, seed, mapping_error, wraps, family, snags=snags)
    digest = tube_digest(ref, tcfg.rollouts, tcfg.seed, duration, sensitivity, mapping_error,
                         wraps, family, snags=snags)
    return out / f"tube-{ref.name}-{digest}-s{tcfg.seed}"


def nominal_job(traj: str, control_dt: float, duration: float | None,
                sensitivity: bool) -> Any:
    """The tube centre: the undisturbed closed loop on the model plant, with K (a task)."""
    params = load_robot_params()
    cfg = load_nmpc_config()
    sets = default_sets(params)
    nmpc = _nmpc_for(cfg, params, (sets.u_mpc.G, sets.u_mpc.h))
    sens = KktSensitivity(nmpc.problem, cfg.active_tol) if sensitivity else None
    return run_demonstration(nmpc, resolve_reference(traj), ModelPlant(params),
                             np.random.default_rng(0), sensitivity=sens, dt=control_dt,
                             duration=duration)


def finish_tube(traj: str, nominal: Any, executor: Executor, *, rollouts: int | None = None,
                seed: int | None = None, duration: float | None = None,
                sensitivity: bool = True, out: Path = REPO / "runs",
                progress: bool = True, mapping_error: float = 0.0,
                wraps: float = 0.0, family: int = 0,
                snags: float = 0.0) -> tuple[Path, dict[str, Any]]:
    """Rollouts around a computed nominal through `executor`; writes the run folder."""
    ref, tcfg = tube_settings(traj, rollouts, seed, mapping_error, wraps, family, snags=snags)
    digest = tube_digest(ref, tcfg.rollouts, tcfg.seed, duration, sensitivity, mapping_error,
                         wraps, family, snags=snags)
    params = load_robot_params()
    sets = default_sets(params)

    def bar(it: Any, total: int) -> Any:
        return tqdm(it, total=total, desc=f"tube {ref.name}", unit="rollout",
                    disable=not progress)

    res = build_tube(load_nmpc_config(), tcfg, params, ref, executor, sets=sets,
                     u_set=(sets.u_mpc.G, sets.u_mpc.h), duration=duration,
                     nominal=nominal, progress=bar)
    d = out / f"tube-{ref.name}-{digest}-s{tcfg.seed}"
    summary = save_tube_run(d, res, ref, seed=tcfg.seed, config_hash=digest,
                            extra={"duration": duration, "mapping_error": mapping_error,
                                   "wraps": wraps, "rig_family": family, "snags": snags})
    return d, summary


def run_tube(traj: str, *, rollouts: int | None = None, seed: int | None = None,
             duration: float | None = None, executor: str | None = None,
             sensitivity: bool = True, out: Path = REPO / "runs", force: bool = False,
             progress: bool = True, mapping_error: float = 0.0,
             wraps: float = 0.0, family: int = 0,
             snags: float = 0.0) -> tuple[Path, dict[str, Any]]:
    """Build (or reuse, unless `force`) runs/tube-NAME-<hash>-s<seed>/.

    Returns (folder, summary of tube.json).
    """
    d = tube_folder(traj, rollouts=rollouts, seed=seed, duration=duration,
                    sensitivity=sensitivity, out=out, mapping_error=mapping_error,
                    wraps=wraps, family=family, snags=snags)
    if not force and (d / TUBE_JSON).exists() and (d / TUBE_NPZ).exists():
        return d, json.loads((d / TUBE_JSON).read_text())
    nominal = nominal_job(traj, load_tube_config().control_dt, duration, sensitivity)
    with get_executor(executor) as ex:
        return finish_tube(traj, nominal, ex, rollouts=rollouts, seed=seed, duration=duration,
                           sensitivity=sensitivity, out=out, progress=progress,
                           mapping_error=mapping_error, wraps=wraps, family=family,
                           snags=snags)
