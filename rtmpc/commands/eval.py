"""`rtmpc eval`: lockstep metrics of a policy, of its labels' law or of the NMPC expert.

    rtmpc eval POLICY [--ancillary DEMO_DIR | --nmpc [--aligned]]
    rtmpc eval --expert TRAJ --scenario NAME --seeds N [--out DIR]

POLICY is a policy artifact (.npz) or a trajectory name (policies/NAME.npz). Each seed is one
lockstep flight (rtmpc.evaluate: server core with the UKF, tube monitor and fallback against
the emulator core of the scenario; seeds 0..N-1 drive the emulator's noise and disturbances).
--expert flies the NMPC itself in the policy's slot of the same core at 200 Hz (the rate of
its demonstrations), from the same estimate, through the same allocation and plant, without a
tube monitor. --ancillary DEMO_DIR flies, in POLICY's slot and with its tube monitor, the
tangential predictor u_mpc + K (x - x_mpc) of that expert demonstration (rtmpc.ancillary: what
the policy's augmented labels are). --nmpc flies the NMPC in POLICY's slot with its tube
monitor; with --aligned the NMPC is fed the state the network is fed (attitude and rates turned
onto the expert's heading, frame alignment), so it cannot see the yaw: what a perfect imitation
would fly (rtmpc.evaluate.AlignedNmpcController). Each flight lists the emulator's
disturbance events (tether wraps and snags, faults) at trajectory time. Prints the paper's
metrics; with --out, DIR/metrics.json holds the keys of DESIGN.md's flight metrics (top
level: mean over seeds; `runs`: each flight).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from tqdm import tqdm

from hil import evaluate_policy
from protocol import REPO, load_policy
from rtmpc.evaluation import (
    evaluate_ancillary,
    evaluate_expert,
    evaluate_nmpc_in_slot,
    format_metrics,
)
from rtmpc.reference import resolve_reference


def register(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "eval", help="lockstep evaluation of a policy or of the NMPC expert",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("policy", nargs="?", metavar="POLICY", help="policy .npz or trajectory name")
    p.add_argument("--expert", metavar="TRAJ", default=None, help="evaluate the NMPC on TRAJ")
    p.add_argument("--scenario", default="nominal", help="emulator scenario")
    p.add_argument("--seeds", type=int, default=5, help="flights (seeds 0..N-1)")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--no-tube", action="store_true", help="policy without the tube monitor")
    p.add_argument("--ancillary", type=Path, default=None, metavar="DEMO_DIR",
                   help="fly the tangential predictor of this expert demonstration "
                        "(runs/expert-NAME-<hash>-s<seed>/) in POLICY's slot instead of its "
                        "network")
    p.add_argument("--nmpc", action="store_true",
                   help="fly the NMPC expert in POLICY's slot with its tube monitor")
    p.add_argument("--aligned", action="store_true",
                   help="with --nmpc: feed the NMPC the yaw-free state the network sees")
    p.add_argument("--out", type=Path, default=None, help="write DIR/metrics.json")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    if (args.policy is None) == (args.expert is None):
        print("rtmpc eval: give POLICY or --expert TRAJ (one of them)")
        return 2
    if args.ancillary is not None and args.policy is None:
        print("rtmpc eval: --ancillary flies in a POLICY's slot: give POLICY")
        return 2
    if args.nmpc and (args.policy is None or args.ancillary is not None):
        print("rtmpc eval: --nmpc flies in a POLICY's slot: give POLICY, not --ancillary")
        return 2
    if args.aligned and not args.nmpc:
        print("rtmpc eval: --aligned goes with --nmpc")
        return 2
    if args.ancillary is not None and not (args.ancillary / "demo.npz").exists():
        print(f"rtmpc eval: --ancillary: {args.ancillary / 'demo.npz'} not found")
        return 2
    if args.seeds < 1:
        print("rtmpc eval: --seeds must be >= 1")
        return 2
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    bar = tqdm(total=len(seeds), desc="eval", unit="flight")
    if args.expert is not None:
        ref = resolve_reference(args.expert)
        m = evaluate_expert(ref, scenario=args.scenario, seeds=seeds,
                            progress=lambda _s: bar.update(1))
    else:
        path = Path(args.policy)
        if not path.suffix == ".npz":
            path = REPO / "policies" / f"{args.policy}.npz"
        art = load_policy(path)
        ref = resolve_reference(art.name)
        if args.ancillary is not None:
            m = evaluate_ancillary(ref, art, args.ancillary, scenario=args.scenario,
                                   seeds=seeds, tube=not args.no_tube,
                                   progress=lambda _s: bar.update(1))
        elif args.nmpc:
            m = evaluate_nmpc_in_slot(ref, art, aligned=args.aligned, scenario=args.scenario,
                                      seeds=seeds, tube=not args.no_tube,
                                      progress=lambda _s: bar.update(1))
        else:
            m = evaluate_policy(ref, art, scenario=args.scenario, seeds=seeds,
                                tube=not args.no_tube, progress=lambda _s: bar.update(1))
        m["policy"] = str(path)
        m["hidden"] = art.hidden
    bar.close()
    print(format_metrics(m))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "metrics.json").write_text(json.dumps(m, indent=2, default=str))
        print(f"wrote {args.out / 'metrics.json'}")
    return 0 if m["success"] else 1
