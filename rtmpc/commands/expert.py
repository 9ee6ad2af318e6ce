"""`rtmpc expert TRAJ`: an NMPC demonstration with sensitivities, saved to a run folder.

TRAJ is a library name (references/TRAJ.npz, planned on the fly when absent) or a path to a
reference artifact. The run folder runs/expert-TRAJ-<config hash>-s<seed>/ holds demo.npz
(t, x_mpc, u_mpc, K, solve statistics) and summary.json.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from protocol.artifacts import ReferenceArtifact, load_reference

REPO = Path(__file__).resolve().parent.parent.parent
CONFIG_FILES = ("configs/rtmpc.toml", "configs/robot.toml", "configs/actuators.toml")


def resolve_reference(traj: str, references: Path = REPO / "references") -> ReferenceArtifact:
    """A reference artifact from a path, references/NAME.npz, or planned from the library."""
    p = Path(traj)
    if p.suffix == ".npz" or p.exists():
        return load_reference(p)
    shipped = references / f"{traj}.npz"
    if shipped.exists():
        return load_reference(shipped)
    from rtmpc.plan import plan_named

    return plan_named(traj).artifact


def config_hash(ref: ReferenceArtifact, extra: dict[str, Any]) -> str:
    """sha256 (12 hex digits) over the config files, the reference arrays and the options."""
    h = hashlib.sha256()
    for f in CONFIG_FILES:
        h.update((REPO / f).read_bytes())
    for a in (ref.t, ref.x, ref.u):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    h.update(json.dumps(extra, sort_keys=True).encode())
    return h.hexdigest()[:12]


def run_dir(out: Path, kind: str, name: str, digest: str, seed: int) -> Path:
    d = out / f"{kind}-{name}-{digest}-s{seed}"
    d.mkdir(parents=True, exist_ok=True)
    return d


def demo_summary(demo: Any, ref: ReferenceArtifact) -> dict[str, Any]:
    """RMS / max position error (cm), solve time p50 / p99 (ms), iterations, failures."""
    idx = np.minimum(np.round(demo.t / ref.dt).astype(int), ref.t.size - 1)
    err = np.linalg.norm(demo.x_mpc[:, 0:3] - ref.x[idx, 0:3], axis=1)
    tm = 1e3 * demo.solve_time
    return {"trajectory": ref.name, "steps": int(demo.t.size), "dt": demo.dt,
            "rms_position_cm": float(100 * np.sqrt(np.mean(err**2))),
            "max_position_cm": float(100 * err.max()),
            "solve_ms_p50": float(np.median(tm)), "solve_ms_p99": float(np.percentile(tm, 99)),
            "iterations_p50": float(np.median(demo.iterations)),
            "iterations_max": int(demo.iterations.max()),
            "solver_failures": demo.failures,
            "k_missing": int(np.sum(~np.isfinite(demo.K[:, 0, 0]))),
            "notes": list(demo.notes[:20])}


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
    from tqdm import tqdm

    from robot_model.params import load_robot_params
    from rtmpc.demos import EmulatorPlant, ModelPlant, Plant, run_demonstration
    from rtmpc.nmpc import Nmpc, load_nmpc_config
    from rtmpc.sensitivity import KktSensitivity
    from rtmpc.tube import load_tube_config

    params = load_robot_params()
    cfg = load_nmpc_config()
    ref = resolve_reference(args.traj)
    plant: Plant
    if args.plant == "emulator":
        plant = EmulatorPlant(params, args.scenario)
    else:
        w = load_tube_config().disturbance if args.disturbed else None
        plant = ModelPlant(params, w)
    opts = {"plant": args.plant, "scenario": args.scenario if args.plant == "emulator" else None,
            "disturbed": bool(args.disturbed), "duration": args.duration,
            "sensitivity": not args.no_sensitivity}
    digest = config_hash(ref, opts)
    nmpc = Nmpc(cfg, params)
    sens = None if args.no_sensitivity else KktSensitivity(nmpc.problem, cfg.active_tol)
    total = ref.duration if args.duration is None else args.duration
    steps = int(np.floor(total / 0.005 + 1e-9))
    with tqdm(total=steps, desc=f"expert {ref.name}", unit="step") as bar:
        demo = run_demonstration(nmpc, ref, plant, np.random.default_rng(args.seed),
                                 sensitivity=sens, duration=args.duration,
                                 progress=lambda _k: bar.update(1))
    d = run_dir(args.out, "expert", ref.name, digest, args.seed)
    meta = {"trajectory": ref.name, "seed": args.seed, "config_hash": digest, **opts}
    arrays: dict[str, Any] = {**demo.arrays(), "ref_t": ref.t, "ref_x": ref.x, "ref_u": ref.u}
    np.savez_compressed(d / "demo.npz", **arrays)
    summary = {**meta, **demo_summary(demo, ref)}
    (d / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: summary[k] for k in ("rms_position_cm", "max_position_cm",
                                             "solve_ms_p50", "solve_ms_p99", "iterations_p50",
                                             "solver_failures")}, indent=2))
    print(f"wrote {d}")
    return 0 if demo.failures == 0 else 1
