"""The library on the wing-resolved plant with the shipped policies, the server's f2v maps as
configured and as a force balance measures them on that robot (`hil balance`).

    .venv/bin/python bench/wing_calibrated.py [--seeds 5] [--rigs 5] [--docs]

A lab calibrates each module on a force balance before it flies a new robot (the paper's
f2v maps were measured so); the wing-resolved plant's lift curve differs from the configured
maps (docs/results/wing_balance.png). `configs/actuators_wing_resolved.toml` is that
calibration (`hil balance --scenario wing_resolved --out configs/actuators_wing_resolved.toml`).
No policy is retrained. Lockstep (hil.evaluate.fly, tube monitor on): both calibrations on the
same held-out emulator seeds, on the wing-resolved rig as written (the robot the balance
measured; the policies never flew the wing-resolved plant in training). Through the real
processes: `hil sweep --only wing` (docs/RESULTS.md). Flights already in --out are not flown
again. With --docs: docs/results/wing_calibrated.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hil.evaluate import fly  # noqa: E402
from hil.runconfig import write_run_config  # noqa: E402
from hil.seeds import HELDOUT_SEEDS, check_heldout  # noqa: E402
from protocol import REPO, load_policy, load_reference  # noqa: E402

TRAJECTORIES = ("hover", "saccade", "repeated_saccade", "plus_shape", "x_shape", "circle",
                "figure8", "flip", "flips_10")
"""The library trajectories that have a shipped policy (sysid is the baseline's)."""
FIRST_SEED = 150_000
"""First held-out emulator seed of these flights."""
CALIBRATION = REPO / "configs" / "actuators_wing_resolved.toml"
SCENARIO = "wing_resolved"
DOC = REPO / "docs" / "results" / "wing_calibrated.md"
MAPS = {"configured": None, "balance": CALIBRATION}


def lockstep(seeds: int, out: Path) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """{maps: {trajectory: [metrics per seed]}} in lockstep, resumable."""
    res: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for label, act in MAPS.items():
        cfg = write_run_config(out / f"config-{label}", actuators=act).config
        res[label] = {}
        for name in TRAJECTORIES:
            ref = load_reference(REPO / "references" / f"{name}.npz")
            pol = load_policy(REPO / "policies" / f"{name}.npz")
            rows = []
            for k in range(seeds):
                seed = FIRST_SEED + k
                assert seed in HELDOUT_SEEDS
                path = out / "lockstep" / f"{label}-{name}-{seed}.json"
                if path.exists():
                    rows.append(json.loads(path.read_text()))
                    continue
                m = fly(ref, policy=pol, scenario=SCENARIO, seed=seed, config=cfg).metrics
                keep = {k2: m.get(k2) for k2 in ("success", "fallback_engaged",
                                                 "rms_position_cm", "tube_exits", "crash")}
                keep["crash"] = None if keep["crash"] is None else str(keep["crash"])
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(keep) + "\n")
                print(f"lockstep {label:10s} {name:16s} seed {seed}: success "
                      f"{keep['success']}, rms {keep['rms_position_cm']}", flush=True)
                rows.append(keep)
            res[label][name] = rows
    return res


HELDOUT_FIRST_RIG = 1440
"""First held-out rig of the held-out-rig flights (members of wing_resolved's rig family)."""


def heldout_rigs(rigs: int, out: Path) -> dict[str, list[dict[str, Any]]]:
    """{trajectory: [metrics per rig]}: the configured maps on held-out rigs
    HELDOUT_FIRST_RIG.., rig k with emulator seed FIRST_SEED + 500 + k, resumable."""
    cfg = write_run_config(out / "config-configured").config
    res: dict[str, list[dict[str, Any]]] = {}
    for name in TRAJECTORIES:
        ref = load_reference(REPO / "references" / f"{name}.npz")
        pol = load_policy(REPO / "policies" / f"{name}.npz")
        rows = []
        for k in range(rigs):
            rig, seed = HELDOUT_FIRST_RIG + k, FIRST_SEED + 500 + k
            check_heldout(rig, seed)
            path = out / "heldout" / f"{name}-r{rig}-s{seed}.json"
            if not path.exists():
                m = fly(ref, policy=pol, scenario=SCENARIO, seed=seed, rig_seed=rig,
                        config=cfg).metrics
                keep = {k2: m.get(k2) for k2 in ("success", "fallback_engaged",
                                                 "rms_position_cm", "tube_exits")}
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(keep) + "\n")
                print(f"held-out rig {rig} {name:16s} seed {seed}: success "
                      f"{keep['success']}, rms {keep['rms_position_cm']}", flush=True)
            rows.append(json.loads(path.read_text()))
        res[name] = rows
    return res


def _ok(m: dict[str, Any]) -> bool:
    return bool(m.get("success")) and not m.get("fallback_engaged")


def _rms(rows: list[dict[str, Any]]) -> str:
    v = [float(r["rms_position_cm"]) for r in rows if _ok(r) and r.get("rms_position_cm")]
    return f"{np.median(v):.2f}" if v else "-"


def render(lock: dict[str, Any], n: int, held: dict[str, Any], n_rigs: int) -> str:
    lines = ["# The library on the wing-resolved plant, with the force balance's calibration",
             "",
             "The shipped policies, no retraining. The server's f2v maps as configured "
             "(configs/actuators.toml) and as the force balance measures the wing-resolved "
             "robot (configs/actuators_wing_resolved.toml, `hil balance --scenario "
             "wing_resolved --out configs/actuators_wing_resolved.toml`; the curves: "
             "[wing_balance.png](wing_balance.png)). Held-out emulator seeds from "
             f"{FIRST_SEED}. A success is a flight the policy completed and landed itself "
             "(no fallback); RMS position over the tracking segment, the median of the "
             "successes.", ""]
    if lock:
        lines += [f"## Lockstep, {n} seeds each",
                  "",
                  f"    .venv/bin/python bench/wing_calibrated.py --seeds {n} --docs", "",
                  "| trajectory | configured maps: success | RMS (cm) | balance's maps: "
                  "success | RMS (cm) |", "|---|---|---|---|---|"]
        for name in TRAJECTORIES:
            a, b = lock["configured"][name], lock["balance"][name]
            lines.append(f"| {name} | {sum(map(_ok, a))}/{len(a)} | {_rms(a)} | "
                         f"{sum(map(_ok, b))}/{len(b)} | {_rms(b)} |")
        lines.append("")
    if held:
        last = HELDOUT_FIRST_RIG + n_rigs - 1
        lines += [f"## Held-out rigs {HELDOUT_FIRST_RIG}-{last}, configured maps",
                  "",
                  f"    .venv/bin/python bench/wing_calibrated.py --seeds {n} --rigs {n_rigs} "
                  "--docs", "",
                  "The lockstep table above and the real-process sweep (docs/RESULTS.md) fly "
                  "the wing-resolved rig as written, whose body (mass, inertia, calibration "
                  "errors) is that of nominal's rig as written, a training rig. Here members of "
                  "the scenario's rig family that nothing has flown, one held-out emulator seed "
                  "each, the maps as configured (a balance would calibrate each robot anew).",
                  "", "| trajectory | success | RMS (cm) |", "|---|---|---|"]
        for name in TRAJECTORIES:
            rows = held[name]
            lines.append(f"| {name} | {sum(map(_ok, rows))}/{len(rows)} | {_rms(rows)} |")
        lines.append("")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench_wing_calibrated")
    ap.add_argument("--rigs", type=int, default=0,
                    help="also fly held-out rigs from HELDOUT_FIRST_RIG, configured maps")
    ap.add_argument("--docs", action="store_true")
    ns = ap.parse_args()
    ns.out.mkdir(parents=True, exist_ok=True)
    lock = lockstep(ns.seeds, ns.out)
    held = heldout_rigs(ns.rigs, ns.out) if ns.rigs > 0 else {}
    if ns.docs:
        DOC.write_text(render(lock, ns.seeds, held, ns.rigs))
        print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
