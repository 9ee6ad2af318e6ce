"""`rtmpc expert TRAJ`: an NMPC demonstration with sensitivities, saved to a run folder.

TRAJ is a library name (references/TRAJ.npz, planned on the fly when absent) or a path to a
reference artifact. The run folder runs/expert-TRAJ-<config hash>-s<seed>/ holds demo.npz
(t, x_mpc, u_mpc, K, solve statistics) and summary.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from protocol import REPO
from rtmpc.expert import run_expert


def register(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "expert", help="NMPC demonstration with sensitivities K",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("traj", metavar="TRAJ", help="library name or reference .npz")
    p.add_argument("--seed", type=int, default=0, help="random seed (disturbances, emulator)")
    p.add_argument("--plant", choices=("model", "emulator"), default="model",
                   help="model: robot_model RK4; emulator: plant_emulator core")
    p.add_argument("--scenario", default="nominal", help="emulator scenario (with --plant "
                   "emulator)")
    p.add_argument("--disturbed", action="store_true",
                   help="model plant with random-walk disturbances in W ([tube] of rtmpc.toml)")
    p.add_argument("--duration", type=float, default=None, help="s (default: whole reference)")
    p.add_argument("--no-sensitivity", action="store_true", help="skip K")
    p.add_argument("--out", type=Path, default=REPO / "runs", help="parent of the run folder")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    d, summary = run_expert(args.traj, seed=args.seed, plant=args.plant,
                            scenario=args.scenario, disturbed=args.disturbed,
                            duration=args.duration, sensitivity=not args.no_sensitivity,
                            out=args.out, force=True)
    print(json.dumps({k: summary[k] for k in ("rms_lateral_cm", "rms_altitude_cm",
                                             "rms_position_cm", "max_position_cm",
                                             "flips_completed", "solve_ms_p50",
                                             "solve_ms_p99", "iterations_p50",
                                             "sensitivity_ms_p50", "solver_failures")},
                     indent=2))
    print(f"wrote {d}")
    return 0 if summary["solver_failures"] == 0 else 1
