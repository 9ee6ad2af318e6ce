"""The tube monitor's hand-over rule over the whole library: what a longer dwell for shallow
excursions costs and what it buys.

The monitor hands a flight to the fallback when the state has stayed outside the policy's
tube for [tube] exit_after_s (configs/controller.toml); an excursion that stays within
shallow_depth half-widths may last shallow_exit_after_s instead (TubeConfig.exit_due). This
bench judges rules "DEPTH:SECONDS" (shallow_depth, shallow_exit_after_s; "1:0" is the single
dwell) on lockstep flights of every held-out experiment's policy (rtmpc.evaluation.heldout.
LIBRARY_EXPERIMENTS) on training rigs (hil.seeds: never held-out ones), each meeting one
perturbation at a phase of its trajectory: a tether snag (the emulator's 1.39 mN for 85 ms)
or an impulse (tests/support/faultcases.IMPULSE times --gains), `--step` s apart.

1. Every flight flies with the monitor watching but never handing over: whether the policy
   completes it by itself (a hand-over there costs a flight that would have been flown) and
   its distance to the tube at every tick, from which each rule's hand-over is replayed
   (flight_server.control.monitor.exit_ticks).
2. Every flight that a rule hands over flies again with that rule live: whether the
   fallback then lands the robot upright and at rest (a later hand-over can cost the
   robot).

    .venv/bin/python bench/monitor_dwell.py --rules 1.5:0.1 1.5:0.15 [--rigs 4 5]
        [--step 0.5] [--gains 1.5 3] [--only EXPERIMENT ...] [--workers 2]
        [--out runs/monitor_dwell.json] [--docs docs/results/monitor_dwell.md]
    .venv/bin/python bench/monitor_dwell.py --summarise runs/monitor_dwell.json --docs MD

Printed per experiment and rule: flights; hand-overs of flights the policy completes by
itself (needless); hand-overs of flights it does not (needed); flights it does not complete
that the rule never hands over (missed); hand-overs after which the fallback did not land
upright (lost).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from flight_server.control import TubeConfig  # noqa: E402
from flight_server.control.monitor import exit_ticks  # noqa: E402
from flight_server.core.build import build_core  # noqa: E402
from hil.evaluate import FLY_AT, fly  # noqa: E402
from hil.lockstep import DEFAULT_CONFIG  # noqa: E402
from hil.metrics import UPRIGHT_DEG  # noqa: E402
from hil.seeds import check_training  # noqa: E402
from plant_emulator import write_derived  # noqa: E402
from protocol import load_policy, load_reference  # noqa: E402
from robot_model import body_z  # noqa: E402
from rtmpc.evaluation.heldout import LIBRARY_EXPERIMENTS  # noqa: E402

SEED_BASE = 5000
"""Emulator seed of training rig r: SEED_BASE + r (hil.seeds.TRAINING_SEEDS)."""
TICK = 1e-3
"""s between the monitor's checks in lockstep (the 1 kHz tick)."""
SNAG_PULL, SNAG_S = 1.39e-3, 0.085
"""N, s: the snag that handed a repeated saccade over (docs/results/findings.md)."""
IMPULSE_S, IMPULSE_F, IMPULSE_T = 0.04, 0.004, 2.0e-5
"""s, N (world x), N m (body x): tests/support/faultcases.IMPULSE."""
WATCH = "watch"


def parse_rule(text: str) -> tuple[float, float]:
    """"DEPTH:SECONDS" -> (shallow_depth, shallow_exit_after_s)."""
    try:
        d, s = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"rule {text!r}: DEPTH:SECONDS, e.g. 1.5:0.1") from None
    if not (d >= 1.0 and s >= 0.0):
        raise argparse.ArgumentTypeError(f"rule {text!r}: DEPTH >= 1, SECONDS >= 0")
    return d, s


def rule_name(rule: tuple[float, float]) -> str:
    return f"{rule[0]:g}:{rule[1]:g}"


def tube_for(base: TubeConfig, rule: tuple[float, float] | str) -> TubeConfig:
    """The monitor of one flight: `rule` live, or WATCH (never hands over)."""
    if isinstance(rule, str):
        return replace(base, exit_after_s=1e3, shallow_exit_after_s=0.0)
    return replace(base, shallow_depth=rule[0], shallow_exit_after_s=rule[1])


def faults_of(kind: str, at: float) -> list[dict[str, Any]]:
    """The one perturbation of a flight at `at` s of lockstep time: "snag" or "impulseG"."""
    if kind == "snag":
        return [{"kind": "tether_snag", "at": at, "duration": SNAG_S, "pull": SNAG_PULL}]
    g = float(kind.removeprefix("impulse"))
    return [{"kind": "impulse", "at": at, "duration": IMPULSE_S,
             "force": [g * IMPULSE_F, 0.0, 0.0], "torque": [g * IMPULSE_T, 0.0, 0.0]}]


def one(job: dict[str, Any]) -> dict[str, Any]:
    """Fly one (experiment, rig, perturbation, rule) in lockstep; its record."""
    ref = load_reference(REPO / "references" / f"{job['trajectory']}.npz")
    art = load_policy(REPO / "policies" / f"{job['trajectory']}.npz")
    core = build_core(DEFAULT_CONFIG)
    rule = job["rule"] if job["rule"] == WATCH else tuple(job["rule"])
    core.ctrl_cfg = replace(core.ctrl_cfg, tube=tube_for(core.ctrl_cfg.tube, rule))
    with tempfile.TemporaryDirectory() as d:
        scen = str(write_derived(Path(d) / "perturbed.toml", job["scenario"], "monitor_dwell",
                                 "one scheduled perturbation", {"tether": {"snag_rate": 0.0}},
                                 faults_of(job["kind"], job["at"])))
        f = fly(ref, policy=art, scenario=scen, seed=job["seed"], rig_seed=job["rig"],
                core=core)
    m = f.metrics
    x = f.result.x[-1]
    upright = math.degrees(math.acos(max(-1.0, min(1.0, float(body_z(x[6:10])[2]))))) \
        < UPRIGHT_DEG
    crash = f.result.plant.crash   # the plant's own (metrics name a flight without a maneuver)
    rec = {k: job[k] for k in ("experiment", "rig", "kind", "at")}
    rec.update(rule=job["rule"], completed=bool(m["success"]),
               crash=None if crash is None else str(crash),
               safe=bool(crash is None and upright and float(x[2]) < 0.01),
               exits=int(m["tube_exits"]))
    if job["rule"] == WATCH:
        worst = np.array([1.0 - r["tube_margin"] for r in f.result.rows
                          if r.get("tube_margin") is not None], dtype=float)
        rec["excursions"] = excursions(worst)
    return rec


def excursions(worst: np.ndarray) -> list[tuple[int, list[float]]]:
    """The runs of ticks outside the tube (worst > 1, or NaN) of a flight's largest
    normalised distances (N,): (first tick, the distances of the run)."""
    out = ~(worst <= 1.0)
    edges = np.flatnonzero(np.diff(np.concatenate(([0], out.astype(int), [0]))))
    return [(int(i), np.round(worst[i:j], 4).tolist())
            for i, j in zip(edges[::2], edges[1::2], strict=True)]


def reuse_watched(path: Path, jobs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The watched records of `jobs` from a run recorded with --out (SystemExit unless it
    holds exactly those flights)."""
    try:
        old = json.loads(path.read_text())["watched"]
    except (OSError, ValueError, KeyError) as e:
        raise SystemExit(f"monitor_dwell: {path}: not a run recorded with --out ({e})") from None
    key = ("experiment", "rig", "kind", "at")
    by = {tuple(r[k] for k in key): r for r in old}
    try:
        return [by[tuple(j[k] for k in key)] for j in jobs]
    except KeyError as e:
        raise SystemExit(f"monitor_dwell: {path} has no watched flight {e}: fly it with the "
                         "same --rigs, --step, --gains and --only") from None


def replay(rec: dict[str, Any], base: TubeConfig, rule: tuple[float, float]) -> int | None:
    """The tick at which `rule` first hands the watched flight `rec` over (None: never)."""
    cfg = tube_for(base, rule)
    for i0, run in rec["excursions"]:
        ticks = exit_ticks(run, TICK, cfg)
        if ticks:
            return int(i0) + ticks[0]
    return None


def table(watched: list[dict[str, Any]], live: list[dict[str, Any]],
          rules: list[tuple[float, float]], base: TubeConfig) -> str:
    """The markdown table: per experiment and rule, needless / needed / missed / lost."""
    names = [rule_name(r) for r in rules]
    lines = ["| experiment | flights | not completed by the policy | "
             + " | ".join(f"{n}: needless / needed / missed / lost" for n in names) + " |",
             "|---|---|---|" + "---|" * len(names)]
    safe = {(r["experiment"], r["rig"], r["kind"], r["at"], rule_name(tuple(r["rule"]))):
            r["safe"] for r in live}
    totals = np.zeros((len(rules), 4), dtype=int)
    for exp in dict.fromkeys(r["experiment"] for r in watched):
        rs = [r for r in watched if r["experiment"] == exp]
        cells = []
        for k, rule in enumerate(rules):
            c = np.zeros(4, dtype=int)
            for r in rs:
                hand = replay(r, base, rule) is not None
                c += (hand and r["completed"], hand and not r["completed"],
                      not hand and not r["completed"],
                      hand and not safe.get((exp, r["rig"], r["kind"], r["at"],
                                             rule_name(rule)), True))
            totals[k] += c
            cells.append(" / ".join(map(str, c)))
        lines.append(f"| {exp} | {len(rs)} | {sum(not r['completed'] for r in rs)} | "
                     + " | ".join(cells) + " |")
    lines.append(f"| all | {len(watched)} | {sum(not r['completed'] for r in watched)} | "
                 + " | ".join(" / ".join(map(str, t)) for t in totals) + " |")
    return "\n".join(lines)


def write_docs(path: Path, cmd: str, text: str, grid: dict[str, Any]) -> None:
    """The markdown page: how to regenerate, what was flown, the table."""
    head = "# The tube monitor's hand-over rule over the library\n\n"
    whole = re.sub(r" --watched-from \S+", "", cmd)
    head += (f"Regenerate: `.venv/bin/python {whole}` (flies every flight; add "
             "`--watched-from JSON` to reuse the watched flights of an earlier run's --out)\n\n")
    head += (f"Training rigs {', '.join(map(str, grid['rigs']))}; one perturbation per flight "
             f"every {grid['step']:g} s of the trajectory: a tether snag of "
             f"{1e3 * SNAG_PULL:.2f} mN for {1e3 * SNAG_S:.0f} ms, or an impulse of "
             + ", ".join(f"{g:g}" for g in grid["gains"])
             + f" x ({1e3 * IMPULSE_F:g} mN, {1e6 * IMPULSE_T:g} uN m) for "
             f"{1e3 * IMPULSE_S:.0f} ms; random snags off.\n\n")
    head += ("Rules `DEPTH:SECONDS`: an excursion that stays within DEPTH half-widths is "
             "handed over after SECONDS, a deeper one after exit_after_s (`1:0`: every "
             "excursion after exit_after_s). needless: hand-overs of flights the policy "
             "completes with the monitor off; needed: of flights it does not; missed: "
             "flights it does not complete that the rule never hands over; lost: hand-overs "
             "after which the fallback did not land the robot upright.\n\n")
    path.write_text(head + text + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rules", type=parse_rule, nargs="+", default=[(1.5, 0.1)],
                    metavar="DEPTH:SECONDS", help="rules besides the single dwell (1:0)")
    ap.add_argument("--rigs", type=int, nargs="+", default=[4, 5], help="training rigs")
    ap.add_argument("--step", type=float, default=0.5, help="s between phases")
    ap.add_argument("--gains", type=float, nargs="+", default=[1.5, 3.0],
                    help="impulse sizes, times faultcases.IMPULSE")
    ap.add_argument("--only", nargs="+", default=None, metavar="EXPERIMENT")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="JSON of every flight")
    ap.add_argument("--docs", type=Path, default=None, help="markdown summary")
    ap.add_argument("--summarise", type=Path, default=None, metavar="JSON",
                    help="tabulate a run recorded with --out instead of flying")
    ap.add_argument("--watched-from", type=Path, default=None, metavar="JSON",
                    help="take the watched flights from a run recorded with --out with the "
                         "same rigs, step, gains and experiments; fly only the live ones")
    a = ap.parse_args()
    base = build_core(DEFAULT_CONFIG).ctrl_cfg.tube
    cmd = " ".join(["bench/monitor_dwell.py", *sys.argv[1:]])
    if a.summarise is not None:
        try:
            d = json.loads(a.summarise.read_text())
            watched, live = d["watched"], d["live"]
            rules = [tuple(r) for r in d["rules"]]
        except (OSError, ValueError, KeyError) as e:
            raise SystemExit(f"monitor_dwell: {a.summarise}: not a run recorded with --out "
                             f"({e})") from None
        text = table(watched, live, rules, base)
        print(text)
        if a.docs is not None:
            write_docs(a.docs, d["command"], text, d["grid"])
        return
    if a.step <= 0.0 or any(g <= 0.0 for g in a.gains):
        ap.error("--step and --gains must be > 0")
    check_training(a.rigs, [SEED_BASE + r for r in a.rigs])
    exps = [e for e in LIBRARY_EXPERIMENTS if a.only is None or e[0] in a.only]
    if a.only is not None and len(exps) != len(a.only):
        ap.error(f"--only: experiments are {[e[0] for e in LIBRARY_EXPERIMENTS]}")
    rules = [(1.0, 0.0), *a.rules]
    grid = {"rigs": a.rigs, "step": a.step, "gains": a.gains}
    kinds = ["snag", *(f"impulse{g:g}" for g in a.gains)]
    jobs = []
    for exp, traj, scen in exps:
        dur = load_reference(REPO / "references" / f"{traj}.npz").duration
        for rig in a.rigs:
            for kind in kinds:
                for ph in np.arange(a.step / 2.0, dur, a.step):
                    jobs.append({"experiment": exp, "trajectory": traj, "scenario": scen,
                                 "rig": rig, "seed": SEED_BASE + rig, "kind": kind,
                                 "at": round(FLY_AT + float(ph), 4), "rule": WATCH})
    with ProcessPoolExecutor(a.workers) as ex:
        watched = (reuse_watched(a.watched_from, jobs) if a.watched_from is not None
                   else list(tqdm(ex.map(one, jobs), total=len(jobs), unit="flight",
                                  desc="watched")))
        # every hand-over of every rule flown again with that rule live
        live_jobs = [{**job, "rule": list(rule)}
                     for job, rec in zip(jobs, watched, strict=True) for rule in rules
                     if replay(rec, base, rule) is not None]
        live = list(tqdm(ex.map(one, live_jobs), total=len(live_jobs), unit="flight",
                         desc="live"))
    text = table(watched, live, rules, base)
    print(text)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"command": cmd, "grid": grid, "rules": rules,
                                     "watched": watched, "live": live}))
    if a.docs is not None:
        write_docs(a.docs, cmd, text, grid)


if __name__ == "__main__":
    main()
