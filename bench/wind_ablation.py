"""The repeated saccade in the 160 cm/s wind, lockstep: what each part of the wind handling buys.

Variants, each flying the shipped repeated-saccade policy with its tube monitor over the same
seeds of the `wind_160` scenario (and, with --nominal, of `nominal`):
- full: the configuration as shipped (the UKF's external-force estimate, the policy shown it
  as a tilted gravity, the tube's lateral check waiting for the robot's liftoff, the policy's
  horizontal state anchored where the robot lifts off);
- no anchor: the same without the takeoff anchoring (flight_server.anchor);
- tube at once: the tube checked in full from the reference's liftoff;
- no compensation: the force-aware UKF, the policy shown the estimated attitude as it is;
- none: the UKF without the force estimate, no compensation, the tube at once, no anchor (the
  flight stack before these were added).

    .venv/bin/python bench/wind_ablation.py [--seeds 16] [--first-seed 0] [--nominal]
        [--out docs/results/wind_ablation.md]

Prints one row per variant (flights that met the issue's success test, RMS position over the
maneuver segment: mean over the successful flights and over all, tube exits, crashes of the
plant) and writes the same table as Markdown.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tqdm import tqdm

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from flight_server.core import FlightCore, build_core  # noqa: E402
from hil import DEFAULT_CONFIG  # noqa: E402
from hil.evaluate import fly  # noqa: E402
from protocol import load_policy, load_reference  # noqa: E402


def _tube_at_once(core: FlightCore) -> FlightCore:
    c = core.ctrl_cfg
    return core.rebuilt(ctrl=dataclasses.replace(
        c, tube=dataclasses.replace(c.tube, wait_liftoff=False)))


def _no_anchor(core: FlightCore) -> FlightCore:
    return core.rebuilt(ctrl=dataclasses.replace(core.ctrl_cfg, anchor=None))


def _no_comp(core: FlightCore) -> FlightCore:
    return core.rebuilt(ctrl=dataclasses.replace(core.ctrl_cfg, force_compensation=False))


def _none(core: FlightCore) -> FlightCore:
    c = core.ctrl_cfg
    return core.rebuilt(ukf=dataclasses.replace(core.ukf.cfg, force_gain=0.0),
                    ctrl=dataclasses.replace(c, force_compensation=False, anchor=None,
                                             tube=dataclasses.replace(c.tube,
                                                                      wait_liftoff=False)))


VARIANTS: dict[str, Callable[[FlightCore], FlightCore]] = {
    "full": lambda core: core,
    "no anchor": _no_anchor,
    "tube at once": _tube_at_once,
    "no compensation": _no_comp,
    "none": _none,
}


def run(seeds: list[int], scenarios: list[str]) -> list[dict[str, Any]]:
    ref = load_reference(REPO / "references" / "repeated_saccade.npz")
    pol = load_policy(REPO / "policies" / "repeated_saccade.npz")
    rows = []
    bar = tqdm(total=len(VARIANTS) * len(seeds) * len(scenarios), unit="flight")
    for scenario in scenarios:
        for name, change in VARIANTS.items():
            flights = []
            for s in seeds:
                core = change(build_core(DEFAULT_CONFIG))
                flights.append(fly(ref, policy=pol, scenario=scenario, seed=s, core=core).metrics)
                bar.update()
            ok = [m for m in flights if m["success"]]
            rms_all = [m["rms_position_cm"] for m in flights]
            rows.append({
                "scenario": scenario, "variant": name, "flights": len(flights),
                "success": len(ok),
                "rms_ok_cm": statistics.fmean(m["rms_position_cm"] for m in ok) if ok else None,
                "rms_ok_max_cm": max(m["rms_position_cm"] for m in ok) if ok else None,
                "rms_all_cm": (statistics.fmean(rms_all)
                               if all(math.isfinite(r) for r in rms_all) else None),
                "tube_exits": sum(int(m["tube_exits"]) for m in flights),
                "crashes": sum(1 for m in flights
                               if any(e["kind"] == "crash" for e in m["plant_events"])),
            })
    bar.close()
    return rows


def _f(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def table(rows: list[dict[str, Any]], seeds: list[int]) -> str:
    lines = [f"Lockstep, repeated saccade, the shipped policy with its tube monitor, seeds "
             f"{seeds[0]}..{seeds[-1]}; RMS position over the maneuver segment "
             "(`bench/wind_ablation.py`).", "",
             "| scenario | variant | success | RMS of the successful (cm) | worst successful (cm) "
             "| RMS of all (cm) | tube exits | crashes |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scenario']} | {r['variant']} | {r['success']}/{r['flights']} | "
                     f"{_f(r['rms_ok_cm'])} | {_f(r['rms_ok_max_cm'])} | {_f(r['rms_all_cm'])} | "
                     f"{r['tube_exits']} | {r['crashes']} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--nominal", action="store_true", help="also fly the nominal scenario")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "wind_ablation.md")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    a = ap.parse_args()
    if a.seeds < 1:
        ap.error("--seeds must be at least 1")
    seeds = list(range(a.first_seed, a.first_seed + a.seeds))
    t0 = time.monotonic()
    rows = run(seeds, ["wind_160"] + (["nominal"] if a.nominal else []))
    md = table(rows, seeds)
    print(json.dumps(rows, indent=2) if a.json else md)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(md)
    print(f"wrote {a.out} ({time.monotonic() - t0:.0f} s)")


if __name__ == "__main__":
    main()
