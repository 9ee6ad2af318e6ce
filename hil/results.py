"""docs/RESULTS.md from a sweep directory: our HIL figures beside the paper's.

The paper's numbers (its text: Results and Fig. 6) are in PAPER_TARGETS; each target names
the experiment, the metric, the comparison and the paper's figure. A target is met when the
mean over the repeats satisfies it and every repeat succeeded; otherwise RESULTS.md says
"missed" with the real figure and the cause it can read from the runs (failed repeats and
their errors, missing policies, real-time health).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from hil.sweep import (
    DELAY_SCENARIO,
    HIDDEN,
    LIBRARY,
    RATES,
    ROBUST_SCENARIOS,
    WING_LIBRARY,
    WING_REPEATS,
    WING_SCENARIO,
)
from protocol import REPO

REGENERATE = "hil sweep --repeats 5 --controllers nn,baseline"
DOCS = REPO / "docs"
"""Where RESULTS.md goes (its plots and archived metrics in DOCS/results/)."""


@dataclass(frozen=True)
class Target:
    """The paper's figure `paper` for `metric` of experiment `exp_id`; op "<=" (an error
    to stay under) or ">=" (a speed to reach)."""

    exp_id: str
    label: str
    metric: str
    op: str
    paper: float
    unit: str


PAPER_TARGETS: tuple[Target, ...] = (
    Target("lib_saccade_nn", "saccade", "rms_lateral_cm", "<=", 1.12, "cm"),
    Target("lib_saccade_nn", "saccade", "rms_altitude_cm", "<=", 0.75, "cm"),
    Target("lib_repeated_saccade_nn", "repeated saccade", "rms_lateral_cm", "<=", 2.58, "cm"),
    Target("lib_repeated_saccade_nn", "repeated saccade", "rms_altitude_cm", "<=", 1.28, "cm"),
    Target("lib_x_shape_nn", "x_shape", "rms_lateral_cm", "<=", 2.11, "cm"),
    Target("lib_x_shape_nn", "x_shape", "rms_altitude_cm", "<=", 1.24, "cm"),
    Target("lib_plus_shape_nn", "plus_shape", "rms_lateral_cm", "<=", 2.72, "cm"),
    Target("lib_plus_shape_nn", "plus_shape", "rms_altitude_cm", "<=", 0.74, "cm"),
    Target("lib_figure8_nn", "figure8", "max_speed_cms", ">=", 197.0, "cm/s"),
    Target("lib_figure8_nn", "figure8", "rms_lateral_cm", "<=", 2.60, "cm"),
    Target("lib_figure8_nn", "figure8", "rms_altitude_cm", "<=", 1.33, "cm"),
    # the paper: 152 cm/s on the perimeter (the segment); the issue asks for >= 150
    Target("lib_circle_nn", "circle", "mean_speed_cms", ">=", 150.0, "cm/s"),
    Target("lib_circle_nn", "circle", "rms_lateral_cm", "<=", 1.80, "cm"),
    Target("lib_circle_nn", "circle", "rms_altitude_cm", "<=", 1.84, "cm"),
    Target("lib_flip_nn", "flip", "rms_position_cm", "<=", 2.24, "cm"),
    Target("lib_flips_10_nn", "flips_10 (all ten complete)", "rms_position_cm", "<=", 2.49,
           "cm"),
    Target("robust_mapping_error_33_nn", "repeated saccade, 33% mapping error",
           "rms_position_cm", "<=", 4.72, "cm"),
    Target("robust_wind_160_nn", "repeated saccade, 160 cm/s wind", "rms_position_cm", "<=",
           4.58, "cm"),
)

FINDINGS = "findings.md"
"""Hand-written analysis of the misses in docs/results/, linked from RESULTS.md when present."""

RATE_FLAT_FACTOR = 2.19
"""Paper: above 200 Hz the RMS position error changed within 119% (factor 2.19)."""
RATE_LOSS_FACTOR = 2.0
RATE_LOSS_SUCCESS_DROP = 0.4
"""A 'marked loss' at 50 Hz: twice the 1000 Hz error, or a success rate at least 40 points
below the 1000 Hz one (paper: +472 %, success rate down 60 %). One failed repeat in five is a
20-point drop, within what single tube exits produce at other rates, so it is not one."""


# --------------------------------------------------------------------------- reading


def load_sweep(sweep_dir: Path) -> dict[str, dict[str, Any]]:
    """id -> {"metrics": ... | None, "skipped": reason | None, "dir": Path}."""
    out: dict[str, dict[str, Any]] = {}
    if not sweep_dir.is_dir():
        return out
    for d in sorted(p for p in sweep_dir.iterdir() if p.is_dir()):
        entry: dict[str, Any] = {"metrics": None, "skipped": None, "dir": d}
        m = d / "metrics.json"
        s = d / "skipped.json"
        if m.exists():
            entry["metrics"] = json.loads(m.read_text())
        elif s.exists():
            entry["skipped"] = json.loads(s.read_text()).get("reason", "skipped")
        else:
            continue
        out[d.name] = entry
    return out


def _f(v: Any, nd: int = 2) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int | float):
        return f"{v:.{nd}f}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def successes(m: dict[str, Any]) -> tuple[int, int]:
    runs = m.get("runs", [])
    return sum(1 for r in runs if r.get("success")), len(runs)


PRECEDING_S = 0.5
"""s: an emulator disturbance this long or less before the fallback took over is named with it."""


def handover(r: dict[str, Any]) -> str:
    """A failed run's tube exit, with when it came (`fallback_at_s`, trajectory time) and the
    emulator disturbance (`plant_events`) that began within PRECEDING_S before it, when the
    run recorded them."""
    at = r.get("fallback_at_s")
    if at is None:
        return "a tube exit handed it to the fallback"
    before = [e for e in r.get("plant_events") or []
              if e.get("t_traj") is not None and at - PRECEDING_S <= e["t_traj"] <= at]
    if not before:
        return f"a tube exit handed it to the fallback at {at:.2f} s"
    e = before[-1]
    what = str(e.get("kind", "event")).replace("_", " ")
    return (f"a tube exit handed it to the fallback at {at:.2f} s, "
            f"{at - e['t_traj']:.2f} s after a {what}")


def cause(m: dict[str, Any]) -> str:
    """What the runs say went wrong (empty when nothing did)."""
    parts: list[str] = []
    ok, n = successes(m)
    if ok < n:
        errs = [r.get("crash") or r.get("error")
                or (handover(r) if r.get("fallback_engaged") else "did not land upright at rest")
                for r in m.get("runs", []) if not r.get("success")]
        first = sorted(set(str(e).splitlines()[0][:120] for e in errs))
        parts.append(f"{n - ok} of {n} repeats failed ({'; '.join(first)})")
    late = m.get("tick_late_p99_us")
    if late is not None and late > 1000.0:
        parts.append(f"server tick lateness p99 {late:.0f} us (machine under load)")
    missed = m.get("dac_missed")
    if missed:
        parts.append(f"{missed:.0f} DAC cycles missed per flight")
    if m.get("fallback_engaged"):
        parts.append(f"fallback engaged ({m.get('tube_exits', 0):.1f} tube exits per flight)")
    return "; ".join(parts)


def verdict(t: Target, entry: dict[str, Any] | None) -> tuple[str, str, str]:
    """(our figure, verdict, cause) for one target."""
    if entry is None:
        return "–", "not flown", "no run in the sweep directory"
    if entry["metrics"] is None:
        return "–", "not flown", str(entry["skipped"])
    m = entry["metrics"]
    v = m.get(t.metric)
    ok_runs, n = successes(m)
    if v is None:
        return "–", "**missed**", cause(m) or "no figure"
    met = (v <= t.paper) if t.op == "<=" else (v >= t.paper)
    if met and ok_runs == n:
        return _f(v), "met", ""
    why = cause(m)
    if not met:
        why = (f"{_f(v)} {t.unit} vs {t.paper:g} {t.unit}" + (f"; {why}" if why else ""))
    return _f(v), "**missed**", why


# --------------------------------------------------------------------------- writing


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _metric(entries: dict[str, dict[str, Any]], exp_id: str, key: str) -> Any:
    e = entries.get(exp_id)
    if e is None or e["metrics"] is None:
        return None
    return e["metrics"].get(key)


def _succ(entries: dict[str, dict[str, Any]], exp_id: str) -> str:
    e = entries.get(exp_id)
    if e is None:
        return "not flown"
    if e["metrics"] is None:
        return "not flown (" + str(e["skipped"]).split(" (")[0] + ")"
    ok, n = successes(e["metrics"])
    return f"{ok}/{n}"


def _success_rate(entries: dict[str, dict[str, Any]], eid: str) -> float:
    """Share of successful repeats of an experiment (0 when it was not flown)."""
    e = entries.get(eid)
    if e is None or e["metrics"] is None:
        return 0.0
    ok, n = successes(e["metrics"])
    return ok / n if n else 0.0


def rate_trend(entries: dict[str, dict[str, Any]], controller: str,
               prefix: str = "rate") -> str:
    """The paper's rate trend checked on our rate sweep (ids PREFIX_<Hz>_<controller>) for one
    controller."""
    errs = {r: _metric(entries, f"{prefix}_{r}_{controller}", "rms_position_cm")
            for r in RATES}
    base = errs[1000]
    if base is None or base <= 0:
        return "not evaluated: the 1000 Hz run is missing"
    high = [errs[r] for r in RATES if r >= 200 and errs[r] is not None]
    flat = all(e <= RATE_FLAT_FACTOR * base for e in high)
    succ = {r: _succ(entries, f"{prefix}_{r}_{controller}") for r in RATES}
    failed = [f"{r} Hz {succ[r]}" for r in RATES
              if r >= 200 and succ[r].split("/")[0] != succ[r].split("/")[-1]]
    all_ok = not failed
    e50 = errs[50]
    s50 = succ[50]
    lost = (e50 is not None and e50 >= RATE_LOSS_FACTOR * base) or \
        _success_rate(entries, f"{prefix}_1000_{controller}") - \
        _success_rate(entries, f"{prefix}_50_{controller}") >= RATE_LOSS_SUCCESS_DROP - 1e-9
    worst = max(high) / base if high else float("nan")
    parts = [f"200-1000 Hz: worst error {worst:.2f}x the 1000 Hz one "
             f"({'within' if flat else 'beyond'} the paper's 2.19x), "
             + ("all flights succeeded" if all_ok else
                "some flights failed (" + ", ".join(failed) + ")")]
    if e50 is None:
        parts.append(f"50 Hz: {s50}")
    else:
        parts.append(f"50 Hz: {e50 / base:.2f}x the 1000 Hz error, {s50} succeeded "
                     f"({'a marked loss, as in the paper' if lost else 'no marked loss'})")
    trend = "matches" if flat and all_ok and lost else "does not match"
    return f"The trend {trend} the paper's: " + "; ".join(parts) + "."


def _copy_plots(entry: dict[str, Any], exp_id: str, out_dir: Path) -> list[str]:
    """Copy an experiment's PNGs to out_dir as <id>_flight.png / <id>_path.png."""
    names = []
    for stem in ("flight", "path"):
        if entry.get("archived"):  # flown by an earlier sweep: its plots are in out_dir
            if (out_dir / f"{exp_id}_{stem}.png").exists():
                names.append(f"{exp_id}_{stem}.png")
            continue
        src = Path(entry["dir"]) / f"{stem}.png"
        if src.exists():
            out_dir.mkdir(parents=True, exist_ok=True)
            dst = out_dir / f"{exp_id}_{stem}.png"
            shutil.copyfile(src, dst)
            names.append(dst.name)
    return names


def _delay_rate_section(entries: dict[str, dict[str, Any]]) -> list[str]:
    """The rate sweep on DELAY_SCENARIO (ids delay_rate_<Hz>_<ctrl>), when it was flown."""
    ctrls = sorted({k.rsplit("_", 1)[1] for k in entries if k.startswith("delay_rate_")},
                   key=lambda c: c != "nn")
    if not ctrls:
        return []
    L = [f"### The same on a rig with 10 ms more loop delay (`{DELAY_SCENARIO}`)", "",
         "On the nominal rig the saccade keeps flying at 50 Hz: its loop still has delay "
         "margin at a 20 ms hold. Where the cliff lies depends on the loop's delay, which the "
         "paper does not give "
         "(its simulation's t_d). The nominal rig's adds up to ~11 ms (Vicon 3 ms + frame "
         "age 1.25 ms + tick 0.5 ms + DAC cycle 1.8 ms + actuator 2.5 ms + filter 2.25 ms); in "
         "lockstep the loss at 50 Hz appears with 7.5-10 ms more "
         "([results/rate_delay.md](results/rate_delay.md)). This rig has 10 ms more, "
         "everything else nominal.", ""]
    for c in ctrls:
        L += _rate_table(entries, c, "delay_rate")
    return L


def _rate_table(entries: dict[str, dict[str, Any]], controller: str, prefix: str) -> list[str]:
    """One controller's rate sweep (ids PREFIX_<Hz>_<controller>): table and trend line."""
    rows = [[f"{r}", *(_f(_metric(entries, f"{prefix}_{r}_{controller}", k)) for k in
                       ("rms_position_cm", "rms_lateral_cm", "rms_altitude_cm")),
             _succ(entries, f"{prefix}_{r}_{controller}")] for r in RATES]
    table = _table(["rate (Hz)", "RMS position (cm)", "lateral", "altitude", "success"], rows)
    return [f"Controller: {controller}", "", *table, "", rate_trend(entries, controller, prefix),
            ""]


def render_results(entries: dict[str, dict[str, Any]], plots_dir: Path | None = None,
                   command: str = REGENERATE, generated: str = "") -> str:
    """The RESULTS.md text. plots_dir: where to copy the plots (docs/results); None: no
    plots section (tests)."""
    L: list[str] = ["# Results: hardware-in-the-loop flights against the paper", ""]
    L += ["Every figure here comes from the real `flight-server` flying the `plant-emulator` "
          "through the real UDP path in real time (emulator jitter, delays and noise on, "
          "scenario files in `configs/scenarios/`), errors from the emulator's ground truth "
          "against the reference over the maneuver segments (docs/architecture.md, Flight "
          "metrics), "
          "mean over the repeats.", "",
          f"Regenerate (resumable; `--force` flies again): `{command}`; `hil results` "
          "rewrites this file from the sweep directory without flying.", ""]
    if generated:
        L += [generated, ""]
    # ---- targets
    L += ["## The paper's flight results and ours", ""]
    rows = []
    for t in PAPER_TARGETS:
        ours, ver, why = verdict(t, entries.get(t.exp_id))
        base_id = t.exp_id.rsplit("_", 1)[0] + "_baseline"
        base = _f(_metric(entries, base_id, t.metric))
        e = entries.get(base_id)
        if e is not None and e["metrics"] is not None:
            ok, n = successes(e["metrics"])
            if ok < n:
                base += f" ({ok}/{n} ok)"
        rows.append([t.label, t.metric, f"{t.op} {t.paper:g} {t.unit}", ours, base, ver, why])
    L += _table(["experiment", "metric", "paper", "ours (NN)", "baseline", "verdict",
                 "cause"], rows)
    L += ["", "Baseline: the model-based geometric controller (the fallback) flying the same "
          "reference, for comparison.", ""]
    if plots_dir is not None and (plots_dir / FINDINGS).exists():
        L += [f"What limits the misses, measured apart from this sweep (lockstep flights, "
              f"with the commands that give them): [results/{FINDINGS}](results/{FINDINGS}).",
              ""]
    # ---- rate
    L += ["## Feedback rate (saccade)", "",
          "Paper: little change above 200 Hz (RMS position error within 119%, all flights "
          "successful), a marked loss at 50 Hz (+472% error, success rate down 60%).", ""]
    ctrls = sorted({k.rsplit("_", 1)[1] for k in entries if k.startswith("rate_")},
                   key=lambda c: c != "nn")
    for c in ctrls or ["nn"]:
        L += _rate_table(entries, c, "rate")
    L += _delay_rate_section(entries)
    # ---- hidden
    L += ["## Hidden layer size (saccade)", "",
          "Paper: flies stably with as few as 8 neurons (+126% RMS position error).", ""]
    rows = [[f"{n}", _f(_metric(entries, f"hidden_{n}", "rms_position_cm")),
             _succ(entries, f"hidden_{n}")] for n in HIDDEN]
    L += _table(["neurons", "RMS position (cm)", "success"], rows)
    s8 = _succ(entries, "hidden_8")
    if "/" in s8 and not s8.startswith("not"):
        ok8, n8 = s8.split("/")
        L += ["", f"8 neurons: {ok8} of {n8} saccades flown successfully"
              + (" (the paper's claim holds)." if ok8 == n8 else
                 " (the paper's claim is missed).")]
    else:
        L += ["", f"8 neurons: {s8}."]
    L += [""]
    # ---- robustness
    L += ["## Robustness (repeated saccade)", ""]
    rows = []
    for sc in ROBUST_SCENARIOS:
        for c in ("nn", "baseline"):
            eid = f"robust_{sc}_{c}"
            if eid in entries or c == "nn":
                rows.append([sc, c, _f(_metric(entries, eid, "rms_position_cm")),
                             _f(_metric(entries, eid, "max_angular_speed_dps"), 0),
                             _succ(entries, eid)])
    L += _table(["scenario", "controller", "RMS position (cm)", "max body rate (deg/s)",
                 "success"], rows)
    L += [""]
    # ---- library
    L += ["## Trajectory library, nominal: NN and baseline", ""]
    keys = ("rms_lateral_cm", "rms_altitude_cm", "rms_position_cm", "max_speed_cms",
            "mean_speed_cms", "max_accel_ms2", "max_body_angle_deg", "max_angular_speed_dps",
            "tick_late_p99_us", "dac_missed")
    rows = []
    for traj in LIBRARY:
        for c in ("nn", "baseline"):
            eid = f"lib_{traj}_{c}"
            rows.append([traj, c, _succ(entries, eid)]
                        + [_f(_metric(entries, eid, k), 0 if k.startswith(("max_a", "tick",
                                                                            "dac")) else 2)
                           for k in keys])
    L += _table(["trajectory", "controller", "success", "lateral (cm)", "altitude (cm)",
                 "position (cm)", "max speed (cm/s)", "mean speed (cm/s)", "max accel (m/s²)",
                 "max body angle (deg)", "max body rate (deg/s)", "tick late p99 (us)",
                 "DAC missed"], rows)
    L += [""]
    L += wing_section(entries)
    # ---- provenance
    L += ["## When and with which code each experiment was flown", ""]
    rows = []
    for eid in sorted(entries):
        m = entries[eid]["metrics"]
        if m is None:
            continue
        when = m.get("flown_at")
        f = Path(entries[eid]["dir"]) / "metrics.json"
        if when is None and not entries[eid].get("archived") and f.exists():
            stamp = datetime.fromtimestamp(f.stat().st_mtime).isoformat(timespec="minutes")
            when = f"{stamp} (file time)"
        rows.append([eid, str(when or "-"), str(m.get("commit", "-"))])
    L += _table(["experiment", "flown at", "commit"], rows)
    L += ["", "Flights from before the sweep recorded both are dated by their metrics file "
          "(commit \"-\").", ""]
    L += heldout_section(entries, plots_dir)
    # ---- plots
    if plots_dir is not None:
        L += ["## Plots", "",
              "Desired (dashed) against flown (repeats in lighter shades), maneuver segment "
              "shaded; the flown path in the trajectory's plane.", ""]
        order = [f"lib_{t}_{c}" for t in LIBRARY for c in ("nn", "baseline")] + \
                [f"robust_{sc}_{c}" for sc in ROBUST_SCENARIOS for c in ("nn", "baseline")]
        for eid in order:
            e = entries.get(eid)
            if e is None or e["metrics"] is None:
                continue
            names = _copy_plots(e, eid, plots_dir)
            if names:
                L += [f"### {eid}", ""]
                L += [f"![{eid} {n}]({plots_dir.name}/{n})" for n in names]
                L += [""]
    return "\n".join(L).rstrip() + "\n"


def wing_section(entries: dict[str, dict[str, Any]]) -> list[str]:
    """The library on the wing-resolved plant (the sweep's wing group) beside nominal's NN."""
    wing = [t for t in WING_LIBRARY if f"wing_{t}_nn" in entries]
    if not wing:
        return []
    L = ["## Trajectory library, wing-resolved plant: the shipped NN, no retraining", "",
         f"`hil sweep --only wing`: the `{WING_SCENARIO}` scenario (the second, independently "
         "formulated plant: DAC waveform, stroke dynamics, blade elements through every "
         "wingbeat; docs/emulator.md), the shipped policies and the server's f2v maps as "
         f"configured, {WING_REPEATS} flights each on held-out emulator seeds (the group's "
         "own count, whatever `--repeats` says) of the scenario's rig as written, whose body is "
         "nominal's rig as written (a training rig of the policies, never flown on this "
         "plant); beside it the same NN on the averaged plant (`lib_*_nn` above). On held-out "
         "rigs of the family the wing plant is harder: docs/results/wing_calibrated.md.", ""]
    keys = ("rms_lateral_cm", "rms_altitude_cm", "rms_position_cm", "max_body_angle_deg",
            "tick_late_p99_us", "dac_missed")
    rows = []
    for traj in wing:
        eid = f"wing_{traj}_nn"
        rows.append([traj, _succ(entries, eid)]
                    + [_f(_metric(entries, eid, k), 0 if k.startswith(("tick", "dac")) else 2)
                       for k in keys]
                    + [_succ(entries, f"lib_{traj}_nn") if traj in LIBRARY else "–",
                       _f(_metric(entries, f"lib_{traj}_nn", "rms_position_cm"))])
    L += _table(["trajectory", "success", "lateral (cm)", "altitude (cm)", "position (cm)",
                 "max body angle (deg)", "tick late p99 (us)", "DAC missed",
                 "averaged plant: success", "averaged plant: position (cm)"], rows)
    return [*L, ""]


HELDOUT_LOCKSTEP = "heldout.md"
"""`rtmpc heldout --docs` writes it into docs/results/: the lockstep breadth of the held-out
evaluation, embedded in RESULTS.md's section "Rigs it was not tuned on"."""


def _refused(r: dict[str, Any]) -> bool:
    """A run the server never flew: it refused `fly` (the robot not at the start)."""
    return str(r.get("error") or "").startswith("fly refused")


def _clean_runs(m: dict[str, Any]) -> tuple[int, int]:
    """Runs completed by the controller itself (no handover to the fallback), of the runs
    the server flew (a refused `fly` is no flight of the controller)."""
    runs = [r for r in m.get("runs", []) if not _refused(r)]
    return (sum(1 for r in runs if r.get("success") and not r.get("fallback_engaged")),
            len(runs))


def _heldout_failures(entries: dict[str, dict[str, Any]], held: list[str]) -> list[str]:
    """One line per held-out flight the controller did not complete itself: its rig, how
    tracking ended and after how long (the run folder's diagnostics.json), so a missed
    20/20 names its flights; the causes measured are in findings.md."""
    lines: list[str] = []
    for eid in held:
        m = entries[eid]["metrics"]
        folder = entries[eid].get("dir")
        for k, r in enumerate((m or {}).get("runs", []), start=1):
            if _refused(r) or (r.get("success") and not r.get("fallback_engaged")):
                continue
            what = f"{eid} run {k}"
            diag: dict[str, Any] = {}
            path = None if folder is None else Path(folder) / f"run{k}" / "diagnostics.json"
            if path is not None and path.exists():
                try:
                    diag = json.loads(path.read_text())
                except ValueError:
                    diag = {}
            if diag.get("rig_seed") is not None:
                what += f" (rig {diag['rig_seed']}, emulator seed {diag.get('seed')})"
            end = diag.get("tracking_exit")
            how = (f"tracking ended in {end} after {diag['tracking_s']:.2f} s"
                   if end and diag.get("tracking_s") is not None
                   else "not completed by the controller")
            lines.append(f"- {what}: {how}")
    if lines:
        lines = ["", "Flights not completed by the controller (causes: "
                 f"[results/{FINDINGS}](results/{FINDINGS})):", "", *lines]
    return lines


def heldout_section(entries: dict[str, dict[str, Any]], plots_dir: Path | None) -> list[str]:
    """RESULTS.md's "Rigs it was not tuned on": the sweep's held-out group through the real
    processes, then the lockstep breadth from docs/results/heldout.md when it exists."""
    held = sorted(k for k in entries if k.startswith("heldout_"))
    lock = None if plots_dir is None else plots_dir / HELDOUT_LOCKSTEP
    if not held and (lock is None or not lock.exists()):
        return []
    L = ["## Rigs it was not tuned on", "",
         "Every flight below flies a rig no training step saw: one draw per flight of the "
         "scenario's rig family (`[rig]` in configs/scenarios/nominal.toml), with rig seeds and "
         "emulator seeds held out from training, DAgger, selection and monitor calibration "
         "(hil/seeds.py). A success is a flight the controller completed and landed upright "
         "itself: a handover to the fallback counts as a failure.", ""]
    if held:
        rows = []
        for eid in held:
            m = entries[eid]["metrics"]
            if m is None:
                rows.append([eid, "not flown", "–", "–", "–"])
                continue
            ok, n = _clean_runs(m)
            refused = sum(1 for r in m.get("runs", []) if _refused(r))
            rms = [r["rms_position_cm"] for r in m.get("runs", [])
                   if r.get("success") and not r.get("fallback_engaged")
                   and r.get("rms_position_cm") is not None]
            rows.append([eid, f"{ok}/{n}", _f(sum(rms) / len(rms) if rms else None),
                         _f(max(rms) if rms else None), str(refused)])
        L += ["Through the real processes (`hil sweep --only heldout`), one held-out rig per "
              "repeat:", ""]
        L += _table(["experiment", "success", "RMS position mean (cm)", "worst (cm)",
                     "not flown"], rows)
        L += _heldout_failures(entries, held)
        if any(r[-1] not in ("0", "–") for r in rows):
            L += ["", "Not flown: the server refused `fly` for a robot more than 3 cm from the "
                  "trajectory's start (the flights' diagnostics.json give its reason). No "
                  "controller flies those rigs.", ""]
        else:
            L += [""]
    if lock is not None and lock.exists():
        body = lock.read_text().splitlines()
        body = [ln for ln in body if not ln.startswith("# ")]
        while body and not body[0].strip():
            body.pop(0)
        L += ["In lockstep, every experiment, the expert beside "
              f"([results/{HELDOUT_LOCKSTEP}](results/{HELDOUT_LOCKSTEP})):", ""]
        L += [("#" + ln) if ln.startswith("## ") else ln.replace("](heldout_", "](results/heldout_")
              for ln in body]
        L += [""]
    return L


def load_archive(archive: Path) -> dict[str, dict[str, Any]]:
    """The metrics of earlier sweeps kept in docs (id -> entry, marked archived)."""
    if not archive.is_dir():
        return {}
    return {f.stem: {"metrics": json.loads(f.read_text()), "skipped": None,
                     "dir": archive, "archived": True} for f in sorted(archive.glob("*.json"))}


def generated_note() -> str:
    """The line of RESULTS.md that says when and where it was generated (now, this host)."""
    return f"Generated {datetime.now().isoformat(timespec='minutes')} on this machine."


def write_results(sweep_dir: Path, docs_dir: Path, command: str = REGENERATE,
                  generated: str = "") -> Path:
    """Write docs_dir/RESULTS.md (plots into docs_dir/results/). Returns its path.

    Every flown experiment's metrics.json is also kept in docs_dir/results/metrics/ID.json, so
    a sweep of some experiments (`--only`) regenerates RESULTS.md with the others' figures as
    they were last flown (named in the text), instead of dropping them."""
    archive = docs_dir / "results" / "metrics"
    fresh = load_sweep(sweep_dir)
    archived = {k: v for k, v in load_archive(archive).items() if k not in fresh}
    for eid, e in fresh.items():
        if e["metrics"] is not None:
            archive.mkdir(parents=True, exist_ok=True)
            (archive / f"{eid}.json").write_text(json.dumps(e["metrics"], indent=1) + "\n")
    entries = {**archived, **fresh}
    if archived:
        note = ("Not flown by the last sweep, figures as last flown (kept in "
                f"`{archive.relative_to(docs_dir)}/`): " + ", ".join(sorted(archived)) + ".")
        generated = f"{generated}\n\n{note}" if generated else note
    text = render_results(entries, docs_dir / "results", command, generated)
    path = docs_dir / "RESULTS.md"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path
