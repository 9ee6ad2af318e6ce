"""`rtmpc fit-report RUN_DIR [--policy policy_0.npz] [--bin 0.5]`: a policy's label error in time.

The table of rtmpc.evaluation.fit_report for a policy of a `rtmpc train` run folder.
"""

from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from protocol import load_policy
from rtmpc.evaluation import format_report
from rtmpc.evaluation.fit_report import fit_report
from rtmpc.imitation import Weights


def register(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "fit-report", help="where a behaviour-cloned policy misses its labels in time",
        description="Where a behaviour-cloned policy misses its labels along the trajectory.")
    p.add_argument("run", type=Path, help="rtmpc train run folder")
    p.add_argument("--policy", default="policy_0.npz",
                   help="policy file in the run folder (policy_0.npz: the BC policy)")
    p.add_argument("--bin", type=float, default=0.5, help="time bin (s)")
    p.set_defaults(func=partial(run, parser=p))
    return p


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    data, pol = args.run / "dataset.npz", args.run / args.policy
    for f in (data, pol):
        if not f.exists():
            parser.error(f"{f} not found")
    if args.bin <= 0:
        parser.error("--bin must be > 0")
    with np.load(data, allow_pickle=True) as z:
        X, Y = np.asarray(z["X"]), np.asarray(z["Y"])
    a = load_policy(pol)
    w = Weights.from_artifact(a)
    r = fit_report(w, X, Y, args.bin, phase=a.phase)
    print(f"{pol}: squared error / out_std^2 per output over {len(X)} rows of {data}")
    print(format_report(r, args.bin))
    return 0
