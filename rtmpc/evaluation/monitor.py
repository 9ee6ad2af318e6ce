"""The tube monitor's half-widths of a policy artifact, measured against the expert."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from protocol import PolicyArtifact, save_policy
from rtmpc.artifact import monitor_half_widths, monitor_margins

AIRBORNE_M = 0.01
"""m: tube-centre height above which the envelope is measured (the monitor's min_height_m)."""


def expert_envelope(ref: Any, art: PolicyArtifact, seeds: list[int],
                    scenario: str = "nominal") -> np.ndarray:
    """max |x'_est - x'_mpc(t)| (12,) over lockstep flights of the NMPC expert in the policy's
    slot (rtmpc.evaluate, tube monitor off, one flight per seed), while the tube centre of
    `art` is airborne: what the monitor would see of the expert itself on the emulator, where
    the Monte-Carlo tube's model plant has no sensing, delay or actuator lag."""
    from flight_server.control import align, tube_coordinates
    from hil.evaluate import fly
    from robot_model import load_robot_params
    from rtmpc.evaluation.expert_flights import placeholder_policy
    from rtmpc.expert import Nmpc, NmpcController, load_nmpc_config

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
    from dataclasses import replace

    from protocol import load_policy
    from rtmpc.reference import resolve_reference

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


def main(argv: list[str] | None = None) -> int:
    """`python -m rtmpc.export --refresh-monitor POLICY.npz... [--expert-seeds N]`"""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m rtmpc.export", description=main.__doc__)
    ap.add_argument("--refresh-monitor", nargs="+", type=Path, required=True, metavar="NPZ")
    ap.add_argument("--expert-seeds", type=int, default=0, metavar="N",
                    help="measure the expert's envelope on the emulator anew over N lockstep "
                         "flights (seeds S..S+N-1); 0 keeps the stored one")
    ap.add_argument("--expert-first-seed", type=int, default=0, metavar="S",
                    help="first seed of those flights (default 0; seeds apart from the "
                         "evaluation's keep the monitor's calibration out of its test)")
    ap.add_argument("--add", action="store_true",
                    help="the new flights widen the stored envelope (both sets of flights) "
                         "instead of replacing it")
    args = ap.parse_args(argv)
    if args.expert_seeds < 0 or args.expert_first_seed < 0:
        ap.error("--expert-seeds and --expert-first-seed must be >= 0")
    seeds = list(range(args.expert_first_seed, args.expert_first_seed + args.expert_seeds))
    for p in args.refresh_monitor:
        dxp = refresh_monitor(p, seeds or None, add=args.add)
        print(f"{p}: dx' = {np.array2string(dxp, precision=4)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
