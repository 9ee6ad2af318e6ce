"""`rtmpc label-check DEMO_DIR TUBE_DIR [--steps N] [--scales 0.1 0.3 1] [--bin 0.5]`.

The NMPC against the tangential predictor it linearises, per time bin and perturbation scale
(rtmpc.evaluation.label_check).
"""

from __future__ import annotations

import argparse
import json
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from robot_model import load_robot_params
from rtmpc.evaluation import compare, rms_by_bin
from rtmpc.expert import Nmpc, input_scale, load_nmpc_config
from rtmpc.problem import default_sets
from rtmpc.reference import resolve_reference


def register(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "label-check", help="the NMPC against its tangential predictor",
        description="How far the tangential predictor is from the NMPC it linearises, "
                    "against the perturbation.")
    p.add_argument("demo", type=Path, help="expert demonstration folder (demo.npz)")
    p.add_argument("tube", type=Path, help="tube folder (tube.npz)")
    p.add_argument("--steps", type=int, default=480, help="demonstration steps (from 0)")
    p.add_argument("--scales", type=float, nargs="+", default=[0.1, 0.3, 1.0])
    p.add_argument("--bin", type=float, default=0.5, help="s per row")
    p.add_argument("--json", type=Path, default=None, help="also write the rows here")
    p.set_defaults(func=partial(run, parser=p))
    return p


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    for f in (args.demo / "demo.npz", args.tube / "tube.npz"):
        if not f.exists():
            parser.error(f"{f} not found")
    if args.steps < 2 or args.bin <= 0 or any(s <= 0 for s in args.scales):
        parser.error("--steps >= 2, --bin > 0, --scales > 0")
    name = json.loads((args.tube / "tube.json").read_text())["trajectory"]
    ref = resolve_reference(name)
    params = load_robot_params()
    sets = default_sets(params)
    u_set = (sets.u_mpc.G, sets.u_mpc.h)
    nmpc = Nmpc(load_nmpc_config(), params, u_set)
    with np.load(args.demo / "demo.npz") as z, np.load(args.tube / "tube.npz") as tz:
        n = min(args.steps, z["t"].size)
        t, x, u, K, dx = z["t"][:n], z["x_mpc"][:n], z["u_mpc"][:n], z["K"][:n], tz["dx"]
    res = compare(nmpc, ref, t, x, u, K, dx, args.scales, u_set, input_scale(params))
    rows: list[dict[str, Any]] = []
    print(f"{name}: NMPC against the tangential predictor, {n} steps, scaled input units")
    print("| s | t (s) | error F | error tau_x | error tau_y | feedback F | feedback tau_x "
          "| feedback tau_y | solves ok |")
    print("|---|---|---|---|---|---|---|---|---|")
    for s, r in res.items():
        for (a, b, e), (_, _, f) in zip(rms_by_bin(t, r["error"], args.bin),
                                        rms_by_bin(t, r["feedback"], args.bin), strict=True):
            m = (t >= a) & (t < b)
            ok = float(np.mean(r["ok"][m]))
            rows.append({"scale": s, "t0": a, "t1": b, "error": e.tolist(),
                         "feedback": f.tolist(), "ok": ok})
            print(f"| {s:g} | {a:.1f}-{b:.1f} | " + " | ".join(f"{v:.4f}" for v in e) + " | "
                  + " | ".join(f"{v:.4f}" for v in f) + f" | {100 * ok:.0f} % |")
    if args.json is not None:
        args.json.write_text(json.dumps({"trajectory": name, "steps": n, "rows": rows},
                                        indent=2))
    return 0
