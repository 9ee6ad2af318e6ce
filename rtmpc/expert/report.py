"""The expert RTMPC over the whole trajectory library: its run folders and docs/expert.md.

For every library trajectory the report needs three run folders under runs/:
- expert-NAME-...: the NMPC on the emulator core (scenario nominal, true state) with K;
- expert-NAME-...: the NMPC on the model plant with random-walk disturbances in W;
- tube-NAME-...: the Monte-Carlo tube (nominal closed loop with K + ROLLOUTS rollouts);
plus, once, the saccade with the paper's horizon (N = 100 at 0.05 s) for the solve time.
build_report_runs builds the missing ones through one executor. collect_report reads them.
render_report writes the Markdown, marking missing folders.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from concurrent.futures import Executor, Future
from pathlib import Path
from typing import Any

from protocol import REPO
from rtmpc.expert.montecarlo import TUBE_JSON, load_tube_config
from rtmpc.expert.runs import expert_folder, run_expert
from rtmpc.expert.tube_runs import finish_tube, nominal_job, tube_folder

REPORT_LIBRARY = ("hover", "saccade", "repeated_saccade", "x_shape", "plus_shape",
                  "figure8", "circle", "flip", "flips_10")
"""The trajectories of the report."""
REPORT_ROLLOUTS = {"saccade": 24, "hover": 2, "repeated_saccade": 4, "x_shape": 4,
                   "plus_shape": 4, "figure8": 4, "circle": 4, "flip": 4, "flips_10": 4}
"""Tube rollouts per trajectory: about an hour of background work for the whole library on two
cores shared with other jobs. Measured under that load: 30-60 ms per closed-loop step. The
library is 19 180 steps per rollout set, hover alone 6 720. The saccade gets the most."""
REPORT_PARTS = ("emulator", "disturbed", "tube", "horizon")
"""The kinds of run folder the report reads."""
PAPER_HORIZON = {"horizon": 100, "step": 0.05}
"""NMPC overrides of the paper's horizon: N = 100 nodes at 0.05 s."""
_EMULATOR = {"plant": "emulator", "scenario": "nominal", "disturbed": False,
             "sensitivity": True}
_DISTURBED = {"plant": "model", "disturbed": True, "sensitivity": False}
_LONG = {"plant": "model", "disturbed": False, "sensitivity": False,
         "nmpc_overrides": PAPER_HORIZON}
_SHORT = {"plant": "model", "disturbed": False, "sensitivity": False}


def _expert_job(traj: str, seed: int, out: str, options: dict[str, Any]) -> dict[str, Any]:
    """One expert run as a picklable task. Returns its summary."""
    _, s = run_expert(traj, seed=seed, out=Path(out), progress=False, **options)
    return s


def _read(folder: Path, name: str) -> dict[str, Any] | None:
    f = folder / name
    return json.loads(f.read_text()) if f.exists() else None


def build_report_runs(trajs: Sequence[str], rollouts: dict[str, int], executor: Executor, *,
                      seed: int, out: Path, parts: Sequence[str] = REPORT_PARTS,
                      log: Any = print) -> None:
    """Submit every missing expert run and tube nominal of `parts`, then finish the tubes in
    order. rollouts: tube rollouts per trajectory. out: parent of the run folders."""
    futs: list[tuple[str, Future[Any]]] = []
    jobs: list[tuple[str, dict[str, Any]]] = []
    for part, opts in (("emulator", _EMULATOR), ("disturbed", _DISTURBED)):
        if part in parts:
            jobs += [(t, opts) for t in trajs]
    if "horizon" in parts:
        jobs += [("saccade", _LONG), ("saccade", _SHORT)]
    for traj, opts in jobs:
        if not (expert_folder(traj, seed=seed, out=out, **opts) / "summary.json").exists():
            futs.append((f"expert {traj} {opts['plant']}",
                         executor.submit(_expert_job, traj, seed, str(out), opts)))
    dt = load_tube_config().control_dt
    nominals: dict[str, Future[Any]] = {}
    for traj in trajs if "tube" in parts else ():
        d = tube_folder(traj, rollouts=rollouts[traj], seed=seed, out=out)
        if not (d / TUBE_JSON).exists():
            nominals[traj] = executor.submit(nominal_job, traj, dt, None, True)
    for traj, fut in nominals.items():
        nominal = fut.result()
        d, s = finish_tube(traj, nominal, executor, rollouts=rollouts[traj], seed=seed,
                           out=out, progress=False)
        log(f"tube {traj}: {s['rollouts']} rollouts, {len(s['violations'])} violations "
            f"-> {d}")
    for what, f in futs:
        try:
            s = f.result()
        except Exception as exc:  # one broken run must not lose the others
            log(f"{what}: FAILED: {type(exc).__name__}: {exc}")
            continue
        log(f"{what}: rms {s['rms_position_cm']:.2f} cm, failures {s['solver_failures']}")


def _f(v: Any, nd: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def collect_report(trajs: Sequence[str], rollouts: dict[str, int], *, seed: int,
                   out: Path) -> dict[str, dict[str, Any]]:
    """Summaries of the run folders per trajectory: emulator, disturbed, tube, long."""
    rows: dict[str, dict[str, Any]] = {}
    for traj in trajs:
        r: dict[str, Any] = {
            "emulator": _read(expert_folder(traj, seed=seed, out=out, **_EMULATOR),
                              "summary.json"),
            "disturbed": _read(expert_folder(traj, seed=seed, out=out, **_DISTURBED),
                               "summary.json"),
            "tube": _read(tube_folder(traj, rollouts=rollouts[traj], seed=seed, out=out),
                          "tube.json"),
        }
        tf = tube_folder(traj, rollouts=rollouts[traj], seed=seed, out=out)
        r["tube_folder"] = str(tf.relative_to(REPO) if tf.is_relative_to(REPO) else tf)
        rows[traj] = r
    rows["_long"] = {k: _read(expert_folder("saccade", seed=seed, out=out, **o),
                              "summary.json") for k, o in (("long", _LONG), ("short", _SHORT))}
    return rows


def _demo_lines(s: dict[str, Any] | None) -> list[str]:
    if s is None:
        return ["| (not run) | | | | | | | | | |"]
    return [f"| {_f(s['rms_lateral_cm'])} | {_f(s['rms_altitude_cm'])} | "
            f"{_f(s['rms_segment_position_cm'])} | {_f(s['max_speed_cms'], 0)} | "
            f"{s['flips_completed']} / {s['flips_expected']} | "
            f"{_f(s['solve_ms_p50'], 1)} / {_f(s['solve_ms_p99'], 1)} | "
            f"{_f(s['iterations_p50'], 0)} / {_f(s['iterations_p99'], 0)} / "
            f"{s['iterations_max']} | "
            f"{_f(s.get('sensitivity_ms_p50'), 1)} / {_f(s.get('sensitivity_ms_p99'), 1)} | "
            f"{s['solver_failures']} | {'yes' if s['success'] else 'NO'} |"]


def render_report(rows: dict[str, dict[str, Any]], trajs: Sequence[str],
                  rollouts: dict[str, int], command: str) -> str:
    """docs/expert.md from the collected summaries."""
    head = ("| plant | RMS lateral (cm) | RMS altitude (cm) | RMS position (cm) | "
            "max speed (cm/s) | flips | solve ms p50 / p99 | iterations p50 / p99 / max | "
            "K ms p50 / p99 | failed solves | success |")
    sep = "|---" * 11 + "|"
    out = [
        "# Expert RTMPC over the trajectory library",
        "",
        "The ancillary NMPC (rtmpc.nmpc; configs/rtmpc.toml [nmpc]) flies every library",
        "trajectory in lockstep at the paper's 0.005 s control step, from the true state:",
        "",
        "- **emulator**: the emulator core (plant_emulator, scenario `nominal`: actuator lag and",
        "  delay, +-5 % mapping error, 5 % inertia error, small random-walk disturbances), each",
        "  input through the flight server's AmplitudeAllocator and a DAC command; with the",
        "  sensitivity K = du0/dx0 (KKT solve, rtmpc.sensitivity) at every step;",
        "- **model + W**: the model plant (robot_model RK4) with random-walk disturbances in W",
        "  ([tube] of configs/rtmpc.toml);",
        "- **tube**: the Monte-Carlo tube (rtmpc.tube): the undisturbed closed loop on the model",
        "  plant (the tube centre, with K) and R disturbed rollouts (W and a random start",
        "  around x_ref(0)), run through the executor; every rollout is checked against X_mpc",
        "  and U_mpc (rtmpc.sets).",
        "",
        "Errors are true position against the reference over the maneuver segment (DESIGN.md",
        "flight metrics, rtmpc.metrics); flips are counted upright -> inverted -> upright.",
        "Solve times are ipopt's own wall time (warm-started, tol 1e-8) and K times the KKT",
        "solve, measured on a 2-vCPU VM shared with other work while two rollout workers ran:",
        "treat them as upper bounds; bench-quality numbers need an idle machine.",
        "",
        "Regenerate (runs missing folders in the background pool, then writes this file):",
        "",
        "```",
        command,
        "```",
        "",
        "## Horizon",
        "",
    ]
    long, short = rows["_long"]["long"], rows["_long"]["short"]
    conv = ("px", "py", "pz", "vx", "vy", "vz", "theta_x", "theta_y", "wx_nn", "wy_nn")
    out += [
        "N = 20 nodes at 0.025 s (a 0.5 s horizon) instead of the paper's N = 100 at 0.05 s",
        "(5 s). The 0.5 s still spans a whole flip (the rotation lasts 0.2-0.3 s) and its",
        "recovery, the 25 ms node keeps one RK4 step accurate at flip rates (~30 rad/s, under",
        "1 rad per node), and the reference supplies the feed-forward u_ref, so a longer",
        "look-ahead adds little; the solve is about an order of magnitude cheaper, which is",
        "what makes demonstrations at 200 Hz and Monte-Carlo tubes affordable. Measured once",
        "on the saccade (model plant, no disturbance, no K):",
        "",
        "| horizon | RMS position (cm) | solve ms p50 / p99 | iterations p50 / max |",
        "|---|---|---|---|",
    ]
    for label, s in (("N = 20, 0.025 s", short), ("N = 100, 0.05 s", long)):
        if s is None:
            out.append(f"| {label} | (not run) | | |")
        else:
            out.append(f"| {label} | {_f(s['rms_segment_position_cm'])} | "
                       f"{_f(s['solve_ms_p50'], 1)} / {_f(s['solve_ms_p99'], 1)} | "
                       f"{_f(s['iterations_p50'], 0)} / {s['iterations_max']} |")
    out += ["", "## Summary", "",
            "| trajectory | emulator RMS position (cm) | flips | emulator solve ms p50 / p99 | "
            "K ms p50 | model + W RMS position (cm) | tube R | tube position half-width "
            "max (cm) | tube violations |", "|---" * 9 + "|"]
    for traj in trajs:
        r = rows[traj]
        e, w, t = r["emulator"], r["disturbed"], r["tube"]
        cells = [traj,
                 _f(e["rms_segment_position_cm"]) if e else "-",
                 f"{e['flips_completed']} / {e['flips_expected']}" if e else "-",
                 f"{_f(e['solve_ms_p50'], 1)} / {_f(e['solve_ms_p99'], 1)}" if e else "-",
                 _f(e.get("sensitivity_ms_p50"), 1) if e else "-",
                 _f(w["rms_segment_position_cm"]) if w else "-",
                 str(t["rollouts"]) if t else "-",
                 _f(100 * max(t["dxp"][k] for k in conv[0:3])) if t else "-",
                 str(len(t["violations"]) + len(t["nominal_violations"])) if t else "-"]
        out.append("| " + " | ".join(cells) + " |")
    out += ["", "## Rollouts", "",
            "Tube rollouts per trajectory (seed 0): "
            + ", ".join(f"{t} {rollouts[t]}" for t in trajs) + ".", "",
            "## Per trajectory", ""]
    for traj in trajs:
        r = rows[traj]
        out += [f"### {traj}", "", head, sep]
        for label, key in (("emulator", "emulator"), ("model + W", "disturbed")):
            out += [f"| {label} " + _demo_lines(r[key])[0]]
        out.append("")
        t = r["tube"]
        if t is None:
            out += ["Tube: (not run)", ""]
            continue
        d = t["dxp_display"]
        out += ["| tube | R | position x / y / z (cm) | velocity x / y / z (cm/s) | "
                "tilt x / y (deg) | rate x / y (deg/s) | dF (mN) | violations | "
                "failed solves |",
                "|---" * 9 + "|",
                f"| half-width | {t['rollouts']} | "
                + " / ".join(_f(d[k]) for k in conv[0:3]) + " | "
                + " / ".join(_f(d[k]) for k in conv[3:6]) + " | "
                + " / ".join(_f(d[k]) for k in conv[6:8]) + " | "
                + " / ".join(_f(d[k], 1) for k in conv[8:10]) + " | "
                + f"{_f(1e3 * t['du'][0])} | "
                + f"{len(t['violations'])} (nominal {len(t['nominal_violations'])}) | "
                + f"{t['solver_failures']} |", ""]
        if t["violations"] or t["nominal_violations"]:
            out += ["Violations of X_mpc / U_mpc:", ""]
            out += [f"- {m}" for m in (t["nominal_violations"] + t["violations"])[:10]]
            out.append("")
        out += [f"Largest rollout position error from the reference: "
                f"{_f(t.get('rollout_max_position_error_cm'))} cm. Run folder: "
                f"`{r['tube_folder']}` (load with `rtmpc.tube.load_tube_run`).", ""]
    return "\n".join(out) + "\n"
