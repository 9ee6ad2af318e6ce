"""Identification and mocap scoring on held-out rigs: what `rtmpc identify` and `hil score`
recover from server logs alone, against the emulator's truth (read here only, to score).

Identification: on --rigs held-out members of nominal's rig family (hil.seeds), two `sysid`
flights each by the baseline controller (lockstep, the server's flight log written as the
service writes it: hil.recorded), then rtmpc.identify on the two logs with the robot's
weighed mass (a lab weighs its robot; the flight cannot separate mass from thrust). Scoring:
one flight of every library trajectory on a held-out rig (the shipped policy, the baseline
for sysid), `hil score`'s metrics from the log's poses against hil.metrics on the truth.

    .venv/bin/python bench/identify.py [--rigs 10] [--out runs/bench_identify] [--docs]

Flights already in --out are not flown again. With --docs: docs/results/identify.md.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from hil.recorded import fly_recorded
from hil.run import load_library_reference
from hil.score import score_log
from hil.seeds import HELDOUT_SEEDS, check_heldout, heldout_flights
from plant_emulator import load_scenario
from protocol import REPO, load_policy, load_toml
from robot_model import load_actuators, load_robot_params
from rtmpc.identify import fit, load_flight

TARGETS = {"mass": 0.02, "calibration": 0.03, "inertia": 0.10, "cutoff": 0.20,
           "total_delay_ms": 1.0}
LIBRARY = ("hover", "saccade", "repeated_saccade", "x_shape", "plus_shape", "figure8",
           "circle", "flip", "flips_10", "sysid")
SECOND = 500
"""The second sysid flight of held-out rig k flies emulator seed HELDOUT_SEEDS[k + SECOND]."""
DOC = REPO / "docs" / "results" / "identify.md"


def truth_of(rig_seed: int) -> dict[str, Any]:
    """The drawn rig (benchmark only: the identification never sees it)."""
    sc = load_scenario("nominal", rig_seed=rig_seed)
    return {"mass_scale": sc.plant.mass_scale, "inertia_scale": sc.plant.inertia_scale,
            "arm_scale": sc.plant.arm_scale, "cutoff_hz": sc.actuator.cutoff_hz,
            "delay": sc.actuator.delay, "latency": sc.vicon.latency,
            "mapping_error": list(sc.actuator.mapping_error),
            "gain_error": list(sc.amplifier.gain_error)}


def _flight(ref: Any, out: Path, rig: int, seed: int, controller: str = "baseline",
            policy: Any = None) -> dict[str, Any]:
    """Fly (or reuse) one recorded lockstep flight; its truth metrics beside the log."""
    check_heldout(rig, seed)
    log = out / f"{ref.name}_rig{rig}_seed{seed}.mcap"
    meta = log.with_suffix(".json")
    if log.exists() and meta.exists():
        return dict(json.loads(meta.read_text()))
    f = fly_recorded(ref, log, seed=seed, rig_seed=rig, controller=controller, policy=policy)
    m = {k: v for k, v in f.metrics.items() if k != "plant_events"}
    rec = {"log": str(log), "rig": rig, "seed": seed, "truth_metrics": m}
    meta.write_text(json.dumps(rec, indent=2, default=str) + "\n")
    return rec


def identify_rigs(n: int, out: Path, say: Any) -> list[dict[str, Any]]:
    robot = load_robot_params(REPO / "configs" / "robot.toml")
    bank, _ = load_actuators(REPO / "configs" / "actuators.toml")
    ref = load_library_reference("sysid")
    rows: list[dict[str, Any]] = []
    for k, hf in enumerate(heldout_flights(n)):
        seeds = (hf.seed, HELDOUT_SEEDS[k + SECOND])
        recs = [_flight(ref, out, hf.rig_seed, s) for s in seeds]
        truth = truth_of(hf.rig_seed)
        t0 = time.perf_counter()
        r = fit([load_flight(rec["log"]) for rec in recs], robot, bank, {"sysid": ref},
                mass_scale=truth["mass_scale"])
        v = r.values
        cal = np.array([v[f"mapping_error_{i}"] for i in range(1, 5)])
        total_true = 1e3 * (truth["delay"] + truth["latency"])
        rows.append({
            "rig": hf.rig_seed, "seeds": list(seeds), "fit_s": time.perf_counter() - t0,
            "flights_ok": [bool(rec["truth_metrics"]["success"]) for rec in recs],
            "values": v, "ci95": r.ci95, "rms": r.rms, "truth": truth,
            "err": {"calibration": (cal - np.array(truth["mapping_error"])).tolist(),
                    "inertia": v["inertia_scale"] / truth["inertia_scale"] - 1.0,
                    "inertia_over_arm": v["inertia_scale"] * truth["arm_scale"]
                    / truth["inertia_scale"] - 1.0,
                    "cutoff": v["cutoff_hz"] / truth["cutoff_hz"] - 1.0,
                    "total_delay_ms": v["total_delay_ms"] - total_true}})
        e = rows[-1]["err"]
        say(f"rig {hf.rig_seed}: calibration err {np.round(e['calibration'], 3)}, inertia "
            f"{100 * e['inertia']:+.1f} %, cutoff {100 * e['cutoff']:+.0f} %, total delay "
            f"{e['total_delay_ms']:+.2f} ms")
    return rows


def score_library(out: Path, latency: float, say: Any) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for k, name in enumerate(LIBRARY):
        hf = heldout_flights(1, first=100 + k)[0]
        ref = load_library_reference(name)
        pol_path = REPO / "policies" / f"{name}.npz"
        if name != "sysid" and pol_path.exists():
            rec = _flight(ref, out, hf.rig_seed, hf.seed, "nn", load_policy(pol_path))
        else:
            rec = _flight(ref, out, hf.rig_seed, hf.seed, "baseline")
        truth = rec["truth_metrics"]
        try:
            mocap = score_log(rec["log"], ref, latency).metrics
        except ValueError as exc:  # a flight without a maneuver segment (a crash)
            mocap = {"error": str(exc)}
        rows.append({"trajectory": name, "rig": hf.rig_seed, "seed": hf.seed,
                     "truth": truth, "mocap": {k2: v for k2, v in mocap.items()
                                               if k2 != "plant_events"}})
        say(f"{name}: rms position truth {truth.get('rms_position_cm')}, mocap "
            f"{mocap.get('rms_position_cm')}")
    return rows


def effective_delay_error(row: dict[str, Any]) -> float:
    """ms: fitted minus true delay of the whole chain at low frequency, the pure delays plus
    the Butterworth's group delay sqrt(2) / (2 pi cutoff): what the flight pins down."""
    v, t = row["values"], row["truth"]
    fit_ms = v["total_delay_ms"] + 1e3 * math.sqrt(2.0) / (2 * math.pi * v["cutoff_hz"])
    true_ms = 1e3 * (t["delay"] + t["latency"]
                     + math.sqrt(2.0) / (2 * math.pi * t["cutoff_hz"]))
    return fit_ms - true_ms


def _pct(x: float) -> str:
    return f"{100 * x:+.1f} %"


def render(ident: list[dict[str, Any]], scored: list[dict[str, Any]], command: str) -> str:
    cal = np.array([r["err"]["calibration"] for r in ident])
    ine = np.array([r["err"]["inertia"] for r in ident])
    ina = np.array([r["err"]["inertia_over_arm"] for r in ident])
    cut = np.array([r["err"]["cutoff"] for r in ident])
    dly = np.array([r["err"]["total_delay_ms"] for r in ident])
    eff = np.array([effective_delay_error(r) for r in ident])
    mode = np.array([1.0, -1.0, 1.0, -1.0]) / 2.0
    diag = cal @ mode
    rest = cal - diag[:, None] * mode[None, :]
    diag_rms = math.sqrt(float(np.mean(diag ** 2)) / 4.0)  # per module
    rest_rms = math.sqrt(float(np.mean(rest ** 2)))
    eff_rms = math.sqrt(float(np.mean(eff ** 2)))
    dly_rms = math.sqrt(float(np.mean(dly ** 2)))
    ci_cal = float(np.mean([[r["ci95"][f"mapping_error_{i}"] for i in range(1, 5)]
                            for r in ident]))
    lines = [
        "# Identification and mocap scoring on held-out rigs",
        "",
        f"`{command}` (lockstep; {len(ident)} held-out rigs of nominal's family, "
        "two `sysid` flights each by the baseline, rtmpc.identify on their server logs).",
        "The truth is read by the benchmark only, to score. The mass is the robot's weighed "
        "mass (held: the flight cannot separate it from the collective thrust).",
        "",
        f"The baseline flew {sum(sum(r['flights_ok']) for r in ident)} of "
        f"{sum(len(r['flights_ok']) for r in ident)} `sysid` flights to a successful landing.",
        "",
        "## Recovered against true, per rig",
        "",
        "| rig | calibration error fit (true) | inertia fit (true) | cutoff Hz fit (true) "
        "| total delay ms fit (true) |",
        "|---|---|---|---|---|",
    ]
    for r in ident:
        v, t = r["values"], r["truth"]
        fitc = ", ".join(f"{v[f'mapping_error_{i}']:+.3f}" for i in range(1, 5))
        truc = ", ".join(f"{x:+.3f}" for x in t["mapping_error"])
        lines.append(f"| {r['rig']} | {fitc} ({truc}) | {v['inertia_scale']:.3f} "
                     f"({t['inertia_scale']:.3f}) | {v['cutoff_hz']:.0f} ({t['cutoff_hz']:.0f}) "
                     f"| {v['total_delay_ms']:.2f} ({1e3 * (t['delay'] + t['latency']):.2f}) |")
    within = lambda a, lim: int(np.sum(np.abs(a) <= lim))  # noqa: E731
    n = len(ident)
    lines += [
        "",
        "## Against the targets",
        "",
        "| parameter | target | max abs error | RMS error | within target |",
        "|---|---|---|---|---|",
        "| mass | 2 % | held (weighed) | - | not identified (see below) |",
        f"| calibration error (each module) | 0.03 | {np.max(np.abs(cal)):.3f} | "
        f"{math.sqrt(float(np.mean(cal ** 2))):.3f} | {within(cal, 0.03)} of {cal.size} |",
        f"| inertia scale | 10 % | {_pct(float(np.max(np.abs(ine))))} | "
        f"{_pct(math.sqrt(float(np.mean(ine ** 2))))} | {within(ine, 0.10)} of {n} |",
        f"| inertia / arm (what is identifiable) | 10 % | {_pct(float(np.max(np.abs(ina))))} | "
        f"{_pct(math.sqrt(float(np.mean(ina ** 2))))} | {within(ina, 0.10)} of {n} |",
        f"| actuator cutoff | 20 % | {_pct(float(np.max(np.abs(cut))))} | "
        f"{_pct(math.sqrt(float(np.mean(cut ** 2))))} | {within(cut, 0.20)} of {n} |",
        f"| total loop delay | 1 ms | {np.max(np.abs(dly)):.2f} ms | "
        f"{math.sqrt(float(np.mean(dly ** 2))):.2f} ms | {within(dly, 1.0)} of {n} |",
        f"| effective delay (total + filter's sqrt(2) / (2 pi cutoff)) | 1 ms | "
        f"{np.max(np.abs(eff)):.2f} ms | {math.sqrt(float(np.mean(eff ** 2))):.2f} ms | "
        f"{within(eff, 1.0)} of {n} |",
        "",
        "## What falls short, and why",
        "",
        f"- **Calibration error.** Split along the calibration's diagonal mode (+, -, +, -; "
        f"equal lifts along it make no wrench), the error is {diag_rms:.3f} RMS in that mode "
        f"and {rest_rms:.3f} RMS in the three others. The diagonal mode is seen only through "
        "the roll-pitch cross-coupling and the diagonal doublets, against disturbance "
        "torques (the random walks, the tether) that the controller cancels; the instrumental "
        "variables remove their bias on the gains, not their scatter. Its 95 % intervals "
        f"(mean {ci_cal:.3f}) say as much.",
        "- **Actuator cutoff and the delay.** Below the ~8 Hz that the mocap noise leaves "
        "for differentiating, the Butterworth acts as a delay of sqrt(2) / (2 pi cutoff), so "
        "the thrust steps barely see the cutoff (95 % intervals of hundreds of Hz). The "
        f"effective delay (pure delays plus that group delay) is off by {eff_rms:.2f} ms RMS, "
        f"as much as the total ({dly_rms:.2f} ms): the delay's error is not the cutoff's "
        "trade alone, and its cause is not isolated here (the disturbance forces the "
        "controller answers are one candidate, the phase lock's placing of the cycle starts "
        "~0.1 ms late another, smaller one).",
        "- **Inertia** comes out low by a few percent on most rigs: the disturbance torques "
        "left over after the piecewise-linear torque (knots every 1 s) scatter it, and the "
        "arms are taken as configured (the inertia / arm row is the identifiable ratio).",
        "- **Mass** is held at the weighed value: thrust over mass is what moves the robot, "
        "and the only mass-only term (the translational drag) has unknown parts of its own.",
        "",
        "## `hil score` (mocap only) against the truth-based metrics",
        "",
        "One flight per library trajectory on a held-out rig (the shipped policy; the "
        "baseline for sysid). Differences in cm.",
        "",
        "| trajectory | rms position truth | mocap | diff | rms lateral diff | rms altitude diff "
        "| success truth / mocap |",
        "|---|---|---|---|---|---|---|",
    ]
    diffs = []
    for r in scored:
        t, m = r["truth"], r["mocap"]
        if "error" in m or t.get("rms_position_cm") is None \
                or not math.isfinite(float(t["rms_position_cm"])):
            lines.append(f"| {r['trajectory']} | - | - | - | - | - | "
                         f"{t.get('success')} / {m.get('success', '-')} |")
            continue
        d = [abs(float(m[k]) - float(t[k])) for k in
             ("rms_position_cm", "rms_lateral_cm", "rms_altitude_cm")]
        diffs.append(d[0])
        lines.append(f"| {r['trajectory']} | {t['rms_position_cm']:.3f} | "
                     f"{m['rms_position_cm']:.3f} | {d[0]:.3f} | {d[1]:.3f} | {d[2]:.3f} | "
                     f"{t['success']} / {m['success']} |")
    if diffs:
        lines += ["", f"RMS over the trajectories of the rms-position difference: "
                      f"{math.sqrt(float(np.mean(np.square(diffs)))):.3f} cm (target 0.15 cm).",
                  "",
                  "`success`: the truth column is the lockstep evaluation's (hil.evaluate: "
                  "landed after the segment's end), `hil score` applies `hil run`'s "
                  "(hil.collect: the tracking phase itself ended in "
                  "LANDED), so a flight whose tracking ended in RECOVERY after its segment "
                  "(a late tube exit) counts as flown in one and not in the other."]
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rigs", type=int, default=10)
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench_identify")
    ap.add_argument("--docs", action="store_true")
    ap.add_argument("--no-score", action="store_true", help="identification only")
    ap.add_argument("--render", action="store_true",
                    help="only render --out/summary.json again (no flights, no fits)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    command = f".venv/bin/python bench/identify.py --rigs {args.rigs}"
    if args.render:
        saved = json.loads((args.out / "summary.json").read_text())
        text = render(saved["identify"], saved["score"], command)
        print(text)
        if args.docs:
            DOC.write_text(text)
        return 0

    def say(s: str) -> None:
        print(s, flush=True)

    latency = float(load_toml(REPO / "configs" / "estimator.toml")["ukf"]["latency_s"])
    ident = identify_rigs(args.rigs, args.out, say)
    scored = [] if args.no_score else score_library(args.out, latency, say)
    (args.out / "summary.json").write_text(
        json.dumps({"identify": ident, "score": scored}, indent=2, default=str) + "\n")
    text = render(ident, scored, command)
    print(text)
    if args.docs:
        DOC.write_text(text)
        print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
