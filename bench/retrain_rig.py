"""Retraining for an identified rig: the shipped policy against one trained for the rig that
`rtmpc identify` recovered from two `sysid` flights, on that rig's held-out flights.

The lab's loop, on one held-out member of a scenario's rig family (hil.seeds; `nominal`, or
--scenario, e.g. `latency_plus_10ms`: a lab whose loop is slower), in lockstep:

1. two `sysid` flights by the baseline, their server logs written as the service writes them
   (hil.recorded);
2. `rtmpc identify LOG LOG --out RIG.toml --mass M` on the two logs (M: the robot's weighed
   mass, as a lab weighs it);
3. `rtmpc train NAME --rig RIG.toml --budget shipped --out OUT/policies` for every trajectory
   asked for (the recipe NAME ships with, as `make policies RIG=` retrains; the identified
   file, never the true rig, enters training);
4. the shipped policy, the retrained one and the baseline fly the true rig on the same
   --seeds held-out emulator seeds (as deployed: tube monitor and fallback on); for a rig
   whose identified actuator delay asks for it, the shipped policy and the baseline also fly
   with the server's prediction over the excess delay (`rtmpc identify`'s [core] settings).

The benchmark alone reads the rig's truth, to print it beside the fit.

    .venv/bin/python bench/retrain_rig.py --rig-seed 1006 --trajectories saccade plus_shape \
        [--seeds 10] [--out runs/bench_retrain] [--docs]

Every step is resumable: logs, the identified rig, trained policies and flight records already
in --out are reused. With --docs: docs/results/retrain.md (retrain_SCENARIO.md for another
scenario).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

from hil.lockstep import DEFAULT_CONFIG
from hil.recorded import fly_recorded
from hil.run import load_library_reference
from hil.runconfig import write_run_config
from hil.seeds import HELDOUT_RIGS, HELDOUT_SEEDS, check_heldout
from plant_emulator import load_scenario
from protocol import REPO, load_policy
from robot_model import load_robot_params
from rtmpc.chain import rig_server_config, rig_server_core
from rtmpc.evaluation.heldout import HeldoutJob, fly_job
from rtmpc.expert.family import load_rig_file

SYSID_SEEDS = (4000, 4500)
"""Indices into HELDOUT_SEEDS of the two sysid flights (apart from the evaluation seeds)."""
EVAL_FIRST = 3000
"""Index into HELDOUT_SEEDS of the first evaluation seed."""
DOC = REPO / "docs" / "results" / "retrain.md"
BRINGUP = "baseline, bring-up gains"
"""Label of the baseline flown with --bringup-scale's gains."""
PREDICTED = ("shipped, delay predicted", "baseline, delay predicted")
"""Labels of the shipped policy and the baseline flown with the identified rig's server
settings (`rtmpc identify`'s [core] predict_ahead_ms and actuation_delay_ms)."""
RETRAINED_PREDICTED = "retrained, delay predicted"
"""Label of the policy retrained for a rig that asks for the prediction: `rtmpc train --rig`
then trains every flight with it, and it is flown with it."""
POLICIES_PREDICTED = "policies-predicted"
"""Where a rig's policies retrained with the prediction go (beside `policies`)."""
LABELS = ("shipped", "retrained", RETRAINED_PREDICTED, "baseline", BRINGUP, *PREDICTED)


def _say(msg: str) -> None:
    print(msg, flush=True)


def bringup_config(out: Path, scale: float) -> Path:
    """A server config (configs/emulator.toml's, hil.runconfig.write_run_config) whose
    baseline has every loop's bandwidth scaled by `scale` ([geometric] bandwidth_scale)."""
    files = write_run_config(out / f"bringup-{scale:g}",
                             controller={"geometric": {"bandwidth_scale": float(scale)}})
    return files.config


def predicted_config(out: Path, toml: Path) -> Path | None:
    """The server config with the identified rig's [core] delay keys (the ones `rtmpc train
    --rig` trains with: rtmpc.chain.rig_server_core), None when it needs none."""
    core = rig_server_core(load_rig_file(toml))
    return rig_server_config(core, out / "predicted") if core else None


def sysid_logs(rig: int, out: Path, scenario: str = "nominal",
               bringup: float = 1.0) -> list[Path]:
    """The rig's two sysid flight logs (flown unless already in `out`), by the baseline with
    its bandwidth scaled by `bringup`."""
    config = DEFAULT_CONFIG if bringup == 1.0 else bringup_config(out, bringup)
    ref = load_library_reference("sysid")
    logs = []
    for k in SYSID_SEEDS:
        seed = HELDOUT_SEEDS[k]
        check_heldout(rig, seed)
        log = out / f"sysid_rig{rig}_seed{seed}.mcap"
        if not log.exists():
            _say(f"sysid flight: rig {rig}, seed {seed}")
            tmp = log.with_suffix(".part.mcap")
            f = fly_recorded(ref, tmp, scenario=scenario, seed=seed, rig_seed=rig,
                             controller="baseline", config=config)
            if not f.metrics.get("success"):
                raise SystemExit(f"the baseline did not fly sysid on rig {rig} seed {seed}")
            tmp.replace(log)
        logs.append(log)
    return logs


def identify(rig: int, logs: list[Path], out: Path, scenario: str = "nominal") -> Path:
    """`rtmpc identify` on the logs, with the weighed mass: the scenario file it writes."""
    toml = out / f"rig{rig}.toml"
    if not toml.exists():
        mass = load_robot_params().mass * load_scenario(scenario, rig_seed=rig).plant.mass_scale
        cmd = [sys.executable, "-m", "rtmpc.cli", "identify", *map(str, logs), "--out",
               str(toml), "--mass", f"{mass:.6g}"]
        _say("$ " + " ".join(cmd[2:]))
        subprocess.run(cmd, check=True, cwd=REPO)
    return toml


def retrain(name: str, toml: Path, out: Path, folder: str = "policies") -> Path:
    """`rtmpc train NAME --rig TOML --budget shipped` (the recipe `make policies` ships NAME
    with, as `make policies RIG=` retrains it): the policy artifact it exports into
    out/folder."""
    pol = out / folder / f"{name}.npz"
    if not pol.exists():
        cmd = [sys.executable, "-m", "rtmpc.cli", "train", name, "--rig", str(toml),
               "--budget", "shipped", "--out", str(pol.parent)]
        _say("$ " + " ".join(cmd[2:]))
        subprocess.run(cmd, check=True, cwd=REPO)
    return pol


def evaluate(name: str, rig: int, seeds: int, policies: dict[str, Path], out: Path,
             scenario: str = "nominal", bringup: float = 1.0, predicted: Path | None = None
             ) -> dict[str, list[dict[str, Any]]]:
    """Each labelled policy and the baseline (also with its bring-up gains, when they are
    not 1; and both the shipped policy and the baseline with the `predicted` server config,
    when given) on the rig's evaluation seeds: the records."""
    ref = REPO / "references" / f"{name}.npz"
    recs: dict[str, list[dict[str, Any]]] = {}
    flights = out / "flights"
    flights.mkdir(parents=True, exist_ok=True)
    configs = {"baseline": DEFAULT_CONFIG}
    if bringup != 1.0:
        configs[BRINGUP] = bringup_config(out, bringup)
    runs = [*((k, p, predicted if k == RETRAINED_PREDICTED and predicted else DEFAULT_CONFIG)
              for k, p in policies.items()),
            *((b, policies["shipped"], c) for b, c in configs.items())]
    if predicted is not None:
        runs += [(PREDICTED[0], policies["shipped"], predicted),
                 (PREDICTED[1], policies["shipped"], predicted)]
    for label, pol, config in runs:
        baseline = label in configs or label == PREDICTED[1]
        rows = []
        for i in range(seeds):
            seed = HELDOUT_SEEDS[EVAL_FIRST + i]
            slug = re.sub(r"[^a-z0-9]+", "_", label)
            path = flights / f"{name}-{slug}-r{rig}-s{seed}.json"
            if path.exists():
                rows.append(json.loads(path.read_text()))
                continue
            job = HeldoutJob(name, name, scenario, "baseline" if baseline else "nn",
                             rig, seed, str(ref), str(pol), str(config))
            rec = fly_job(job)
            path.write_text(json.dumps(rec, indent=1))
            m = rec["metrics"]
            _say(f"{name} {label:8s} seed {seed}: success {_clean(m)}, rms "
                 f"{m.get('rms_position_cm')}")
            rows.append(rec)
        recs[label] = rows
    return recs


def _clean(m: dict[str, Any]) -> bool:
    """A success the controller flew itself (as rtmpc heldout counts it)."""
    return bool(m.get("success")) and not m.get("fallback_engaged")


def _figures(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if _clean(r["metrics"])]
    rms = [float(r["metrics"]["rms_position_cm"]) for r in ok]
    return {"success": len(ok), "flights": len(rows),
            "rms_mean": float(np.mean(rms)) if rms else math.nan,
            "rms_p90": float(np.percentile(rms, 90)) if rms else math.nan,
            "exits": sum(int(r["metrics"].get("tube_exits") or 0) for r in rows)}


def render(rig: int, toml: Path, results: dict[str, dict[str, dict[str, Any]]],
           command: str, scenario: str = "nominal") -> str:
    sc = load_scenario(scenario, rig_seed=rig)
    fit = json.loads(toml.with_suffix(".json").read_text())
    vals = fit.get("values", {})
    settings = rig_server_core(load_rig_file(toml))
    lines = [
        "# Retraining for an identified rig",
        "",
        f"`{command}` (lockstep). Held-out rig {rig} of {scenario}'s family: two `sysid` "
        "flights by the baseline, `rtmpc identify` on their logs, `rtmpc train NAME --rig "
        f"{toml.name} --budget shipped` (the recipe NAME ships with), then the shipped "
        "policy, the retrained one and the baseline on the same held-out emulator seeds of "
        "the true rig (tube monitor and fallback on, as deployed). Where the identified "
        "actuator lag exceeds nominal's by 3 ms or more, the shipped policy and the "
        "baseline fly once more with the server settings `rtmpc identify` prints for it "
        "(\"delay predicted\": [core] predict_ahead_ms and actuation_delay_ms, docs/"
        "bringup.md step 4). A success is a flight the "
        "controller completed and landed itself; RMS position error in cm over the successes.",
        "",
        "## The rig: fit and truth",
        "",
        "| parameter | identified | true |",
        "|---|---|---|",
        "| calibration error | " + ", ".join(
            f"{vals.get(f'mapping_error_{i}', math.nan):+.3f}" for i in range(1, 5)) + " | "
        + ", ".join(f"{x:+.3f}" for x in sc.actuator.mapping_error) + " |",
        f"| inertia scale | {vals.get('inertia_scale', math.nan):.3f} | "
        f"{sc.plant.inertia_scale:.3f} |",
        f"| actuator cutoff (Hz) | {vals.get('cutoff_hz', math.nan):.0f} | "
        f"{sc.actuator.cutoff_hz:.0f} |",
        f"| total delay (ms) | {vals.get('total_delay_ms', math.nan):.2f} | "
        f"{1e3 * (sc.actuator.delay + sc.vicon.latency):.2f} |",
        "",
        "## Before and after",
        "",
        *(["Server settings for the identified rig: "
           + ", ".join(f"`{k} = {v:g}`" for k, v in settings.items()) + ".", ""]
          if settings else []),
        "| trajectory | controller | success | RMS mean | RMS p90 | tube exits |",
        "|---|---|---|---|---|---|",
    ]
    for name, by in results.items():
        for label in LABELS:
            if label not in by:
                continue
            f = by[label]
            lines.append(f"| {name} | {label} | {f['success']}/{f['flights']} | "
                         f"{f['rms_mean']:.2f} | {f['rms_p90']:.2f} | {f['exits']} |")
    lines += ["", "## The retrained policies' own selection", "",
              "`rtmpc train` selects the candidate that flies its selection flights (training "
              "seeds, on the identified rig it trains for) best; an RMS of centimetres means "
              "every candidate left its tube there and the fallback landed.", "",
              "| trajectory | budget | selected | selection RMS on the identified rig (cm) |",
              "|---|---|---|---|"]
    for name in results:
        folder = POLICIES_PREDICTED if settings else "policies"
        pv = load_policy(toml.parent / folder / f"{name}.npz").provenance
        lines.append(f"| {name} | {pv.get('budget')} | {pv.get('stage')} | "
                     f"{float(pv.get('selection_rms_position_cm', math.nan)):.2f} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig-seed", type=int, default=1006)
    ap.add_argument("--trajectories", nargs="+", default=["saccade", "plus_shape"])
    ap.add_argument("--bringup-scale", type=float, default=1.0, metavar="S",
                    help="fly the sysid flights with the baseline's bandwidth scaled by S "
                         "([geometric] bandwidth_scale: bring-up gains for a slow loop)")
    ap.add_argument("--scenario", default="nominal",
                    help="the scenario whose rig family the held-out rig is drawn from")
    ap.add_argument("--seeds", type=int, default=10, help="held-out emulator seeds per flight")
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench_retrain")
    ap.add_argument("--before-only", action="store_true",
                    help="fly the shipped policy and the baseline only (no identify, no train)")
    ap.add_argument("--no-retrain", action="store_true",
                    help="identify, then fly the shipped policy and the baseline (with the "
                         "prediction where the rig asks for it); no training")
    ap.add_argument("--docs", action="store_true")
    ns = ap.parse_args()
    if ns.rig_seed not in HELDOUT_RIGS:
        ap.error(f"--rig-seed {ns.rig_seed} is not a held-out rig "
                 f"({HELDOUT_RIGS.start}-{HELDOUT_RIGS.stop - 1})")
    sc_tag = "" if ns.scenario == "nominal" else f"{ns.scenario}-"
    out: Path = ns.out / f"{sc_tag}rig{ns.rig_seed}"
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, dict[str, Any]]] = {}
    toml = None
    if not ns.before_only:
        toml = identify(ns.rig_seed, sysid_logs(ns.rig_seed, out, ns.scenario,
                                                ns.bringup_scale), out, ns.scenario)
    predicted = None if toml is None else predicted_config(out, toml)
    for name in ns.trajectories:
        pols = {"shipped": REPO / "policies" / f"{name}.npz"}
        if toml is None or ns.no_retrain:
            pass
        elif predicted is None:
            pols["retrained"] = retrain(name, toml, out)
        else:   # rtmpc train --rig trains it with the prediction
            pols[RETRAINED_PREDICTED] = retrain(name, toml, out, POLICIES_PREDICTED)
        recs = evaluate(name, ns.rig_seed, ns.seeds, pols, out, ns.scenario,
                        ns.bringup_scale, predicted)
        results[name] = {k: _figures(v) for k, v in recs.items()}
        for label, f in results[name].items():
            _say(f"{name} {label}: {f['success']}/{f['flights']}, rms mean "
                 f"{f['rms_mean']:.2f} p90 {f['rms_p90']:.2f}, tube exits {f['exits']}")
    (out / "summary.json").write_text(json.dumps(results, indent=1) + "\n")
    if ns.docs and toml is not None and not ns.no_retrain:
        sc_opt = "" if ns.scenario == "nominal" else f" --scenario {ns.scenario}"
        if ns.bringup_scale != 1.0:
            sc_opt += f" --bringup-scale {ns.bringup_scale:g}"
        cmd = (f".venv/bin/python bench/retrain_rig.py --rig-seed {ns.rig_seed}{sc_opt} "
               f"--trajectories {' '.join(ns.trajectories)} --seeds {ns.seeds} --docs")
        doc = DOC if ns.scenario == "nominal" else DOC.with_name(f"retrain_{ns.scenario}.md")
        doc.write_text(render(ns.rig_seed, toml, results, cmd, ns.scenario))
        _say(f"wrote {doc}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
