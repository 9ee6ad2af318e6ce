"""`rtmpc tube TRAJ`: the Monte-Carlo tube of the expert NMPC, saved to a run folder.

Nominal closed loop (with its sensitivities K), then ROLLOUTS disturbed rollouts (W and the
initial-state spread from [tube] of configs/rtmpc.toml) through an executor (a process pool,
or a Dask cluster with --executor tcp://HOST:PORT). runs/tube-TRAJ-<config hash>-s<seed>/
holds tube.npz (nominal t, x_mpc, u_mpc, K, tube centre x'_mpc, half-widths dx, dx', du,
per-rollout maxima, the reference) and tube.json (sizes in cm, cm/s, deg, deg/s, and every
X_mpc / U_mpc violation). Load it back with rtmpc.tube.load_tube_run(folder); find folders
with rtmpc.tube.find_tube_runs(TRAJ, "runs", seed=...).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from protocol import REPO
from rtmpc.expert import run_tube


def register(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "tube", help="Monte-Carlo tube of the NMPC", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("traj", metavar="TRAJ", help="library name or reference .npz")
    p.add_argument("--rollouts", type=int, default=None, help="default: [tube] rollouts")
    p.add_argument("--executor", default=None,
                   help="serial, process, process:N, dask, dask:N (a LocalCluster) or "
                        "tcp://HOST:PORT (default: process pool)")
    p.add_argument("--seed", type=int, default=None, help="default: [tube] seed")
    p.add_argument("--duration", type=float, default=None, help="s (default: whole reference)")
    p.add_argument("--mapping-error", type=float, default=0.0, metavar="E",
                   help="W also holds per-module lift calibration errors up to E (fraction, "
                        "< 1); rollout i flies corner i mod 16 of that box, at least 16 "
                        "rollouts (default: 0)")
    p.add_argument("--wraps", type=float, default=0.0, metavar="P",
                   help="W also holds tether wraps: each completed body flip wraps the tether "
                        "with probability P (rtmpc.expert.DisturbanceSet), at least 16 rollouts "
                        "(default: 0)")
    p.add_argument("--snags", type=float, default=0.0, metavar="RATE",
                   help="W also holds tether snags at RATE per second (pulls towards the "
                        "tether's anchor, as the emulator's; rtmpc.expert.DisturbanceSet), at "
                        "least 16 rollouts (default: 0)")
    p.add_argument("--family", type=int, default=0, metavar="N",
                   help="rollouts fly N training rigs of the nominal rig family in turn (their "
                        "mass, inertia, arms and calibration errors: rtmpc.expert.family), two "
                        "rollouts per rig at least (default: 0, the rig as written)")
    p.add_argument("--no-sensitivity", action="store_true",
                   help="skip K along the nominal closed loop")
    p.add_argument("--out", type=Path, default=REPO / "runs", help="parent of the run folder")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    d, summary = run_tube(args.traj, rollouts=args.rollouts, seed=args.seed,
                          duration=args.duration, executor=args.executor,
                          sensitivity=not args.no_sensitivity, out=args.out, force=True,
                          mapping_error=args.mapping_error, wraps=args.wraps,
                          family=args.family, snags=args.snags)
    disp = summary["dxp_display"]
    assert isinstance(disp, dict)
    print("tube half-widths dx' (cm, cm/s, deg, deg/s): "
          + ", ".join(f"{k} {v:.2f}" for k, v in disp.items()))
    viol, nviol = summary["violations"], summary["nominal_violations"]
    assert isinstance(viol, list) and isinstance(nviol, list)
    print(f"violations: {len(viol)} (nominal: {len(nviol)}), "
          f"solver failures: {summary['solver_failures']}")
    print(f"wrote {d}")
    return 0 if not viol and not nviol else 1
