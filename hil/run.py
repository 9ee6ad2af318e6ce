"""`hil run`: N repeats of one experiment, their metrics (DIR/metrics.json) and plots.

DIR/metrics.json holds the flight-metric keys of docs/architecture.md. The top level is the mean
over the repeats (`success` only if every repeat succeeded), `runs` the same keys per repeat (plus
`flips_completed`, `crash` and `error`: why a repeat could not be evaluated or flown).
DIR/experiment.json records what was flown (policy file, hidden size, seeds, command);
DIR/runK/ holds each repeat's config, logs, truth, emulator summary and diagnostics.json
(clock check, estimate error, real-time health of both processes).
With a DAC target (`Experiment.dac_target`, docs/embedded.md) the emulator of every repeat is
started with `--dac-target` (through the environment variable plant_emulator.cli reads).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from hil.collect import estimate_lag, flight_record, truth_state
from hil.live import DEFAULT_RT_PRIORITY, FlightOutcome, FlightSpec, fly, read_summary
from hil.metrics import METRIC_KEYS, aggregate, flight_metrics, plant_events
from hil.plots import FlownRun, plot_flight, plot_path
from hil.runconfig import BASE_CONFIG, policy_path
from plant_emulator import read_truth
from protocol import REPO, ReferenceArtifact, load_reference, read_flight_log

Progress = Callable[[str], None]
RUN_KEYS = METRIC_KEYS[6:]
"""The per-run metric keys (the what-was-flown keys excluded)."""


@dataclass(frozen=True)
class Experiment:
    """One `hil run`: trajectory, scenario, controller ("nn" or "baseline"), feedback rate
    (Hz, None: the controller config's), policy file or hidden size (nn only), repeats and
    the first emulator seed (repeat k flies seed + k); rig_seed: the first member of the
    scenario's rig family (repeat k flies rig rig_seed + k, None: the rig as written);
    rt_priority: SCHED_FIFO priority of the two processes (0: ordinary scheduling);
    dac_target: the emulator's --dac-target ("auto" or HOST:PORT; None: its own DAC).
    c_policy, c_policy_variant: the server flies the exported C policy (the server's
    --c-policy, --c-policy-variant; None: the config's). core: (key, value) pairs set in
    the server config's [core] (hil run --core). actuators: the server's actuator
    calibration (hil run --actuators; None: the config's)."""

    trajectory: str
    scenario: str = "nominal"
    controller: str = "baseline"
    rate_hz: int | None = None
    policy: Path | None = None
    hidden: int | None = None
    repeats: int = 1
    seed: int = 1
    rt_priority: int = DEFAULT_RT_PRIORITY
    rig_seed: int | None = None
    dac_target: str | None = None
    c_policy: Path | None = None
    c_policy_variant: str | None = None
    core: tuple[tuple[str, Any], ...] = ()
    actuators: Path | None = None


def default_rate_hz() -> int:
    """[feedback].rate_hz of the controller config that configs/emulator.toml names."""
    with BASE_CONFIG.open("rb") as fh:
        paths = tomllib.load(fh).get("paths", {})
    ctrl = (BASE_CONFIG.parent / paths.get("controller", "controller.toml")).resolve()
    with ctrl.open("rb") as fh:
        return int(tomllib.load(fh).get("feedback", {}).get("rate_hz", 1000))


def load_library_reference(name: str) -> ReferenceArtifact:
    """references/NAME.npz as the server loads it."""
    with BASE_CONFIG.open("rb") as fh:
        paths = tomllib.load(fh).get("paths", {})
    ref_dir = (BASE_CONFIG.parent / paths.get("references", "../references")).resolve()
    path = ref_dir / f"{name}.npz"
    if not path.exists():
        known = sorted(p.stem for p in ref_dir.glob("*.npz"))
        raise FileNotFoundError(f"no reference {path}; library: {', '.join(known)}")
    return load_reference(path)


def failed_run(error: str, crash: str | None = None) -> dict[str, Any]:
    """A repeat that could not be evaluated: success False, figures None."""
    out: dict[str, Any] = {k: None for k in RUN_KEYS}
    out.update(success=False, flips_completed=None, crash=crash, error=error)
    return out


def evaluate(outcome: FlightOutcome, ref: ReferenceArtifact
             ) -> tuple[dict[str, Any], FlownRun | None, dict[str, Any]]:
    """Metrics of one flown repeat, its truth for the plots and its diagnostics."""
    files = outcome.files
    diag: dict[str, Any] = {"final_mode": outcome.final_mode, "error": outcome.error,
                            "wall_s": round(outcome.wall_s, 2),
                            "load_average": outcome.load_average}
    summary = read_summary(files.summary)
    if summary is not None:
        diag["emulator"] = {k: summary.get(k) for k in ("real_time_factor", "cpu_fraction",
                                                        "send_lateness_us", "dac", "packets",
                                                        "watchdog", "crash")}
        if "dac_target" in summary:
            diag["dac_target"] = summary["dac_target"]
    if not files.flight_log.exists() or not files.truth.exists():
        return failed_run(outcome.error or "no flight log or truth log"), None, diag
    try:
        log = read_flight_log(files.flight_log)
        truth = read_truth(files.truth)
        rec, win = flight_record(log.ticks, log.status, truth, summary, ref)
        m = flight_metrics(rec, ref)
    except Exception as exc:  # an unfinished or corrupt log (a process was killed)
        why = f"logs unreadable: {type(exc).__name__}: {exc}"
        diag["evaluate_error"] = why
        return failed_run(outcome.error or why), None, diag
    if outcome.error is not None:
        m["success"] = False
    m["error"] = outcome.error
    # the emulator's disturbance events at trajectory time, and when the fallback took over
    m["plant_events"] = plant_events([json.loads(e) for e in truth["event_json"]], win.t_start)
    m["fallback_at_s"] = (round(win.duration, 3) if win.exit_mode == "RECOVERY" else None)
    t, x = truth_state(truth)
    seg = (min(a for a, _ in ref.segments) + win.t_start,
           max(b for _, b in ref.segments) + win.t_start)
    lag, est_rms = estimate_lag(log.ticks["t"], log.ticks["est_p"], t, x[:, 0:3], seg)
    diag.update(modes=list(win.modes), tracking_exit=win.exit_mode,
                tracking_s=round(win.duration, 3), t_start=win.t_start,
                clock_lag_ms=None if math.isnan(lag) else round(1e3 * lag, 2),
                estimate_rms_mm=None if math.isnan(est_rms) else round(1e3 * est_rms, 3),
                log_complete=log.complete)
    return m, FlownRun(t - win.t_start, x), diag


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def format_table(metrics: dict[str, Any]) -> str:
    """The metrics as a text table: one row per key, the mean then each repeat."""
    runs = metrics.get("runs", [])
    head = ["metric", "mean"] + [f"run{k + 1}" for k in range(len(runs))]
    rows = [head]
    for key in ("success", *RUN_KEYS):
        rows.append([key, _fmt(metrics.get(key))] + [_fmt(r.get(key)) for r in runs])
    width = [max(len(r[i]) for r in rows) for i in range(len(head))]
    title = (f"{metrics['trajectory']} / {metrics['scenario']} / {metrics['controller']} @ "
             f"{metrics['rate_hz']:g} Hz, {metrics['repeats']} repeat(s)")
    lines = [title] + ["  ".join(c.rjust(width[i]) if i else c.ljust(width[i])
                                 for i, c in enumerate(r)) for r in rows]
    for k, r in enumerate(runs):
        if r.get("error") or r.get("crash"):
            lines.append(f"run{k + 1}: {r.get('crash') or ''} {r.get('error') or ''}".strip())
    return "\n".join(lines)


def source_version(repo: Path = REPO) -> str:
    """The checkout's commit (short hash, `-dirty` when tracked files differ from it), or
    "unknown" outside a git checkout."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=repo, check=True,
                              capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=repo, check=True, capture_output=True, text=True,
                               timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


def run_experiment(exp: Experiment, out_dir: Path, progress: Progress | None = None,
                   command: str = "") -> dict[str, Any]:
    """Fly exp.repeats flights, write DIR/metrics.json (with `flown_at`, local time of the
    start, and `commit`, the code flown), DIR/experiment.json and the plots.
    Returns the metrics. Raises FileNotFoundError for a missing reference or policy."""
    say = progress or (lambda s: None)
    flown_at = datetime.now().isoformat(timespec="minutes")
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    ref = load_library_reference(exp.trajectory)
    policy: Path | None = None
    if exp.controller == "nn":
        policy = policy_path(exp.trajectory, exp.hidden, exp.policy).resolve()
        if not policy.exists():
            raise FileNotFoundError(f"no policy artifact {policy} for {exp.trajectory!r} "
                                    f"(train it with `rtmpc train`, or fly --controller "
                                    f"baseline)")
    rate = exp.rate_hz if exp.rate_hz is not None else default_rate_hz()
    info = {**asdict(exp), "policy": None if policy is None else str(policy),
            "rate_hz": rate, "command": command, "out": str(out_dir)}
    (out_dir / "experiment.json").write_text(json.dumps(info, indent=2, default=str) + "\n")
    runs: list[dict[str, Any]] = []
    flown: list[FlownRun] = []
    for k in range(exp.repeats):
        seed = exp.seed + k

        def tell(s: str, k: int = k) -> None:
            say(f"[{exp.trajectory} {k + 1}/{exp.repeats}] {s}")

        rig_seed = None if exp.rig_seed is None else exp.rig_seed + k
        spec = FlightSpec(exp.trajectory, exp.scenario, exp.controller, exp.rate_hz, policy,
                          seed, rig_seed=rig_seed, rt_priority=exp.rt_priority,
                          dac_target=exp.dac_target, c_policy=exp.c_policy,
                          c_policy_variant=exp.c_policy_variant, core=exp.core,
                          actuators=exp.actuators)
        outcome = fly(spec, out_dir / f"run{k + 1}", ref.duration, tell)
        m, fr, diag = evaluate(outcome, ref)
        diag["seed"] = seed
        diag["rig_seed"] = rig_seed
        (outcome.files.dir / "diagnostics.json").write_text(
            json.dumps(diag, indent=2, default=str) + "\n")
        runs.append(m)
        if fr is not None:
            flown.append(fr)
        tell("success" if m["success"] else f"FAILED {m.get('crash') or m.get('error') or ''}"
             + (f"  rms lateral {m['rms_lateral_cm']:.2f} cm, altitude "
                f"{m['rms_altitude_cm']:.2f} cm" if m.get("rms_lateral_cm") is not None
                else ""))
    metrics = aggregate(runs, trajectory=exp.trajectory, scenario=exp.scenario,
                        controller=exp.controller, rate_hz=float(rate))
    metrics.update(flown_at=flown_at, commit=source_version())
    if exp.dac_target is not None:
        metrics["dac_target"] = exp.dac_target
    if exp.c_policy is not None:
        metrics["c_policy"] = str(exp.c_policy)
        metrics["c_policy_variant"] = exp.c_policy_variant or "f32"
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, default=_json) + "\n")
    title = (f"{exp.trajectory}, {exp.scenario}, {exp.controller} @ {rate} Hz"
             + (f", {exp.hidden} neurons" if exp.hidden else "")
             + f" ({len(flown)} of {exp.repeats} flights plotted, "
               f"{sum(bool(r['success']) for r in runs)} succeeded)")
    if flown:
        plot_flight(ref, flown, out_dir / "flight.png", title)
        plot_path(ref, flown, out_dir / "path.png", title)
    return metrics


def _json(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def stderr_progress(s: str) -> None:
    print(s, file=sys.stderr, flush=True)


__all__ = ["REPO", "Experiment", "evaluate", "format_table",
           "run_experiment"]
