"""`rtmpc train TRAJ | --all`: the imitation-learning chain, exported as a policy artifact.

Reference, expert demonstration with sensitivities, tube (cached `rtmpc tube` runs reused),
sampling augmentation, behaviour cloning, DAgger, selection by lockstep evaluation under
disturbances, export to OUT/NAME.npz (OUT/NAME_hN.npz for --hidden N other than 128).
Intermediate files go to runs/train-NAME-hN-<hash>-s<seed>/. With --rig RIG.toml (a scenario
written by `rtmpc identify`) the chain trains for that rig (rtmpc.chain; docs/bringup.md).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from protocol import REPO, ConfigError, load_reference
from rtmpc.budgets import jobs
from rtmpc.chain import policy_file, train
from rtmpc.expert.family import load_rig_file
from rtmpc.workspace import get_executor


def register(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "train", help="imitation learning: SA + BC + DAgger -> policy artifact",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("traj", nargs="*", metavar="TRAJ", help="library name or reference .npz")
    p.add_argument("--all", action="store_true",
                   help="what `make policies` ships: the saccade (full budget and its "
                        "overrides), the rest of the library (library budget) and the saccade "
                        "size sweep (hidden 8, 16, 32, 64; full budget, BC up to 2000 epochs); "
                        "budget options apply to TRAJ only")
    p.add_argument("--hidden", type=int, default=128, help="neurons per hidden layer (8-128)")
    p.add_argument("--activation", choices=("tanh", "relu"), default="tanh")
    p.add_argument("--budget", choices=("quick", "library", "full", "shipped"), default="full",
                   help="shipped: the recipe `make policies` trains a library trajectory "
                        "with (the library budget and its overrides; full for the saccade and "
                        "for trajectories outside the library), e.g. to retrain it --rig")
    p.add_argument("--bc-epochs", type=int, default=None, metavar="N",
                   help="behaviour-cloning epochs (default: the budget's)")
    p.add_argument("--bc-minutes", type=int, default=None, metavar="M",
                   help="wall-clock cap of behaviour cloning (min; default: the budget's, "
                        "library 15, full none)")
    p.add_argument("--dagger-rollouts", type=int, default=None, metavar="N",
                   help="DAgger demonstrations per iteration (default: the budget's)")
    p.add_argument("--dagger-iterations", type=int, default=None, metavar="N",
                   help="DAgger iterations (default: the budget's)")
    p.add_argument("--tube-mapping-error", type=float, default=None, metavar="E",
                   help="per-module lift calibration error (fraction, < 1) the tube's W "
                        "covers; its rollouts fly the 16 corners of the box (default: the "
                        "budget's, none)")
    p.add_argument("--tube-wraps", type=float, default=None, metavar="P",
                   help="the tube's W also wraps the tether after a completed body flip with "
                        "probability P (rtmpc.expert.DisturbanceSet; default: the budget's, "
                        "none)")
    p.add_argument("--tube-snags", type=float, default=None, metavar="RATE",
                   help="the tube's W also holds tether snags at RATE per second (pulls "
                        "towards the tether's anchor, the emulator's force and duration; "
                        "rtmpc.expert.DisturbanceSet; default: the budget's, none)")
    p.add_argument("--ft-epochs", type=int, default=None, metavar="N",
                   help="DAgger fine-tuning epochs per iteration (default: the budget's)")
    p.add_argument("--ft-lr", type=float, default=None, metavar="LR",
                   help="Adam step the DAgger fine-tuning starts from, decayed to a tenth "
                        "(default: the budget's; full 1e-3, library 2e-4)")
    p.add_argument("--dagger-gate", type=float, default=None, metavar="S",
                   help="expert-gated DAgger rollouts: the NMPC takes over while the state is "
                        "outside S x the policy's tube and hands the robot back inside half "
                        "of that (default: the budget's, 0: the policy flies every rollout)")
    p.add_argument("--dagger-samples", type=int, default=None, metavar="N",
                   help="states drawn around each relabelled DAgger state with its "
                        "sensitivity (default: the budget's; full 0, library 20)")
    p.add_argument("--canonical-q", action="store_const", const=1, default=None,
                   help="the network's quaternion sign from rtmpc.hemisphere (w >= 0 away from "
                        "upside down: every flip alike) instead of the expert's continuous path")
    p.add_argument("--phase-time", action="store_const", const=1, default=None,
                   help="for a trajectory of identical repeated blocks (the ten flips): the "
                        "network's time input maps every repeat onto the first "
                        "(rtmpc.periodic), so it learns the block once from all of them")
    p.add_argument("--wide-scale", type=float, default=None, metavar="S",
                   help="draw half of each step's augmentation samples in the tube S times as "
                        "wide (S > 1; default: the budget's, 1: all in the tube)")
    p.add_argument("--exact-samples", type=int, default=None, metavar="N",
                   help="replace the augmented draws by N NMPC-labelled draws per step "
                        "(rtmpc.exact_labels; one expert solve each; with --phase-time only the "
                        "steps of distinct network time; default: the budget's, 0: none)")
    p.add_argument("--exact-scale", type=float, default=None, metavar="S",
                   help="half of the NMPC-labelled draws in the tube S times as wide (S >= 1; "
                        "default: the budget's, 1)")
    p.add_argument("--dagger-align", action="store_const", const=1, default=None,
                   help="relabel each DAgger state turned about its body z onto the expert's "
                        "body x-axis, the attitude the network sees (the NMPC would otherwise "
                        "label the yaw it regulates and the network cannot see)")
    p.add_argument("--body-inputs", action="store_const", const=1, default=None,
                   help="train the network without the frame alignment: it sees the body's "
                        "attitude, yaw included, as the NMPC does, and can learn the NMPC's "
                        "yaw regulation (policy artifact version 3)")
    p.add_argument("--residual", action="store_const", const=1, default=None,
                   help="a network residual to the expert's nominal: p - p_mpc, v - v_mpc in, "
                        "added to u_mpc out (budget tag u1)")
    p.add_argument("--anchored", nargs="?", type=int, const=1, default=None,
                   choices=(0, 1),
                   help="a network residual to the expert's tangential predictor u_mpc + K "
                        "(z - x_mpc), the law of its augmented labels: it learns what the "
                        "expert does beyond it (policy artifact version 5; budget tag n1); "
                        "the default for a trajectory outside the library, `--anchored 0` "
                        "trains it without")
    p.add_argument("--ft-keep-initial", action="store_const", const=1, default=None,
                   help="fine-tune each DAgger iteration on the initial augmented set beside "
                        "the DAgger demonstrations (the paper discards it)")
    p.add_argument("--rigs", type=int, default=None, metavar="N",
                   help="DAgger rollouts, selection and expert-envelope flights fly N training "
                        "rigs of the scenario's rig family in turn (hil.seeds; default: the "
                        "budget's, 0: the rig as written)")
    p.add_argument("--envelope-rigs", type=int, default=None, metavar="N",
                   help="N more expert-envelope flights, flight k on training rig k of the "
                        "rig family, so the monitor's tube holds the expert's own excursions "
                        "on the family's robots (budget tag vN; default: the budget's, 32 for "
                        "a trajectory outside the library, 0: none)")
    p.add_argument("--dagger-snags", type=float, default=None, metavar="RATE",
                   help="the DAgger rollouts fly the scenario with tether snags at RATE per "
                        "second (its force and duration; nominal's rate is 0.02), so the "
                        "states after a catch of the wire are relabelled (budget tag jN, N = "
                        "10 x RATE; default: the budget's, none)")
    p.add_argument("--tube-family", type=int, default=None, metavar="N",
                   help="the Monte-Carlo tube's rollouts fly N training rigs of the nominal "
                        "rig family, or of --rig's own (mass, inertia, arms, calibration; two "
                        "rollouts per rig at least; default: the budget's, 0: the rig as "
                        "written)")
    p.add_argument("--select-seeds", type=int, default=None, metavar="N",
                   help="lockstep flights per candidate policy in the selection (default: the "
                        "budget's, 2)")
    p.add_argument("--rig", type=Path, default=None, metavar="RIG.toml",
                   help="train for an identified rig (`rtmpc identify`'s scenario): the "
                        "expert's model has its mass, inertia and arms, the tube's plant its "
                        "lift errors (--tube-family: members of its own [rig] family, the "
                        "fit's uncertainty), every training flight flies it; default: the "
                        "rig as written in configs/")
    p.add_argument("--executor", default=None,
                   help="for the tube when none is cached: serial, process, process:N, dask "
                        "(a LocalCluster, one worker per core), dask:N or tcp://HOST:PORT "
                        "(a dask scheduler; default: process pool)")
    p.add_argument("--seed", type=int, default=0,
                   help="training seed of TRAJ (--all trains with SHIPPED_SEEDS, else 0)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--out", type=Path, default=REPO / "policies", help="artifact directory")
    p.add_argument("--runs", type=Path, default=REPO / "runs", help="parent of run folders")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    todo = jobs(args)
    if not todo:
        print("rtmpc train: give TRAJ names or --all")
        return 2
    if any(not 1 <= h <= 4096 for _, h, _, _ in todo):
        print("rtmpc train: --hidden must be in 1..4096")
        return 2
    if args.rig is not None:
        try:
            rig = load_rig_file(args.rig)
        except (ConfigError, OSError) as exc:
            print(f"rtmpc train: --rig: {exc}")
            return 2
        print(f"rig {rig.path} ({rig.digest})", flush=True)
    for name, hidden, _, _ in todo:
        src = Path(name)
        if src.suffix == ".npz" and src.is_file() and policy_file(
                args.out, load_reference(src).name, hidden).resolve() == src.resolve():
            print(f"rtmpc train: the policy would overwrite its reference {src}: give "
                  "--out another folder")
            return 2
    ex = get_executor(args.executor) if args.executor else None
    done = []
    try:
        for name, hidden, budget, seed in todo:
            t0 = time.monotonic()
            print(f"== train {name} (hidden {hidden}, budget {budget.name}, seed {seed})",
                  flush=True)
            rep = train(name, hidden=hidden, budget=budget, executor=ex, out=args.out,
                        runs=args.runs, seed=seed, activation=args.activation,
                        threads=args.threads, rig=args.rig)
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
