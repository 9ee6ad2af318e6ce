"""`rtmpc tube TRAJ`: the Monte-Carlo tube of the expert NMPC, saved to a run folder.

Nominal closed loop, then ROLLOUTS disturbed rollouts (W and the initial-state spread from
[tube] of configs/rtmpc.toml) through an executor (a process pool, or a Dask cluster with
--executor tcp://HOST:PORT). runs/tube-TRAJ-<config hash>-s<seed>/ holds tube.npz (nominal
x_mpc, u_mpc, tube centre x'_mpc, half-widths dx, dx', du, per-rollout maxima) and tube.json
(sizes in cm, cm/s, deg, deg/s, and every X_mpc / U_mpc violation).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rtmpc.commands.expert import REPO, config_hash, resolve_reference, run_dir


def register(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "tube", help="Monte-Carlo tube of the NMPC", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("traj", metavar="TRAJ", help="library name or reference .npz")
    p.add_argument("--rollouts", type=int, default=None, help="default: [tube] rollouts")
    p.add_argument("--executor", default=None,
                   help="serial, process, process:N or tcp://HOST:PORT (default: process pool)")
    p.add_argument("--seed", type=int, default=None, help="default: [tube] seed")
    p.add_argument("--duration", type=float, default=None, help="s (default: whole reference)")
    p.add_argument("--out", type=Path, default=REPO / "runs", help="parent of the run folder")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from robot_model.params import load_robot_params
    from rtmpc.executor import get_executor
    from rtmpc.nmpc import load_nmpc_config
    from rtmpc.sets import default_sets
    from rtmpc.tube import build_tube, load_tube_config

    params = load_robot_params()
    cfg = load_nmpc_config()
    tcfg = load_tube_config()
    if args.seed is not None:
        tcfg = replace(tcfg, seed=args.seed)
    if args.rollouts is not None:
        if args.rollouts < 1:
            raise SystemExit("--rollouts must be >= 1")
        tcfg = replace(tcfg, rollouts=args.rollouts)
    ref = resolve_reference(args.traj)
    sets = default_sets(params)
    digest = config_hash(ref, {"rollouts": tcfg.rollouts, "duration": args.duration,
                               "seed": tcfg.seed})

    def bar(it: Any, total: int) -> Any:
        return tqdm(it, total=total, desc=f"tube {ref.name}", unit="rollout")

    with get_executor(args.executor) as ex:
        res = build_tube(cfg, tcfg, params, ref, ex, sets=sets, duration=args.duration,
                         progress=bar)
    d = run_dir(args.out, "tube", ref.name, digest, tcfg.seed)
    np.savez_compressed(d / "tube.npz", t=res.nominal.t, x_mpc=res.nominal.x_mpc,
                        u_mpc=res.nominal.u_mpc, xp_mpc=res.xp_nominal, dx=res.dx,
                        dxp=res.dxp, du=res.du, per_rollout_dx=res.per_rollout_dx,
                        per_rollout_dxp=res.per_rollout_dxp, per_rollout_du=res.per_rollout_du)
    summary = {"trajectory": ref.name, "seed": tcfg.seed, "config_hash": digest,
               **res.summary()}
    (d / "tube.json").write_text(json.dumps(summary, indent=2))
    disp = summary["dxp_display"]
    assert isinstance(disp, dict)
    print("tube half-widths dx' (cm, cm/s, deg, deg/s): "
          + ", ".join(f"{k} {v:.2f}" for k, v in disp.items()))
    print(f"violations: {len(res.violations)} (nominal: {len(res.nominal_violations)}), "
          f"solver failures: {res.solver_failures}")
    print(f"wrote {d}")
    return 0 if not res.violations and not res.nominal_violations else 1
