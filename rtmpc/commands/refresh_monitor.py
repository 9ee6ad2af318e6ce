"""`rtmpc refresh-monitor NPZ... [--expert-seeds N] [--expert-first-seed S] [--expert-rigs]
[--same-flights] [--scenario NAME|TOML] [--references DIR] [--add]`.

Re-derives each policy artifact's tube-monitor half-widths dx' from its provenance
(rtmpc.evaluation.refresh_monitor) and rewrites the file. With --expert-seeds the expert's
envelope on the emulator is measured anew over N lockstep flights.
"""

from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from flight_server.control import COMPONENTS
from hil.seeds import TRAINING_RIGS
from protocol import PolicyArtifact, load_policy
from rtmpc.artifact import base_half_widths, envelope_scores, stored_excursions
from rtmpc.evaluation import refresh_monitor


def register(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "refresh-monitor", help="re-derive the tube monitor's half-widths of policy artifacts",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("policies", nargs="+", type=Path, metavar="NPZ", help="policy artifacts")
    p.add_argument("--expert-seeds", type=int, default=0, metavar="N",
                   help="measure the expert's envelope on the emulator anew over N lockstep "
                        "flights (seeds S..S+N-1); 0 keeps the stored one")
    p.add_argument("--expert-first-seed", type=int, default=0, metavar="S",
                   help="first seed of those flights (default 0; seeds apart from the "
                        "evaluation's keep the monitor's calibration out of its test)")
    p.add_argument("--expert-rigs", action="store_true",
                   help="fly flight k on training rig k of the scenario's rig family "
                        "(hil.seeds.TRAINING_RIGS), so the envelope covers the family; "
                        "default: the rig as written")
    p.add_argument("--scenario", default=None, metavar="NAME|TOML",
                   help="the scenario those flights fly (default: the rig file the artifact was "
                        "trained for, rtmpc train --rig, else nominal)")
    p.add_argument("--references", type=Path, default=None, metavar="DIR",
                   help="folder holding NAME.npz for a trajectory outside the library "
                        "(default: references/, else planned from the library)")
    p.add_argument("--same-flights", action="store_true",
                   help="fly the expert again on the seeds and rigs the artifact records "
                        "(keeps each flight's excursions, from which the half-widths' "
                        "envelope scale is derived)")
    p.add_argument("--add", action="store_true",
                   help="the new flights widen the stored envelope (both sets of flights) "
                        "instead of replacing it")
    p.set_defaults(func=partial(run, parser=p))
    return p


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if args.expert_seeds < 0 or args.expert_first_seed < 0:
        parser.error("--expert-seeds and --expert-first-seed must be >= 0")
    if args.same_flights and (args.expert_seeds or args.expert_rigs or args.add):
        parser.error("--same-flights flies the recorded flights: no --expert-seeds, "
                     "--expert-rigs or --add with it")
    seeds = list(range(args.expert_first_seed, args.expert_first_seed + args.expert_seeds))
    for p in args.policies:
        rigs: list[int | None] | None = (
            [TRAINING_RIGS[k] for k in range(len(seeds))] if args.expert_rigs else None)
        dxp = refresh_monitor(p, seeds or None, add=args.add, expert_rigs=rigs,
                              scenario=args.scenario, references=args.references,
                              log=tqdm.write, same_flights=args.same_flights)
        print(f"{p}: dx' = {np.array2string(dxp, precision=4)}{_scale_text(load_policy(p))}")
    return 0


def _scale_text(art: PolicyArtifact) -> str:
    """', envelope scale F (flight K: seed S, rig R, COMPONENT)' when the artifact keeps its
    flights' excursions."""
    mm = art.provenance["monitor_margins"]
    exc = stored_excursions(mm)
    if exc is None or "envelope_scale" not in mm:
        return ""
    scores = envelope_scores(exc, base_half_widths(np.asarray(mm["monte_carlo"]), art.xp_mpc,
                                                   art.dt))
    if not np.isfinite(scores[:, 0]).any():
        return f", envelope scale {mm['envelope_scale']:.3f}"
    r = int(np.nanargmax(scores[:, 0]))
    seeds, rigs = mm.get("expert_seeds") or [], mm.get("expert_rigs") or []
    where = f"seed {seeds[r]}" if r < len(seeds) else f"flight {r}"
    if r < len(rigs) and rigs[r] is not None:
        where += f", rig {rigs[r]}"
    kept = int(np.isfinite(exc).all(axis=1).sum())
    return (f", envelope scale {mm['envelope_scale']:.3f} over {kept} flights (set by {where}"
            f" in {COMPONENTS[int(scores[r, 1])]})")
