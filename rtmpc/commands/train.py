"""`rtmpc train TRAJ | --all`: the imitation-learning chain, exported as a policy artifact.

Reference, expert demonstration with sensitivities, tube (cached `rtmpc tube` runs reused),
sampling augmentation, behaviour cloning, DAgger, selection by lockstep evaluation under
disturbances, export to OUT/NAME.npz (OUT/NAME_hN.npz for --hidden N other than 128).
Intermediate files go to runs/train-NAME-hN-<hash>-s<seed>/.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from rtmpc.commands.expert import REPO


def register(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "train", help="imitation learning: SA + BC + DAgger -> policy artifact",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("traj", nargs="*", metavar="TRAJ", help="library name or reference .npz")
    p.add_argument("--all", action="store_true",
                   help="every library trajectory (hidden 128) and the saccade size sweep "
                        "(hidden 8, 16, 32, 64)")
    p.add_argument("--hidden", type=int, default=128, help="neurons per hidden layer (8-128)")
    p.add_argument("--activation", choices=("tanh", "relu"), default="tanh")
    p.add_argument("--budget", choices=("quick", "library", "full"), default="full")
    p.add_argument("--executor", default=None,
                   help="for the tube when none is cached: serial, process, process:N or "
                        "tcp://HOST:PORT (default: process pool)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--out", type=Path, default=REPO / "policies", help="artifact directory")
    p.add_argument("--runs", type=Path, default=REPO / "runs", help="parent of run folders")
    p.set_defaults(func=run)
    return p


def jobs(args: argparse.Namespace) -> list[tuple[str, int]]:
    from rtmpc.trajectories import library_names

    out = [(t, args.hidden) for t in args.traj]
    if args.all:
        out += [(t, 128) for t in library_names()]
        out += [("saccade", h) for h in (8, 16, 32, 64)]
    return list(dict.fromkeys(out))


def run(args: argparse.Namespace) -> int:
    from rtmpc.executor import get_executor
    from rtmpc.train import train

    todo = jobs(args)
    if not todo:
        print("rtmpc train: give TRAJ names or --all")
        return 2
    if any(not 1 <= h <= 4096 for _, h in todo):
        print("rtmpc train: --hidden must be in 1..4096")
        return 2
    ex = get_executor(args.executor) if args.executor else None
    done = []
    try:
        for name, hidden in todo:
            t0 = time.monotonic()
            print(f"== train {name} (hidden {hidden}, budget {args.budget})", flush=True)
            rep = train(name, hidden=hidden, budget=args.budget, executor=ex, out=args.out,
                        runs=args.runs, seed=args.seed, activation=args.activation,
                        threads=args.threads)
            done.append({"trajectory": name, "hidden": hidden, "policy": str(rep.policy_path),
                         "selected": rep.candidates[rep.selected]["stage"],
                         "rms_position_cm": rep.candidates[rep.selected]["rms_position_cm"],
                         "expert_solves": rep.expert_solves,
                         "minutes": round((time.monotonic() - t0) / 60.0, 1)})
            print(json.dumps(done[-1]), flush=True)
    finally:
        if ex is not None:
            ex.shutdown()
    return 0
