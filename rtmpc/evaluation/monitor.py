"""The tube monitor's half-widths of a policy artifact, measured against the expert."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from flight_server.control import COMPONENTS, TubeConfig, align, tube_coordinates
from flight_server.control.monitor import exit_ticks
from hil.evaluate import Flight, fly
from hil.lockstep import DEFAULT_CONFIG
from hil.seeds import check_training
from protocol import PolicyArtifact, load_policy, save_policy
from robot_model import RobotParams, load_robot_params
from rtmpc.artifact import (
    excursion_envelope,
    monitor_half_widths,
    monitor_margins,
    stored_excursions,
)
from rtmpc.evaluation.expert_flights import placeholder_policy
from rtmpc.expert import Nmpc, NmpcController, load_nmpc_config
from rtmpc.reference import resolve_reference

AIRBORNE_M = 0.01
"""m: tube-centre height above which the envelope is measured (the monitor's min_height_m)."""


def expert_envelope(ref: Any, art: PolicyArtifact, seeds: list[int],
                    scenario: str = "nominal",
                    rig_seeds: list[int | None] | None = None,
                    params: RobotParams | None = None,
                    log: Callable[[str], None] | None = None) -> np.ndarray:
    """max |x'_est - x'_mpc(t)| (12,) over the flights of expert_excursions (zeros when the
    expert completed none of them)."""
    return excursion_envelope(expert_excursions(ref, art, seeds, scenario, rig_seeds, params,
                                                log))


def expert_excursions(ref: Any, art: PolicyArtifact, seeds: list[int],
                      scenario: str = "nominal",
                      rig_seeds: list[int | None] | None = None,
                      params: RobotParams | None = None,
                      log: Callable[[str], None] | None = None,
                      config: Path | None = None) -> np.ndarray:
    """max_t |x'_est - x'_mpc(t)| (N, 12), one row per seed, over lockstep flights of the
    NMPC expert in the policy's slot (rtmpc.evaluate, tube monitor off), while the tube
    centre of `art` is airborne: what the monitor would see of the expert itself on the
    emulator, where the Monte-Carlo tube's model plant has no sensing, delay or actuator lag.

    rig_seeds: the rig of each flight (training rigs of the scenario's family, hil.seeds),
    None or absent for the rig as written. params: the expert's model (default:
    configs/robot.toml; an identified rig's, rtmpc train --rig). config: the server's
    configuration (None: configs/emulator.toml's).

    A flight the expert itself does not complete and land upright (hil.metrics success), or
    that never tracks while airborne, has a row of NaN: its excursions are a failure's, not
    the robust behaviour the monitor holds the policy to. log: told each flight's largest
    excursion relative to the envelope so far, and each flight left out.
    """
    rigs: list[int | None] = [None] * len(seeds) if rig_seeds is None else list(rig_seeds)
    if len(rigs) != len(seeds):
        raise ValueError(f"{len(rigs)} rig seeds for {len(seeds)} flights")
    check_training(rigs, seeds)
    nmpc = Nmpc(load_nmpc_config(), load_robot_params() if params is None else params)
    env = np.zeros(12)
    out = np.full((len(seeds), 12), np.nan)
    for n, (s, rig) in enumerate(tqdm(list(zip(seeds, rigs, strict=True)),
                                      desc=f"expert envelope {ref.name}", unit="flight",
                                      leave=False, disable=len(seeds) < 2)):
        f = fly(ref, policy=placeholder_policy(ref),
                controller=lambda _c: NmpcController(nmpc, ref), scenario=scenario, seed=s,
                tube=False, rig_seed=rig, config=DEFAULT_CONFIG if config is None else config)
        where = f"seed {s}" + ("" if rig is None else f", rig {rig}")
        if not f.metrics.get("success"):
            if log is not None:
                log(f"expert envelope: {where} left out, the expert did not complete it "
                    f"({f.metrics.get('crash') or 'not landed upright'})")
            continue
        level = excursion(f, art)
        if level is not None:
            if log is not None:
                grew = [COMPONENTS[k] for k in range(12) if level[k] > max(env[k], 1e-6)]
                log(f"expert envelope: {where}, widens {', '.join(grew) or 'nothing'}")
            env = np.maximum(env, level)
            out[n] = level
    return out


def deviations(f: Flight, art: PolicyArtifact) -> tuple[np.ndarray, np.ndarray] | None:
    """(t_traj (N,) s, |x'_est - x'_mpc(t)| (N, 12)) of flight f on the ticks it tracked while
    the tube centre of `art` was airborne (the monitor's coordinates: est_omega aligned onto
    art's r1_mpc), None if there were none."""
    rows = [r for r in f.result.rows if str(r["mode"]).startswith("TRACKING")]
    if not rows:
        return None
    t = np.array([r["t_traj"] for r in rows], dtype=float)
    p, v, q, w = (np.array([r[k] for r in rows], dtype=float)
                  for k in ("est_p", "est_v", "est_q", "est_omega"))
    i = np.clip(np.round(t / art.dt).astype(int), 0, art.t.size - 1)
    _, w_nn, _ = align(q, w, art.r1_mpc[i])
    xp = tube_coordinates(p, v, q, w_nn)
    xc = np.stack([np.interp(t, art.t, art.xp_mpc[:, k]) for k in range(12)], axis=1)
    air = xc[:, 2] >= AIRBORNE_M
    if not air.any():
        return None
    return t[air], np.abs(xp - xc)[air]


def excursion(f: Flight, art: PolicyArtifact) -> np.ndarray | None:
    """max |x'_est - x'_mpc(t)| (12,) over `deviations(f, art)`, None if there were none."""
    dev = deviations(f, art)
    return None if dev is None else np.asarray(dev[1].max(axis=0))


def _worst(t: np.ndarray, dev: np.ndarray, half: np.ndarray,
           ignore: tuple[str, ...]) -> tuple[np.ndarray, float]:
    """The worst component of dev (N, 12) in half-widths `half` (12,) at each time (N,),
    components in `ignore` left out, and the spacing of t (s)."""
    scale = np.where(np.isin(np.array(COMPONENTS), ignore), 0.0, 1.0 / half)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    return (dev * scale).max(axis=1), dt


def held_level(t: np.ndarray, dev: np.ndarray, half: np.ndarray, hold: float,
               ignore: tuple[str, ...] = ()) -> float:
    """The largest level, in half-widths `half` (12,), that the worst component of dev
    (N, 12) at times t (N,) s holds for `hold` s: the monitor hands over when it exceeds 1
    (flight_server.control.monitor: outside for exit_after_s). Components in `ignore` do
    not count. Ticks are taken as contiguous at the spacing of t."""
    worst, dt = _worst(t, dev, half, ignore)
    n = max(1, round(hold / dt) + 1)
    if worst.size < n:
        return float(worst.min()) if worst.size else 0.0
    return float(np.lib.stride_tricks.sliding_window_view(worst, n).min(axis=1).max())


def would_exit(t: np.ndarray, dev: np.ndarray, half: np.ndarray, tube: TubeConfig) -> bool:
    """Whether the monitor `tube` hands over a flight whose deviations dev (N, 12) at times
    t (N,) s are measured in half-widths `half` (12,): its rule (TubeConfig.exit_due)
    replayed on the worst component (flight_server.control.monitor.exit_ticks)."""
    worst, dt = _worst(t, dev, half, tube.ignore)
    return bool(exit_ticks(worst, dt, tube))


def refresh_monitor(path: str | Path, expert_seeds: list[int] | None = None,
                    add: bool = False,
                    expert_rigs: list[int | None] | None = None,
                    scenario: str | None = None,
                    references: Path | None = None,
                    log: Callable[[str], None] | None = None,
                    same_flights: bool = False) -> np.ndarray:
    """Re-derive the artifact's dx' at `path` from the Monte-Carlo part its provenance holds
    (after a change of ESTIMATE_MARGIN, LAG or DXP_FLOOR, or of the envelope's scale); with
    `expert_seeds`, the expert's envelope on the emulator (expert_excursions) is measured
    anew over those flights, with `same_flights` over the flights the provenance records
    (seeds and rigs), else the stored one is kept; with `add`, the new flights widen the
    stored envelope instead of replacing it (the envelope of both sets of flights). Kept
    per-flight excursions scale the half-widths (rtmpc.artifact.envelope_scale).
    expert_rigs: the rig of each of those flights (training rigs of the family, None: the
    rig as written). scenario: what those flights fly (a name or a file; default: the rig
    file the artifact was trained for, provenance.rig, else nominal); the expert's model is
    the artifact's recorded rig body when it has one. references: the folder holding
    NAME.npz of a trajectory outside the library (default: references/). log: told each new
    flight's part (expert_excursions). The file is rewritten. Returns the new dx' (12,)."""
    art = load_policy(path)
    mm = art.provenance.get("monitor_margins")
    if not isinstance(mm, dict) or "monte_carlo" not in mm:
        raise ValueError(f"{path}: no provenance.monitor_margins.monte_carlo to start from")
    mc = np.asarray(mm["monte_carlo"], dtype=float)
    env = mm.get("expert_emulator")
    seeds = mm.get("expert_seeds")
    rigs = mm.get("expert_rigs")
    exc = stored_excursions(mm)
    if same_flights:
        if expert_seeds or expert_rigs is not None or add:
            raise ValueError("same_flights re-flies the recorded flights: no expert_seeds, "
                             "expert_rigs or add with it")
        if not seeds:
            raise ValueError(f"{path}: no expert_seeds recorded to fly again")
        expert_seeds = list(seeds)
        expert_rigs = list(rigs) if rigs is not None else None
    if expert_seeds:
        new_rigs: list[int | None] = (list(expert_rigs) if expert_rigs is not None
                                      else [None] * len(expert_seeds))
        rig = art.provenance.get("rig")
        params = None
        if isinstance(rig, dict) and "mass_kg" in rig:
            nominal = load_robot_params()
            ixx, iyy, izz = (float(v) for v in rig["inertia_kg_m2"])
            params = replace(nominal, mass=float(rig["mass_kg"]), inertia=(ixx, iyy, izz),
                             arm_x=float(rig["arm_m"][0]), arm_y=float(rig["arm_m"][1]))
        where = scenario or (str(rig["file"]) if isinstance(rig, dict) and "file" in rig
                             else "nominal")
        ref = (resolve_reference(art.name) if references is None
               else resolve_reference(art.name, references))
        new_exc = expert_excursions(ref, art, expert_seeds,
                                    scenario=where, rig_seeds=new_rigs, params=params, log=log)
        new = excursion_envelope(new_exc)
        if add and env is not None:
            env = np.maximum(np.asarray(env, dtype=float), new).tolist()
            old_rigs = rigs if rigs is not None else [None] * len(seeds or [])
            seeds = [*(seeds or []), *expert_seeds]
            rigs = [*old_rigs, *new_rigs]
            # the stored flights' own rows, when kept; else the scale cannot be re-derived
            exc = None if exc is None else np.concatenate([exc, new_exc])
        else:
            env = new.tolist()
            seeds = list(expert_seeds)
            rigs = new_rigs
            exc = new_exc
    env_arr = None if env is None else np.asarray(env, dtype=float)
    if env_arr is None:
        exc = None  # the flights' rows belong to an envelope
    dxp = monitor_half_widths(mc, art.xp_mpc, art.dt, env_arr, exc)
    margins = monitor_margins(mc, art.xp_mpc, art.dt, env_arr, seeds, rigs, exc)
    prov = {**art.provenance, "monitor_margins": margins}
    save_policy(Path(path), replace(art, dxp=dxp, provenance=prov))
    return dxp
