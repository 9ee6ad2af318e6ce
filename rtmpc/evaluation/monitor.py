"""The tube monitor's half-widths of a policy artifact, measured against the expert."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from flight_server.control import align, tube_coordinates
from hil.evaluate import fly
from hil.seeds import check_training
from protocol import PolicyArtifact, load_policy, save_policy
from robot_model import load_robot_params
from rtmpc.artifact import monitor_half_widths, monitor_margins
from rtmpc.evaluation.expert_flights import placeholder_policy
from rtmpc.expert import Nmpc, NmpcController, load_nmpc_config
from rtmpc.reference import resolve_reference

AIRBORNE_M = 0.01
"""m: tube-centre height above which the envelope is measured (the monitor's min_height_m)."""


def expert_envelope(ref: Any, art: PolicyArtifact, seeds: list[int],
                    scenario: str = "nominal") -> np.ndarray:
    """max |x'_est - x'_mpc(t)| (12,) over lockstep flights of the NMPC expert in the policy's
    slot (rtmpc.evaluate, tube monitor off, one flight per seed), while the tube centre of
    `art` is airborne: what the monitor would see of the expert itself on the emulator, where
    the Monte-Carlo tube's model plant has no sensing, delay or actuator lag."""

    check_training([None], seeds)
    nmpc = Nmpc(load_nmpc_config(), load_robot_params())
    env = np.zeros(12)
    for s in seeds:
        f = fly(ref, policy=placeholder_policy(ref),
                controller=lambda _c: NmpcController(nmpc, ref), scenario=scenario, seed=s,
                tube=False)
        rows = [r for r in f.result.rows if str(r["mode"]).startswith("TRACKING")]
        if not rows:
            continue
        t = np.array([r["t_traj"] for r in rows], dtype=float)
        p, v, q, w = (np.array([r[k] for r in rows], dtype=float)
                      for k in ("est_p", "est_v", "est_q", "est_omega"))
        i = np.clip(np.round(t / art.dt).astype(int), 0, art.t.size - 1)
        _, w_nn, _ = align(q, w, art.r1_mpc[i])
        xp = tube_coordinates(p, v, q, w_nn)
        xc = np.stack([np.interp(t, art.t, art.xp_mpc[:, k]) for k in range(12)], axis=1)
        air = xc[:, 2] >= AIRBORNE_M
        if air.any():
            env = np.maximum(env, np.max(np.abs(xp - xc)[air], axis=0))
    return env


def refresh_monitor(path: str | Path, expert_seeds: list[int] | None = None,
                    add: bool = False) -> np.ndarray:
    """Re-derive the artifact's dx' at `path` from the Monte-Carlo part its provenance holds
    (after a change of ESTIMATE_MARGIN, LAG or DXP_FLOOR); with `expert_seeds`, the expert's
    envelope on the emulator (expert_envelope) is measured anew over those flights, else the
    stored one is kept; with `add`, the new flights widen the stored envelope instead of
    replacing it (the envelope of both sets of flights). The file is rewritten. Returns the new
    dx' (12,)."""


    art = load_policy(path)
    mm = art.provenance.get("monitor_margins")
    if not isinstance(mm, dict) or "monte_carlo" not in mm:
        raise ValueError(f"{path}: no provenance.monitor_margins.monte_carlo to start from")
    mc = np.asarray(mm["monte_carlo"], dtype=float)
    env = mm.get("expert_emulator")
    seeds = mm.get("expert_seeds")
    if expert_seeds:
        new = expert_envelope(resolve_reference(art.name), art, expert_seeds)
        if add and env is not None:
            env = np.maximum(np.asarray(env, dtype=float), new).tolist()
            seeds = [*(seeds or []), *expert_seeds]
        else:
            env = new.tolist()
            seeds = list(expert_seeds)
    dxp = monitor_half_widths(mc, art.xp_mpc, art.dt,
                              None if env is None else np.asarray(env, dtype=float))
    prov = {**art.provenance, "monitor_margins": monitor_margins(
        mc, art.xp_mpc, art.dt, None if env is None else np.asarray(env, dtype=float), seeds)}
    save_policy(Path(path), replace(art, dxp=dxp, provenance=prov))
    return dxp
