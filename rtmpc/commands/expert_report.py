"""`rtmpc expert-report`: the expert RTMPC over the whole trajectory library, into docs/expert.md.

For every library trajectory it needs three run folders under runs/ (reused when present,
built with --run):
- expert-NAME-...: the NMPC on the emulator core (scenario nominal, true state) with K;
- expert-NAME-...: the NMPC on the model plant with random-walk disturbances in W;
- tube-NAME-...: the Monte-Carlo tube (nominal closed loop with K + ROLLOUTS rollouts);
plus, once, the saccade with the paper's horizon (N = 100 at 0.05 s) for the solve time.
All work goes through one executor (a process pool, or Dask with --executor tcp://HOST:PORT).
Without --run the table is written from the folders that exist (missing ones are marked).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from protocol import REPO
from rtmpc.expert import (
    REPORT_LIBRARY,
    REPORT_PARTS,
    REPORT_ROLLOUTS,
    build_report_runs,
    collect_report,
    render_report,
)
from rtmpc.workspace import get_executor


def _parse_rollouts(items: Sequence[str]) -> dict[str, int]:
    r = dict(REPORT_ROLLOUTS)
    for it in items:
        name, _, n = it.partition("=")
        if name not in r or not n.isdigit() or int(n) < 1:
            raise SystemExit(f"--rollouts {it!r}: expected NAME=N with a library name, N >= 1")
        r[name] = int(n)
    return r


def register(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "expert-report", help="expert NMPC and tubes over the library -> docs/expert.md",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", action="store_true", help="build the missing run folders first")
    p.add_argument("--executor", default=None,
                   help="serial, process, process:N, dask, dask:N (a LocalCluster) or "
                        "tcp://HOST:PORT (default: process pool)")
    p.add_argument("--rollouts", nargs="*", default=[], metavar="NAME=N",
                   help="override tube rollouts per trajectory")
    p.add_argument("--only", nargs="*", default=None, metavar="NAME", help="a subset")
    p.add_argument("--parts", nargs="*", default=list(REPORT_PARTS), choices=REPORT_PARTS,
                   help="which runs --run builds (default: all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=REPO / "runs", help="parent of the run folders")
    p.add_argument("--doc", type=Path, default=REPO / "docs" / "expert.md")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    trajs = tuple(args.only) if args.only else REPORT_LIBRARY
    bad = [t for t in trajs if t not in REPORT_LIBRARY]
    if bad:
        raise SystemExit(f"--only: not library trajectories: {bad}")
    rollouts = _parse_rollouts(args.rollouts)
    if args.run:
        with get_executor(args.executor) as ex:
            build_report_runs(trajs, rollouts, ex, seed=args.seed, out=args.out,
                              parts=args.parts)
    rows = collect_report(trajs, rollouts, seed=args.seed, out=args.out)
    cmd = "rtmpc expert-report --run --executor process:2"
    if args.rollouts:
        cmd += " --rollouts " + " ".join(args.rollouts)
    args.doc.parent.mkdir(parents=True, exist_ok=True)
    args.doc.write_text(render_report(rows, trajs, rollouts, cmd))
    print(f"wrote {args.doc}")
    missing = [t for t in trajs if any(rows[t][k] is None for k in
                                       ("emulator", "disturbed", "tube"))]
    if missing:
        print(f"missing runs: {missing}")
    return 0
