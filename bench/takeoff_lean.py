"""The lean of the robot on its legs before liftoff, with and without the floor tilt limit.

A robot at hover thrust on the floor is nearly weightless: in the 160 cm/s wind it slides
and the policy brakes the slide by tilting into the wind, which on the legs tilts the body
(flight_server.control.floor_tilt). Past 60 deg it tips over. This bench measures, per flight,
the largest true tilt before the robot first rises 1 cm (the lean), the slide on the floor
until then, and how the flight ended.

Lockstep (the default): one experiment (trajectory, scenario) over rigs of the scenario's
family, once per variant of the limit:

    .venv/bin/python bench/takeoff_lean.py [--trajectory repeated_saccade]
        [--scenario wind_160] [--rigs 16] [--first-rig 0]
        [--variants off 35:0.02 45:0.02 ...] [--out docs/results/takeoff_lean.md]

A variant is `off` or MAX_TILT_DEG:LOOKAHEAD_S[:DELAY_S] (the limit's height stays the
config's, and its delay without DELAY_S).
Training rigs (0-999) with emulator seeds 5000 + rig: the rig family as the offline pipeline
sees it, for choosing the limit. Held-out rigs are judged through the real processes:

    .venv/bin/python bench/takeoff_lean.py --runs DIR [DIR ...]

reads every flight of each `hil run --out DIR` (DIR/runK/truth.mcap, DIR/metrics.json) and
prints the same columns, one row per DIR, so the leans of real-process flights can be
compared with these.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from flight_server.control import FloorTiltConfig  # noqa: E402
from flight_server.core import FlightCore, build_core  # noqa: E402
from hil import DEFAULT_CONFIG  # noqa: E402
from hil.evaluate import fly  # noqa: E402
from hil.seeds import check_training  # noqa: E402
from protocol import load_policy, load_reference  # noqa: E402

LIFT_M = 0.01   # m: the robot has lifted off once its true height passes this


def lean(t: np.ndarray, x: np.ndarray) -> dict[str, float]:
    """Lean (deg, largest tilt), slide (cm, horizontal distance from the start) and time (s,
    host) at the first liftoff, from the truth t (N,) and x (N, 13); the whole flight when
    the robot never lifts."""
    lifted = np.flatnonzero(x[:, 2] > LIFT_M)
    end = int(lifted[0]) if lifted.size else len(t)
    end = max(end, 1)
    qx, qy = x[:end, 7], x[:end, 8]
    tilt = np.degrees(np.arccos(np.clip(1.0 - 2.0 * (qx * qx + qy * qy), -1.0, 1.0)))
    k = min(end, len(t) - 1)
    return {"lean_deg": float(tilt.max()),
            "slide_cm": float(100.0 * math.hypot(x[k, 0] - x[0, 0], x[k, 1] - x[0, 1])),
            "lift_t": float(t[k]) if lifted.size else float("nan")}


def _variant(core: FlightCore, spec: str) -> FlightCore:
    """The core with the floor tilt limit of `spec` ("off" or DEG:LOOKAHEAD_S)."""
    c = core.ctrl_cfg
    if spec == "off":
        ft = None
    else:
        deg, look, *delay = (float(v) for v in spec.split(":"))
        base = c.floor_tilt if c.floor_tilt is not None else FloorTiltConfig()
        ft = dataclasses.replace(base, max_tilt_deg=deg, lookahead_s=look,
                                 delay_s=delay[0] if delay else base.delay_s)
    return core.rebuilt(ctrl=dataclasses.replace(c, floor_tilt=ft))


def lockstep(trajectory: str, scenario: str, rigs: list[int],
             variants: list[str]) -> list[dict[str, Any]]:
    """One row per (variant, rig)."""
    seeds = [5000 + r for r in rigs]
    check_training(rigs, seeds)
    ref = load_reference(REPO / "references" / f"{trajectory}.npz")
    pol = load_policy(REPO / "policies" / f"{trajectory}.npz")
    rows = []
    bar = tqdm(total=len(rigs) * len(variants), unit="flight")
    for spec in variants:
        for rig, seed in zip(rigs, seeds, strict=True):
            core = _variant(build_core(DEFAULT_CONFIG), spec)
            f = fly(ref, policy=pol, scenario=scenario, seed=seed, core=core, rig_seed=rig)
            ft = f.result.core.floor_tilt
            rows.append({"variant": spec, "rig": rig, "seed": seed,
                         **lean(f.result.t, f.result.x),
                         "success": bool(f.metrics["success"]),
                         "rms_cm": float(f.metrics["rms_position_cm"]),
                         "engaged": 0 if ft is None else ft.engaged,
                         "crash": f.metrics.get("crash")})
            bar.update()
    bar.close()
    return rows


def real_runs(dirs: list[Path]) -> list[dict[str, Any]]:
    """One row per run folder (runK, holding truth.mcap) of each `hil run --out DIR` in dirs;
    success and RMS from DIR/metrics.json's runs."""
    from hil.collect import truth_state
    from plant_emulator.truth import read_truth
    rows = []
    for d in dirs:
        summ = d / "metrics.json"
        runs = json.loads(summ.read_text()).get("runs", []) if summ.exists() else []
        found = sorted((p.parent for p in d.glob("run*/truth.mcap")),
                       key=lambda p: int(p.name[3:]) if p.name[3:].isdigit() else 0)
        for run in found:
            t, x = truth_state(read_truth(run / "truth.mcap"))
            k = int(run.name[3:]) - 1 if run.name[3:].isdigit() else -1
            m = runs[k] if 0 <= k < len(runs) else {}
            emu = json.loads((run / "emulator.json").read_text())
            rows.append({"variant": d.name, "rig": (emu.get("rig") or {}).get("rig_seed"),
                         "seed": emu.get("seed"), "run": run.name, **lean(t, x),
                         "success": bool(m.get("success", False)),
                         "rms_cm": m.get("rms_position_cm", float("nan")), "engaged": -1,
                         "crash": m.get("crash")})
    return rows


def _pct(v: list[float], p: float) -> float:
    s = sorted(v)
    return s[min(len(s) - 1, max(0, math.ceil(p / 100.0 * len(s)) - 1))]


def summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for spec in dict.fromkeys(r["variant"] for r in rows):
        rs = [r for r in rows if r["variant"] == spec]
        leans = [r["lean_deg"] for r in rs]
        ok = [r for r in rs if r["success"]]
        out.append({"variant": spec, "flights": len(rs), "success": len(ok),
                    "lean_median": statistics.median(leans), "lean_p90": _pct(leans, 90),
                    "lean_max": max(leans),
                    "slide_median": statistics.median(r["slide_cm"] for r in rs),
                    "rms_ok": statistics.fmean(r["rms_cm"] for r in ok) if ok else None,
                    "engaged": (sum(r["engaged"] for r in rs)
                                if all(r["engaged"] >= 0 for r in rs) else None)})
    return out


def table(rows: list[dict[str, Any]], head: str) -> str:
    lines = [head, "",
             "| variant | success | lean median (deg) | lean p90 | lean max | slide median (cm) "
             "| RMS of the successful (cm) | limited updates |",
             "|---|---|---|---|---|---|---|---|"]
    for s in summary(rows):
        rms = "-" if s["rms_ok"] is None else f"{s['rms_ok']:.2f}"
        eng = "-" if s["engaged"] is None else str(s["engaged"])
        lines.append(f"| {s['variant']} | {s['success']}/{s['flights']} | "
                     f"{s['lean_median']:.1f} | {s['lean_p90']:.1f} | {s['lean_max']:.1f} | "
                     f"{s['slide_median']:.1f} | {rms} | {eng} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectory", default="repeated_saccade")
    ap.add_argument("--scenario", default="wind_160")
    ap.add_argument("--rigs", type=int, default=16)
    ap.add_argument("--first-rig", type=int, default=0)
    ap.add_argument("--variants", nargs="+", default=["off", "35:0.02"])
    ap.add_argument("--runs", nargs="+", type=Path, help="real-process run folders instead")
    ap.add_argument("--out", type=Path, help="write the table (Markdown) here")
    ap.add_argument("--json", action="store_true", help="print every flight as JSON")
    a = ap.parse_args()
    t0 = time.monotonic()
    if a.runs:
        missing = [d for d in a.runs if not d.is_dir()]
        if missing:
            ap.error(f"no such folder: {', '.join(map(str, missing))}")
        rows = real_runs(a.runs)
        if not rows:
            ap.error("no run folder (runK/truth.mcap) under " + ", ".join(map(str, a.runs)))
        parts = []
        for d in a.runs:
            rs = [r for r in rows if r["variant"] == d.name]
            m = json.loads((d / "metrics.json").read_text()) if (d / "metrics.json").exists() \
                else {}
            parts.append(f"{d.name}: {m.get('trajectory', '?')} in {m.get('scenario', '?')}, "
                         f"rigs {rs[0]['rig']}-{rs[-1]['rig']}, emulator seeds "
                         f"{rs[0]['seed']}-{rs[-1]['seed']}")
        head = (f"Real processes (`hil run --controller nn --repeat N --seed S --rig-seed R "
                f"--out DIR`), one row per DIR: {'; '.join(parts)} "
                f"(`bench/takeoff_lean.py --runs {' '.join(str(d) for d in a.runs)}`). Lean: "
                f"the largest true tilt before the robot first rises {100 * LIFT_M:.0f} cm; "
                "slide: the distance it moved on the floor until then.")
    else:
        if a.rigs < 1:
            ap.error("--rigs must be at least 1")
        for v in a.variants:
            if v != "off" and (v.count(":") not in (1, 2)
                               or not all(p.replace(".", "", 1).isdigit()
                                          for p in v.split(":"))):
                ap.error(f"variant {v!r}: give off or MAX_TILT_DEG:LOOKAHEAD_S[:DELAY_S]")
        rigs = list(range(a.first_rig, a.first_rig + a.rigs))
        rows = lockstep(a.trajectory, a.scenario, rigs, a.variants)
        head = (f"Lockstep, {a.trajectory} in {a.scenario}, training rigs {rigs[0]}-{rigs[-1]} "
                f"(emulator seeds 5000 + rig), the shipped policy with its monitor "
                f"(`bench/takeoff_lean.py --trajectory {a.trajectory} --scenario {a.scenario} "
                f"--rigs {a.rigs} --first-rig {a.first_rig} --variants "
                f"{' '.join(a.variants)}`). Lean: the largest true tilt before the robot first "
                f"rises {100 * LIFT_M:.0f} cm; slide: the distance it moved on the floor until "
                "then.")
    if a.json:
        print(json.dumps(rows, indent=1))
    md = table(rows, head)
    print(md)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(md)
        print(f"wrote {a.out}")
    print(f"{time.monotonic() - t0:.0f} s")


if __name__ == "__main__":
    main()
