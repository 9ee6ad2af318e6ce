"""One NMPC demonstration with sensitivities, saved to a run folder."""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from hil import FlightRecord, flight_metrics
from protocol import REPO, ReferenceArtifact
from robot_model import load_robot_params
from rtmpc.expert.demonstrations import EmulatorPlant, ModelPlant, Plant, run_demonstration
from rtmpc.expert.montecarlo import load_tube_config
from rtmpc.expert.nmpc import Nmpc, load_nmpc_config
from rtmpc.expert.sensitivity import KktSensitivity
from rtmpc.reference import resolve_reference
from rtmpc.workspace import EXPERT_CODE, config_hash, run_dir


def demo_summary(demo: Any, ref: ReferenceArtifact, crashed: str | None = None) -> dict[str, Any]:
    """Tracking and solver figures of a demonstration.

    RMS lateral, altitude and position error (cm) over the maneuver segments. The flight
    metrics of docs/architecture.md, from hil.metrics.flight_metrics with flips counted.
    RMS and max position error over the whole flight (cm). Solve time p50 and p99 (ms,
    ipopt's), iterations, sensitivity time p50 and p99 (ms), failures.
    """
    idx = np.minimum(np.round(demo.t / ref.dt).astype(int), ref.t.size - 1)
    err = np.linalg.norm(demo.x_mpc[:, 0:3] - ref.x[idx, 0:3], axis=1)
    tm = 1e3 * demo.solve_time
    st = 1e3 * np.asarray(demo.sensitivity_time, dtype=float)
    st = st[np.isfinite(st)]
    t_all = np.append(demo.t, demo.t[-1] + demo.dt)
    x_all = np.vstack((demo.x_mpc, demo.x_final))
    try:
        m: dict[str, Any] = flight_metrics(FlightRecord(t_all, x_all, 0.0, crashed, True), ref)
    except ValueError:  # a run shorter than the start of the maneuver segment
        m = dict.fromkeys(("rms_lateral_cm", "rms_altitude_cm", "rms_position_cm",
                           "max_speed_cms", "max_body_angle_deg", "max_angular_speed_dps",
                           "flips_completed", "success"))
    return {"trajectory": ref.name, "steps": int(demo.t.size), "dt": demo.dt,
            "rms_lateral_cm": m["rms_lateral_cm"], "rms_altitude_cm": m["rms_altitude_cm"],
            "rms_segment_position_cm": m["rms_position_cm"],
            "max_speed_cms": m["max_speed_cms"],
            "max_body_angle_deg": m["max_body_angle_deg"],
            "max_angular_speed_dps": m["max_angular_speed_dps"],
            "flips_completed": m["flips_completed"], "flips_expected": ref.flips,
            "success": m["success"], "crash": crashed,
            "rms_position_cm": float(100 * np.sqrt(np.mean(err**2))),
            "max_position_cm": float(100 * err.max()),
            "solve_ms_p50": float(np.median(tm)), "solve_ms_p99": float(np.percentile(tm, 99)),
            "iterations_p50": float(np.median(demo.iterations)),
            "iterations_p99": float(np.percentile(demo.iterations, 99)),
            "iterations_max": int(demo.iterations.max()),
            "sensitivity_ms_p50": float(np.median(st)) if st.size else None,
            "sensitivity_ms_p99": float(np.percentile(st, 99)) if st.size else None,
            "solver_failures": demo.failures,
            "k_missing": int(np.sum(~np.isfinite(demo.K[:, 0, 0]))),
            "notes": list(demo.notes[:20])}


def expert_options(plant: str = "model", scenario: str = "nominal", disturbed: bool = False,
                   duration: float | None = None, sensitivity: bool = True,
                   nmpc_overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The options that, with the configs and the reference, make an expert run's hash."""
    opts: dict[str, Any] = {"plant": plant, "scenario": scenario if plant == "emulator" else None,
                            "disturbed": bool(disturbed), "duration": duration,
                            "sensitivity": bool(sensitivity)}
    if nmpc_overrides:
        opts["nmpc"] = dict(sorted(nmpc_overrides.items()))
    if plant == "emulator":
        sc = REPO / "configs" / "scenarios" / f"{scenario}.toml"
        if sc.exists():
            opts["scenario_sha256"] = hashlib.sha256(sc.read_bytes()).hexdigest()[:12]
    return opts


def expert_folder(traj: str, *, seed: int = 0, out: Path = REPO / "runs",
                  **options: Any) -> Path:
    """Where run_expert(traj, seed=seed, **options) writes (it may not exist yet)."""
    ref = resolve_reference(traj)
    digest = config_hash(ref, expert_options(**options), EXPERT_CODE)
    return out / f"expert-{ref.name}-{digest}-s{seed}"


def run_expert(traj: str, *, seed: int = 0, plant: str = "model", scenario: str = "nominal",
               disturbed: bool = False, duration: float | None = None,
               sensitivity: bool = True, nmpc_overrides: dict[str, Any] | None = None,
               out: Path = REPO / "runs", force: bool = False, progress: bool = True
               ) -> tuple[Path, dict[str, Any]]:
    """One demonstration into runs/expert-NAME-<hash>-s<seed>/ (demo.npz, summary.json).

    plant "model" (robot_model RK4; `disturbed`: random walks in W of [tube]) or "emulator"
    (plant_emulator core, `scenario`). nmpc_overrides replace [nmpc] keys (e.g. horizon,
    step). An existing complete run folder is reused unless `force`. Returns (folder, summary).
    """
    ref = resolve_reference(traj)
    opts = expert_options(plant, scenario, disturbed, duration, sensitivity, nmpc_overrides)
    digest = config_hash(ref, opts, EXPERT_CODE)
    d = out / f"expert-{ref.name}-{digest}-s{seed}"
    if not force and (d / "summary.json").exists() and (d / "demo.npz").exists():
        return d, json.loads((d / "summary.json").read_text())
    params = load_robot_params()
    cfg = load_nmpc_config()
    if nmpc_overrides:
        cfg = replace(cfg, **nmpc_overrides)
    pl: Plant
    if plant == "emulator":
        pl = EmulatorPlant(params, scenario)
    else:
        w = load_tube_config().disturbance if disturbed else None
        pl = ModelPlant(params, w)
    nmpc = Nmpc(cfg, params)
    sens = KktSensitivity(nmpc.problem, cfg.active_tol) if sensitivity else None
    total = ref.duration if duration is None else duration
    steps = int(np.floor(total / 0.005 + 1e-9))
    with tqdm(total=steps, desc=f"expert {ref.name}", unit="step", disable=not progress,
              mininterval=5.0) as bar:
        demo = run_demonstration(nmpc, ref, pl, np.random.default_rng(seed),
                                 sensitivity=sens, duration=duration,
                                 progress=lambda _k: bar.update(1))
    crash = getattr(pl, "crash", None)
    crashed = None if crash is None else str(getattr(crash, "reason", crash))
    d = run_dir(out, "expert", ref.name, digest, seed)
    meta = {"trajectory": ref.name, "seed": seed, "config_hash": digest, **opts,
            "horizon": cfg.horizon, "step": cfg.step}
    arrays: dict[str, Any] = {**demo.arrays(), "ref_t": ref.t, "ref_x": ref.x, "ref_u": ref.u}
    np.savez_compressed(d / "demo.npz", **arrays)
    summary = {**meta, **demo_summary(demo, ref, crashed)}
    (d / "summary.json").write_text(json.dumps(summary, indent=2))
    return d, summary
