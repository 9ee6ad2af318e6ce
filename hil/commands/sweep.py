"""`hil sweep`: the paper's experiments (hil.sweep), then docs/RESULTS.md.

    hil sweep [--repeats 5] [--only ID...] [--force] [--controllers nn[,baseline]]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from hil.results import DOCS, REGENERATE, generated_note, write_results
from hil.run import stderr_progress
from hil.sweep import DEFAULT_SWEEP, run_sweep, select, sweep_items


def register(subparsers: Any) -> argparse.ArgumentParser:
    s: argparse.ArgumentParser = subparsers.add_parser(
        "sweep", help="the paper's experiments, then docs/RESULTS.md")
    s.add_argument("--repeats", type=int, default=5)
    s.add_argument("--only", nargs="+", metavar="ID", help="experiment ids, groups (rate, "
                   "delay_rate, hidden, robust, library, heldout, wing) or fnmatch patterns, e.g. "
                   "lib_*_baseline")
    s.add_argument("--force", action="store_true", help="fly experiments already done")
    s.add_argument("--controllers", default="nn",
                   help="who flies the rate and robustness experiments: nn, baseline or "
                        "nn,baseline (the library is flown by both)")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--out", type=Path, default=DEFAULT_SWEEP, help="sweep directory")
    s.add_argument("--docs", type=Path, default=DOCS, help="where RESULTS.md goes")
    s.add_argument("--list", action="store_true", help="list the experiments and exit")
    s.set_defaults(func=run)
    return s


def run(ns: argparse.Namespace) -> int:
    ctrls = tuple(c.strip() for c in ns.controllers.split(",") if c.strip())
    if not ctrls or any(c not in ("nn", "baseline") for c in ctrls):
        print(f"hil sweep: --controllers must name nn and/or baseline, got {ns.controllers!r}",
              file=sys.stderr)
        return 2
    items = select(sweep_items(ns.repeats, ctrls, ns.seed), ns.only)
    if ns.list:
        for it in items:
            print(f"{it.id:32s} {it.exp.trajectory} {it.exp.scenario} {it.exp.controller}"
                  + (f" {it.exp.rate_hz} Hz" if it.exp.rate_hz else "")
                  + (f" h{it.exp.hidden}" if it.exp.hidden else ""))
        return 0
    command = f"hil sweep --repeats {ns.repeats}" + \
        (f" --controllers {ns.controllers}" if ctrls != ("nn",) else "") + \
        (" --only " + " ".join(ns.only) if ns.only else "")
    run_sweep(ns.out, items, force=ns.force, progress=stderr_progress, command=command)
    # RESULTS.md names the command that flies all of it; a partial sweep's own command is
    # recorded in its run folders and in the generated line
    path = write_results(ns.out, ns.docs, REGENERATE,
                         f"{generated_note()} Last sweep: `{command}`.")
    print(f"results: {path}")
    return 0
