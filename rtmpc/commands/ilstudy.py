"""`rtmpc ilstudy compare | shipped | merge | plot`: the paper's imitation-learning claim.

The subcommands are rtmpc.ilstudy's compare, shipped, merge and plot (docs/imitation.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import rtmpc.ilstudy as ilstudy
from protocol import REPO


def register(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "ilstudy", help="expert solves against tracking error; shipped policies against "
                        "the expert",
        description=ilstudy.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="study", required=True)
    c = sub.add_parser("compare")
    c.add_argument("--traj", default="saccade")
    c.add_argument("--seeds", type=int, default=3)
    c.add_argument("--out", type=Path, default=REPO / "runs" / "ilstudy")
    s = sub.add_parser("shipped")
    s.add_argument("--seeds", type=int, default=5)
    s.add_argument("--only", nargs="*", default=None)
    s.add_argument("--out", type=Path, default=REPO / "runs" / "eval-shipped")
    s.add_argument("--policies", type=Path, default=REPO / "policies",
                   help="directory of the artifacts (default: the shipped ones)")
    mg = sub.add_parser("merge", help="merge `shipped` runs into one table")
    mg.add_argument("runs", nargs="+", type=Path, help="`shipped --out` directories")
    mg.add_argument("--into", type=Path, default=REPO / "docs" / "results")
    mg.add_argument("--seeds", type=int, default=5, help="seeds the runs flew (table header)")
    g = sub.add_parser("plot", help="redraw the comparison plot from its JSON")
    g.add_argument("json", type=Path)
    g.add_argument("--out", type=Path, default=None, help="PNG (default: beside the JSON)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    if args.study == "compare":
        ilstudy.compare(args.traj, args.seeds, args.out)
    elif args.study == "merge":
        rows = ilstudy.merge(args.runs, args.into, args.seeds)
        print(ilstudy.shipped_table(rows, args.seeds), end="")
    elif args.study == "plot":
        res = json.loads(args.json.read_text())
        ilstudy.plot(res, args.out or args.json.with_suffix(".png"), res.get("expert_rms_cm"))
    else:
        ilstudy.shipped(args.seeds, args.out, args.only, args.policies)
    return 0
