"""`rtmpc heldout`: every library experiment on rigs no training step saw, in lockstep.

Flies each experiment (the library under nominal, the repeated saccade under 33 % mapping
error and 160 cm/s wind) on --rigs held-out members of its scenario's rig family, by the NN as
deployed, the model-based baseline and the NMPC expert without the monitor. Rig and emulator
seeds come from hil.seeds (held out from training, DAgger, selection and monitor
calibration). Flights are recorded one JSON file each under --out/flights/ and are not flown
again when the command is re-run. The figures go to --out/summary.json and, with --docs, to
docs/results/heldout.md, heldout.json and heldout_rms.png.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from tqdm import tqdm

from hil.lockstep import DEFAULT_CONFIG
from protocol import REPO
from rtmpc.evaluation.heldout import (
    CONTROLLERS,
    LIBRARY_EXPERIMENTS,
    check_records,
    paper_checks,
    plan_jobs,
    run_heldout,
    summarise,
)
from rtmpc.evaluation.heldout_report import PLOT, plot_heldout, render_heldout
from rtmpc.workspace import get_executor

DOCS = REPO / "docs" / "results"


def register(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "heldout", help="the library on held-out rigs (lockstep)", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rigs", type=int, default=20, help="held-out rigs per experiment")
    p.add_argument("--first-rig", type=int, default=0,
                   help="start at this held-out rig (0: rig seed 1000)")
    p.add_argument("--expert-rigs", type=int, default=None, metavar="N",
                   help="the expert flies the first N rigs only (default: all)")
    p.add_argument("--controllers", default=",".join(CONTROLLERS),
                   help="comma-separated subset of nn,baseline,expert")
    p.add_argument("--only", nargs="+", metavar="EXP",
                   help="experiments: " + ", ".join(e for e, _, _ in LIBRARY_EXPERIMENTS))
    p.add_argument("--trajectory", nargs="+", default=None, metavar="NAME",
                   help="fly these trajectories (under nominal) instead of the library's "
                        "experiments: NAME.npz in --references and in --policies")
    p.add_argument("--references", type=Path, default=REPO / "references",
                   help="folder of the reference artifacts NAME.npz (default: the library's)")
    p.add_argument("--executor", default=None,
                   help="serial, process, process:N, dask, dask:N (a LocalCluster) or "
                        "tcp://HOST:PORT (default: process pool)")
    p.add_argument("--policies", type=Path, default=REPO / "policies",
                   help="folder of the policy artifacts NAME.npz (default: the shipped ones)")
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG,
                   help="the server's configuration (default: configs/emulator.toml and the "
                        "files beside it)")
    p.add_argument("--out", type=Path, default=REPO / "runs" / "heldout",
                   help="folder of the flight records")
    p.add_argument("--docs", action="store_true",
                   help="also write docs/results/heldout.{md,json,png}")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    exps = LIBRARY_EXPERIMENTS
    if args.trajectory and args.only:
        raise SystemExit("rtmpc heldout: give --only (library experiments) or --trajectory, "
                         "not both")
    if args.trajectory:
        exps = tuple((t, t, "nominal") for t in args.trajectory)
    if args.only:
        known = {e for e, _, _ in LIBRARY_EXPERIMENTS}
        bad = sorted(set(args.only) - known)
        if bad:
            raise SystemExit(f"rtmpc heldout: unknown experiments {bad}; known: "
                             f"{', '.join(sorted(known))}")
        exps = tuple(e for e in LIBRARY_EXPERIMENTS if e[0] in args.only)
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    jobs = plan_jobs(exps, rigs=args.rigs, first_rig=args.first_rig,
                     expert_rigs=args.expert_rigs, controllers=controllers,
                     references=args.references, policies=args.policies,
                     config=args.config)
    executor = get_executor(args.executor)
    bar = tqdm(total=len(jobs), desc="heldout", unit="flight")
    last = [0]

    def progress(done: int, total: int, key: str) -> None:
        bar.update(done - last[0])
        last[0] = done
        bar.set_postfix_str(key)

    try:
        records = run_heldout(jobs, args.out, executor, progress)
    finally:
        bar.close()
        executor.shutdown()
    check_records(records)
    summary = summarise(records)
    checks = paper_checks(summary)
    doc = {"command": "rtmpc heldout " + " ".join(_argv(args)), "rigs": args.rigs,
           "first_rig": args.first_rig, "expert_rigs": args.expert_rigs,
           "summary": summary, "paper": checks}
    (args.out / "summary.json").write_text(json.dumps(doc, indent=1))
    text = render_heldout(doc)
    print(text)
    if args.docs:
        DOCS.mkdir(parents=True, exist_ok=True)
        (DOCS / "heldout.json").write_text(json.dumps(doc, indent=1))
        (DOCS / "heldout.md").write_text(text)
        plot_heldout(records, DOCS / PLOT)
        print(f"wrote {DOCS / 'heldout.md'}, heldout.json, heldout_rms.png")
    return 0


def _argv(args: argparse.Namespace) -> list[str]:
    out = [f"--rigs {args.rigs}"]
    if args.first_rig:
        out.append(f"--first-rig {args.first_rig}")
    if args.expert_rigs is not None:
        out.append(f"--expert-rigs {args.expert_rigs}")
    if args.controllers != ",".join(CONTROLLERS):
        out.append(f"--controllers {args.controllers}")
    if args.only:
        out.append("--only " + " ".join(args.only))
    if args.trajectory:
        out.append("--trajectory " + " ".join(args.trajectory))
    if args.references != REPO / "references":
        out.append(f"--references {args.references}")
    if args.policies != REPO / "policies":
        out.append(f"--policies {args.policies}")
    if args.config != DEFAULT_CONFIG:
        out.append(f"--config {args.config}")
    if args.docs:
        out.append("--docs")
    return out
