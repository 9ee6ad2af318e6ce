"""`rtmpc augment-check [TRAJ ...] [--runs runs] [--every 7] [--samples 100]`.

The share of the augmented labels no network input can explain, per trajectory
(rtmpc.evaluation.augment_check).
"""

from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path
from typing import Any

import rtmpc.evaluation.augment_check as augment_check
from rtmpc.evaluation import check
from rtmpc.reference import policy_names


def register(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "augment-check", help="label variance no network input explains",
        description=augment_check.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("traj", nargs="*", help="default: the library")
    p.add_argument("--runs", type=Path, default=Path("runs"))
    p.add_argument("--every", type=int, default=7, help="use every N-th step (default 7)")
    p.add_argument("--samples", type=int, default=100, help="states per step (default 100)")
    p.set_defaults(func=partial(run, parser=p))
    return p


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if args.every < 1 or args.samples < 20:
        parser.error("--every must be >= 1 and --samples >= 20")
    print("| trajectory | tube | within-step label variance | unexplained, yaw drawn | "
          "unexplained, tilt only |")
    print("|---|---|---|---|---|")
    for traj in args.traj or policy_names():
        r = check(traj, args.runs, args.every, args.samples)
        if r is None:
            print(f"| {traj} | (no cached demonstration and tube) | | | |")
            continue
        fmt = " / ".join
        print(f"| {traj} | {r['tube']} | {fmt(f'{v:.3f}' for v in r['tilt_var'])} | "
              f"{fmt(f'{100 * v:.2f} %' for v in r['yaw'])} | "
              f"{fmt(f'{100 * v:.2f} %' for v in r['tilt'])} |")
    return 0
