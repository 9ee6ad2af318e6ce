"""Library flights on the wing-resolved plant with the shipped policies, and their causes.

    .venv/bin/python bench/wing_library.py [--library-seeds N] [--ablation-seeds M]
        [--only NAME,...] [--out docs/results/wing_plant.md]

Lockstep (hil.evaluate.fly, tube monitor on, no retraining): every library trajectory with its
shipped policy on nominal and wing_resolved, seeds 0..N-1: success, RMS position, the first
tube exit (trajectory time and the violated tube components, the core's event) and the share
of tracking time with a module at its voltage ceiling. Then each trajectory that fails on
wing_resolved is flown, seeds 0..M-1, on ablations of the plant, one physical term removed
each (the `[wing]` knobs; docs/emulator.md, "The wing-resolved plant"):

- inflow_normal = 0: the body's velocity through the stroke plane, as the wings see it;
- inflow_normal = 0.5: half of it, as momentum theory's induced flow would take up near
  hover (the axial inflow through an actuator disk changes by half the axial speed);
- inflow_in_plane = 0: its in-plane components (the advance ratio);
- rate_inflow = 0: the body rate's part of the wings' airspeed (counter-torque and
  rate-induced counter-force);
- fast stroke: resonance 3.3 kHz at damping 0.7 (the same steady stroke per volt, the
  stroke's lag and ring-down gone);
- f2v-shaped lift (also up to or from 1.4 kV only): a factor on stroke_per_volt against
  amplitude that makes the cycle-mean lift of a module equal to the controller's f2v map
  (module 1's) at every amplitude (the lift curve's shape and its ceiling gone);
- f2v-shaped lift with wing_height = 0 (the wings' forces at the centre of mass: no moment of
  their drag), or with inflow_normal = 0;
- all of them at once (inflow_normal = 0);
and, on the plant as is, the baseline controller in the policy's slot.
Prints each row and replaces the section "Library flights with the shipped policies" of
--out (the rest of the file is bench/wing_plant.py's).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from flight_server.core import build_core  # noqa: E402
from hil.evaluate import fly  # noqa: E402
from hil.lockstep import DEFAULT_CONFIG  # noqa: E402
from plant_emulator import load_scenario  # noqa: E402
from plant_emulator.body.blade_element import BladeElementModel  # noqa: E402
from robot_model import load_actuators  # noqa: E402

LIBRARY = ("hover", "saccade", "repeated_saccade", "plus_shape", "x_shape", "circle", "figure8",
           "flip", "flips_10")
SECTION = "## Library flights with the shipped policies"
F = 330.0


def f2v_gain_curve() -> tuple[list[float], list[float]]:
    """(volts, factor on stroke_per_volt) making the wing-resolved cycle-mean lift of a
    module (no gain error, sinusoidal stroke) equal module 1's f2v map, 520-1900 V (held beyond)."""
    sc = load_scenario("wing_resolved")
    assert sc.wing is not None
    bank, _ = load_actuators(ROOT / "configs" / "actuators.toml")
    blades = BladeElementModel(sc.wing.blade, 0.015, 0.015)
    spv = sc.wing.drive.stroke_per_volt
    volts = [520.0, 600.0] + [700.0 + 100.0 * j for j in range(13)]
    factors = []
    for v in volts:
        target = float(bank.forces(np.array([v, 0.0, 0.0, 0.0]))[0])
        lo, hi = 0.0, 3.0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if blades.mean_lift(2.0 * math.pi * F * spv * mid * v, n=240) < target:
                lo = mid
            else:
                hi = mid
        factors.append(round(0.5 * (lo + hi), 4))
    return volts, factors


def ablations(folder: Path) -> dict[str, str]:
    """Scenario files of the ablations (name -> path), written into folder."""
    volts, factors = f2v_gain_curve()
    tables = {
        "inflow_normal=0": "inflow_normal = 0.0",
        "inflow_normal=0.5": "inflow_normal = 0.5",
        "inflow_in_plane=0": "inflow_in_plane = 0.0",
        "rate_inflow=0": "rate_inflow = 0.0",
        "fast stroke": "resonance_hz = 3300.0\ndamping_ratio = 0.7",
        "f2v-shaped lift": f"gain_volts = {volts}\ngain_factor = {factors}",
        "f2v-shaped up to 1.4 kV": f"gain_volts = {volts[:10]}\ngain_factor = {factors[:10]}",
        "f2v-shaped from 1.4 kV": f"gain_volts = {volts[9:]}\ngain_factor = {factors[9:]}",
    }
    f2v = tables["f2v-shaped lift"]
    tables["f2v-shaped + wing_height=0"] = f2v + "\nwing_height = 0.0"
    tables["f2v-shaped + inflow_normal=0"] = f2v + "\ninflow_normal = 0.0"
    tables["all at once"] = "\n".join(tables[k] for k in (
        "inflow_normal=0", "inflow_in_plane=0", "rate_inflow=0", "fast stroke",
        "f2v-shaped lift"))
    out = {}
    for i, (name, body) in enumerate(tables.items()):
        p = folder / f"wing_ablation_{i}.toml"
        p.write_text(f'extends = "wing_resolved"\nname = "wing_ablation_{i}"\n'
                     f'description = "wing_resolved, {name}"\n\n[wing]\n{body}\n')
        out[name] = str(p)
        ABLATION_BODY[str(p)] = body
    return out


class Cache:
    """Flight records by key in a JSON file: a rerun flies only what is missing."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data: dict[str, dict[str, Any]] = (json.loads(path.read_text())
                                                if path.exists() else {})

    def get(self, key: str, make: Any) -> dict[str, Any]:
        if key not in self.data:
            self.data[key] = make()
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text(json.dumps(self.data, indent=1))
        return self.data[key]


CACHE = Cache(ROOT / "runs" / "wing_library.json")
ABLATION_BODY: dict[str, str] = {}  # ablation name -> its [wing] lines (the cache key)
TERMS = {
    "inflow_normal=0": "the axial inflow through the stroke plane",
    "inflow_normal=0.5": "the half of the axial inflow momentum theory leaves",
    "inflow_in_plane=0": "the advance ratio (in-plane inflow)",
    "rate_inflow=0": "the body rate in the wings' airspeed",
    "fast stroke": "the stroke's lag and ring-down",
    "f2v-shaped lift": "the lift curve's shape against the f2v map",
    "f2v-shaped up to 1.4 kV": "the lift curve's excess up to 1.4 kV",
    "f2v-shaped from 1.4 kV": "the lift curve's shortfall in gain from 1.4 kV up",
}
"""The single-term ablations and the physical term each removes."""


def artifacts_digest(traj: str, flown_by: str) -> str:
    """sha256 (12 hex digits) of the files a flight depends on: the reference, and the
    shipped policy when the policy flies (a changed artifact is flown again)."""
    h = hashlib.sha256((ROOT / "references" / f"{traj}.npz").read_bytes())
    if flown_by == "nn":
        h.update((ROOT / "policies" / f"{traj}.npz").read_bytes())
    return h.hexdigest()[:12]


def one(traj: str, scenario: str, seed: int, flown_by: str = "nn") -> dict[str, Any]:
    """One lockstep flight (cached by trajectory, plant, seed, controller and the artifacts'
    content; see `fly_one`)."""
    label = ABLATION_BODY.get(scenario, scenario)
    return CACHE.get(f"{traj}|{label}|{seed}|{flown_by}|{artifacts_digest(traj, flown_by)}",
                     lambda: fly_one(traj, scenario, seed, flown_by))


def fly_one(traj: str, scenario: str, seed: int, flown_by: str = "nn") -> dict[str, Any]:
    """One lockstep flight: success, RMS position (cm), first tube exit (trajectory time s,
    components), share of tracking time with a module at its ceiling, CPU s.
    flown_by "expert": the NMPC in the policy's slot without the monitor
    (rtmpc.evaluation.heldout's expert flight)."""
    c0 = time.process_time()
    core = build_core(DEFAULT_CONFIG)
    ref = core.references[traj]
    if flown_by == "expert":
        # casadi: only the expert flights need it
        from rtmpc.evaluation.expert_flights import placeholder_policy
        from rtmpc.evaluation.heldout import EXPERT_PERIOD, _nmpc
        from rtmpc.expert import NmpcController
        nmpc = _nmpc()
        fl = fly(ref, policy=placeholder_policy(ref),
                 controller=lambda _c: NmpcController(nmpc, ref, EXPERT_PERIOD),
                 scenario=scenario, seed=seed, core=core, tube=False)
    else:
        fl = fly(ref, scenario=scenario, seed=seed, core=core, flown_by=flown_by)
    m = fl.metrics
    res = fl.result
    first = next((e for e in res.core.events if e["event"] == "tube_exit"), None)
    t_exit = math.nan if first is None or fl.t_start is None else float(first["t"]) - fl.t_start
    why = "" if first is None else str(first["why"]).replace("outside the tube: ", "")
    modes = res.modes()
    tracking = np.array([md.startswith("TRACKING") for md in modes])
    amps = np.array([r["amps"] for r in res.rows], dtype=float)
    v_max = load_actuators(ROOT / "configs" / "actuators.toml")[0].v_max
    ceil = np.any(amps >= v_max - 1.0, axis=1)
    sat = float(np.mean(ceil[tracking])) if tracking.any() else math.nan
    return {"success": bool(m["success"]), "rms": float(m["rms_position_cm"]),
            "t_exit": t_exit, "why": why, "crash": m.get("crash"), "sat": sat,
            "fallback": bool(m.get("fallback_engaged")), "cpu": time.process_time() - c0,
            "rms_lat": float(m["rms_lateral_cm"]), "rms_alt": float(m["rms_altitude_cm"])}


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Success count, median RMS, first exit (earliest over seeds) and its components."""
    ok = sum(r["success"] for r in rows)
    rms = [r["rms"] for r in rows if math.isfinite(r["rms"])]
    exits = [r for r in rows if math.isfinite(r["t_exit"])]
    first = min(exits, key=lambda r: r["t_exit"]) if exits else None
    whys = sorted({r["why"] for r in exits})
    return {"ok": ok, "n": len(rows), "rms": float(np.median(rms)) if rms else math.nan,
            "t_exit": [r["t_exit"] for r in exits], "first": first, "whys": whys,
            "sat": float(np.nanmean([r["sat"] for r in rows]))}


def fmt_exits(s: dict[str, Any]) -> str:
    if not s["t_exit"]:
        return "none"
    ts = ", ".join(f"{t:.2f}" for t in sorted(s["t_exit"]))
    return f"{ts} s ({'; '.join(s['whys'])})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library-seeds", type=int, default=5)
    ap.add_argument("--ablation-seeds", type=int, default=1)
    ap.add_argument("--only", default="", help="comma-separated trajectories")
    ap.add_argument("--no-nominal", action="store_true")
    ap.add_argument("--key-seeds", type=int, default=0,
                    help="seeds of the baseline controller and the f2v-shaped lift (>= "
                         "--ablation-seeds)")
    ap.add_argument("--expert-seeds", type=int, default=0,
                    help="also the NMPC expert on the failing ones, seeds 0..K-1 (slow)")
    ap.add_argument("--out", default=str(ROOT / "docs" / "results" / "wing_plant.md"))
    args = ap.parse_args()
    trajs = [t for t in LIBRARY if not args.only or t in args.only.split(",")]
    seeds = list(range(args.library_seeds))
    cmd = (f"`.venv/bin/python bench/wing_library.py --library-seeds {args.library_seeds} "
           f"--ablation-seeds {args.ablation_seeds}"
           + (f" --only {args.only}" if args.only else "")
           + (" --no-nominal" if args.no_nominal else "")
           + (f" --key-seeds {args.key_seeds}" if args.key_seeds else "")
           + (f" --expert-seeds {args.expert_seeds}" if args.expert_seeds else "") + "`")
    lib: dict[str, tuple[dict[str, Any] | None, dict[str, Any]]] = {}
    for traj in trajs:
        nom = (None if args.no_nominal else
               summary([one(traj, "nominal", s) for s in seeds]))
        lib[traj] = (nom, summary([one(traj, "wing_resolved", s) for s in seeds]))
        print(traj, "nominal", None if nom is None else nom["ok"], "wing", lib[traj][1]["ok"],
              flush=True)
    failing = [t for t, (_, w) in lib.items() if w["ok"] < w["n"]]
    abl_rows: list[str] = []
    removed: dict[str, list[str]] = {t: [] for t in failing}
    aseeds = list(range(args.ablation_seeds))
    kseeds = list(range(max(args.key_seeds, args.ablation_seeds)))
    if failing and aseeds:
        with tempfile.TemporaryDirectory() as tmp:
            abl = ablations(Path(tmp))
            names = ["baseline controller", *abl]
            if args.expert_seeds:
                names.insert(0, "expert (NMPC, no monitor)")
            for name in names:
                cells = []
                for traj in failing:
                    if name == "baseline controller":
                        s = summary([one(traj, "wing_resolved", sd, "baseline")
                                     for sd in kseeds])
                    elif name == "expert (NMPC, no monitor)":
                        s = summary([one(traj, "wing_resolved", sd, "expert")
                                     for sd in range(args.expert_seeds)])
                    else:
                        sd_list = kseeds if name == "f2v-shaped lift" else aseeds
                        s = summary([one(traj, abl[name], sd) for sd in sd_list])
                        if name in TERMS and s["ok"] == s["n"]:
                            removed[traj].append(f"{name} ({s['ok']}/{s['n']})")
                    t0 = s["t_exit"]
                    cells.append(f"{s['ok']}/{s['n']}, {s['rms']:.1f} cm, " + (
                        "no exit" if not t0 else f"{min(t0):.2f} s ({'; '.join(s['whys'])})"))
                    print(name, traj, cells[-1], flush=True)
                label = name if name in ("baseline controller", "expert (NMPC, no monitor)") else (
                    f"policy, {name}")
                abl_rows.append(f"| {label} | " + " | ".join(cells) + " |")
    out = [SECTION, "", f"Measured by {cmd} (lockstep, hil.evaluate.fly, tube monitor on, the "
           "shipped policies, no retraining).", ""]
    out.append("| trajectory | nominal: success | wing_resolved: success | RMS position, "
               "median (cm) | tube exits: trajectory time (components) | time at a "
               "module's ceiling | removed by (one term ablated) | measured cause |")
    out.append("|---|---|---|---|---|---|---|---|")
    for traj, (nom, wing) in lib.items():
        nom_ok = "-" if nom is None else f"{nom['ok']}/{nom['n']}"
        rem = removed.get(traj, [])
        if traj not in failing:
            cause = "-"
        elif rem:
            cause = "; ".join(TERMS[r.split(" (")[0]] for r in rem)
        else:
            cause = "not one term: no single ablation removes it"
        out.append(f"| {traj} | {nom_ok} | {wing['ok']}/{wing['n']} | {wing['rms']:.2f} | "
                   f"{fmt_exits(wing)} | {100 * wing['sat']:.1f} % | "
                   f"{', '.join(rem) if rem else '-'} | {cause} |")
    out.append("")
    out.append(f"Seeds {seeds[0]}-{seeds[-1]}. RMS position over the tracking segment "
               "(hil.metrics), the median over the seeds. Tube exits: each flight's first, "
               "in trajectory time, with the components the tube monitor names (p: position, "
               "v: velocity, theta: attitude, w..._nn: the policy's body-rate command). Success "
               "(hil.metrics): no crash, tracked to the end, landed upright at rest, every "
               "flip; an exit after the last maneuver segment (the hover's at 32.6 s, in the "
               "descent) does not fail it. Ceiling: a module's amplitude at its v_max, share "
               "of tracking time. Removed by: a single-term ablation under which every flight "
               "flown succeeds (the table below); the cause is that term.")
    out.append("")
    if abl_rows:
        out.append("### Ablations: successes, median RMS position, earliest tube exit "
                   "(components)\n")
        out.append(f"Seeds {aseeds[0]}-{aseeds[-1]}; the baseline controller and the "
                   f"f2v-shaped lift seeds {kseeds[0]}-{kseeds[-1]}; the expert, the NMPC in "
                   f"the policy's slot without the tube monitor, seeds 0-{args.expert_seeds - 1}"
                   ". The terms: "
                   + "; ".join(f"{k}: {v}" for k, v in TERMS.items()) + ".\n")
        out.append("| plant or controller | " + " | ".join(failing) + " |")
        out.append("|---|" + "---|" * len(failing))
        out.extend(abl_rows)
        out.append("")
    out.append(f"1-minute load average at the end: {os.getloadavg()[0]:.1f} on "
               f"{os.cpu_count()} CPUs.")
    out.append("")
    text = "\n".join(out) + "\n"
    print(text)
    path = Path(args.out)
    old = path.read_text() if path.exists() else ""
    head = old.split(SECTION)[0].rstrip("\n")
    path.write_text((head + "\n\n" if head else "") + text)


if __name__ == "__main__":
    main()
