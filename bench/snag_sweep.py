"""A tether snag at every phase of a trajectory: where does it hand a policy to the fallback?

The nominal rig's tether catches about once in 50 s, pulling up to 1.5 mN (a fifth of the
weight) towards its anchor for ~30 ms ([tether] snag_* of configs/scenarios/nominal.toml). A
flight meets one at a random phase; this bench puts one (`tether_snag` fault,
plant_emulator.faults) at each phase of the trajectory in turn, `--step` s apart from the
start of tracking, on training rigs of the family (hil.seeds: never held-out ones), the
random snags off. Each policy flies every phase in lockstep with its tube monitor watching
but never handing over, so one flight gives both: whether the policy completes the
maneuver by itself, and the longest time the monitor saw it outside the tube (it hands over
by [tube] exit_after_s and shallow_* of configs/controller.toml). `--expert` flies the NMPC
in the policy slot too (slow: ~40 s a flight), judged by the first policy's monitor.

    .venv/bin/python bench/snag_sweep.py --trajectory repeated_saccade \\
        --scenario mapping_error_33 --rigs 0 1 --policies policies/repeated_saccade.npz \\
        [NPZ ...] [--monitor-from NPZ] [--pull 1.39e-3] [--duration 0.085] [--step 0.05] \\
        [--phases S ...] [--expert] [--workers 2] [--out runs/snag_sweep.json]
        [--docs docs/results/snag_sweep.md]
    .venv/bin/python bench/snag_sweep.py --summarise A.json B.json ... --docs MD

--summarise: the table of sweeps recorded with --out, one row per policy, without flying.

Printed per policy: the phases flown, the flights it did not complete, the monitor's
handovers (its rule replayed: [tube] exit_after_s, shallow_*), the longest time outside and
the mean RMS position (cm) of the completed flights; then the phases of every handover.
"""

from __future__ import annotations

import argparse
import json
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
from hil.seeds import check_training  # noqa: E402
from plant_emulator import write_derived  # noqa: E402
from protocol import PolicyArtifact, load_policy, load_reference  # noqa: E402

SEED_BASE = 5000
"""Emulator seed of training rig r: SEED_BASE + r (hil.seeds.TRAINING_SEEDS)."""
EXPERT = "expert"


def snag_scenario(base: str, at: float | None, pull: float, duration: float,
                  folder: Path) -> str:
    """A scenario file extending `base`: its random snags off and, unless `at` is None, one
    tether_snag fault of `pull` N for `duration` s at `at` s of lockstep time."""
    faults = [] if at is None else [{"kind": "tether_snag", "at": at, "duration": duration,
                                     "pull": pull}]
    path = folder / f"snag_{'none' if at is None else f'{at:.4f}'}.toml"
    return str(write_derived(path, base, "snag_sweep", "one scheduled tether snag",
                             {"tether": {"snag_rate": 0.0}}, faults))


def longest_outside(rows: list[dict[str, Any]], tick: float,
                    tube: TubeConfig) -> tuple[float, float, bool]:
    """(longest run outside the tube (s), largest excursion in half-widths, whether the
    monitor `tube` would have handed over) over the rows the monitor checked (tube_margin
    set)."""
    margins = np.array([r["tube_margin"] for r in rows if r.get("tube_margin") is not None],
                       dtype=float)
    if margins.size == 0:
        return 0.0, 0.0, False
    handover = bool(exit_ticks(1.0 - margins, tick, tube))
    out = margins < 0.0
    longest = run = 0
    for o in out:
        run = run + 1 if o else 0
        longest = max(longest, run)
    return longest * tick, float(1.0 - margins.min()), handover


def monitor_of(policy: PolicyArtifact, source: PolicyArtifact | None) -> PolicyArtifact:
    """`policy` with the tube (centre and half-widths) of `source` (itself if None)."""
    if source is None:
        return policy
    if source.t.shape != policy.t.shape:
        raise SystemExit("snag_sweep: --monitor-from is another trajectory's artifact")
    return replace(policy, xp_mpc=source.xp_mpc, dxp=source.dxp)


def one(job: dict[str, Any]) -> dict[str, Any]:
    """Fly one (policy, rig, phase) in lockstep; its record."""
    ref = load_reference(job["reference"])
    mon_src = load_policy(job["monitor_from"]) if job["monitor_from"] else None
    core = build_core(DEFAULT_CONFIG)
    tube = core.ctrl_cfg.tube
    hold = tube.exit_after_s
    # the monitor watches but never hands over: the whole maneuver flies
    core.ctrl_cfg = replace(core.ctrl_cfg, tube=replace(tube, exit_after_s=1e3,
                                                        shallow_exit_after_s=0.0))
    with tempfile.TemporaryDirectory() as d:
        scen = snag_scenario(job["scenario"], job["at"], job["pull"], job["duration"], Path(d))
        controller = None
        if job["policy"] == EXPERT:
            from rtmpc.evaluation.heldout import EXPERT_PERIOD, _nmpc
            from rtmpc.expert import NmpcController
            nmpc = _nmpc()

            def controller(_c: Any) -> Any:
                return NmpcController(nmpc, ref, EXPERT_PERIOD)
        # the expert flies with the first policy's artifact, which `fly` accepts and which
        # gives the monitor; the NMPC replaces it in the slot from the first tick of tracking
        src = job["first_policy"] if job["policy"] == EXPERT else job["policy"]
        art = monitor_of(load_policy(src), mon_src)
        f = fly(ref, policy=art, scenario=scen, seed=job["seed"], rig_seed=job["rig"],
                core=core, controller=controller)
    out_s, worst, handover = longest_outside(f.result.rows, 1e-3, tube)
    m = f.metrics
    return {"policy": job["policy"], "rig": job["rig"], "at": job["at"],
            "phase": None if job["at"] is None else round(job["at"] - FLY_AT, 4),
            "completed": bool(m["success"]), "rms_cm": float(m["rms_position_cm"]),
            "outside_s": out_s, "excursion": worst, "handover": handover, "hold": hold,
            "shallow": [tube.shallow_depth, tube.shallow_exit_after_s]}


def rule_of(rec: dict[str, Any]) -> str:
    """The monitor rule a record's handover was judged by: exit_after_s in ms, and the
    shallow excursions' depth and dwell when they had one."""
    hold = f"{1e3 * rec['hold']:.0f} ms"
    depth, dwell = rec.get("shallow", (1.0, 0.0))
    return hold if dwell <= rec["hold"] else f"{hold}, within {depth:g}: {1e3 * dwell:.0f} ms"


def summarise(records: list[dict[str, Any]], policies: list[str]) -> str:
    """The markdown table of the sweep and the phases of the handovers."""
    lines = ["| policy | phases | not completed | monitor handovers (rule) | longest outside (ms) "
             "| RMS mean (cm) | no snag: RMS (cm), handovers |",
             "|---|---|---|---|---|---|---|"]
    notes = []
    for p in policies:
        rs = [r for r in records if r["policy"] == p and r["at"] is not None]
        base = [r for r in records if r["policy"] == p and r["at"] is None]
        done = [r["rms_cm"] for r in rs if r["completed"]]
        lines.append(
            f"| {p} | {len(rs)} | "
            f"{sum(not r['completed'] for r in rs)} | {sum(r['handover'] for r in rs)} "
            f"({rule_of(rs[0]) if rs else '-'}) | "
            f"{1e3 * max((r['outside_s'] for r in rs), default=0.0):.0f} | "
            f"{np.mean(done) if done else float('nan'):.2f} | "
            + ", ".join(f"{r['rms_cm']:.2f}, {int(r['handover'])}" for r in base) + " |")
        bad = sorted((r["rig"], r["phase"], round(1e3 * r["outside_s"]), r["completed"])
                     for r in rs if r["handover"] or not r["completed"])
        if bad:
            notes.append(f"- {p}: " + "; ".join(
                f"rig {rig} at {ph:.2f} s ({ms} ms out{'' if c else ', not completed'})"
                for rig, ph, ms, c in bad))
    return "\n".join([*lines, "", *notes])


def summarise_files(paths: list[Path], docs: Path | None) -> None:
    """Print (and write to `docs`) the table of recorded sweeps, naming their commands."""
    records: list[dict[str, Any]] = []
    commands: list[str] = []
    for i, p in enumerate(paths):
        try:
            d = json.loads(p.read_text())
            commands.append(d["command"])
            # a policy flown by two sweeps (at other phases) gets a row for each
            records += [{**r, "policy": f"{r['policy']} [{i + 1}]"} for r in d["records"]]
        except (OSError, ValueError, KeyError) as e:
            raise SystemExit(f"snag_sweep: {p}: not a sweep recorded with --out ({e})") from None
    policies = list(dict.fromkeys(r["policy"] for r in records))
    text = summarise(records, policies)
    print(text)
    if docs is not None:
        cmd = " ".join(["bench/snag_sweep.py", *sys.argv[1:]])
        docs.write_text("# Tether snags at every phase\n\n"
                        f"Regenerate: `.venv/bin/python {cmd}` from the sweeps\n\n"
                        + "".join(f"    [{i + 1}] .venv/bin/python {c}\n"
                                  for i, c in enumerate(commands))
                        + "\n" + text + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trajectory", default=None)
    ap.add_argument("--summarise", type=Path, nargs="+", default=None, metavar="JSON",
                    help="tabulate sweeps recorded with --out instead of flying")
    ap.add_argument("--scenario", default="nominal")
    ap.add_argument("--rigs", type=int, nargs="+", default=[0], help="training rigs")
    ap.add_argument("--policies", nargs="+", default=None, metavar="NPZ")
    ap.add_argument("--monitor-from", default=None, metavar="NPZ",
                    help="judge every policy by this artifact's tube (default: each its own)")
    ap.add_argument("--expert", action="store_true", help="fly the NMPC expert too")
    ap.add_argument("--pull", type=float, default=1.39e-3, help="N towards the anchor")
    ap.add_argument("--duration", type=float, default=0.085, help="s")
    ap.add_argument("--step", type=float, default=0.05, help="s between phases")
    ap.add_argument("--phases", type=float, nargs="+", default=None, metavar="S",
                    help="fly these phases (s of trajectory time) instead of the grid")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="JSON of every flight")
    ap.add_argument("--docs", type=Path, default=None, help="markdown summary")
    a = ap.parse_args()
    if a.summarise is not None:
        summarise_files(a.summarise, a.docs)
        return
    if a.trajectory is None or a.policies is None:
        ap.error("--trajectory and --policies are needed to fly a sweep")
    if not (0.0 < a.pull <= 0.1 and a.duration > 0.0 and a.step > 0.0):
        ap.error("--pull in (0, 0.1] N, --duration and --step > 0 s")
    check_training(a.rigs, [SEED_BASE + r for r in a.rigs])
    ref_path = REPO / "references" / f"{a.trajectory}.npz"
    ref = load_reference(ref_path)
    policies = [str(Path(p)) for p in a.policies] + ([EXPERT] if a.expert else [])
    phases = (np.arange(0.05, ref.duration, a.step) if a.phases is None
              else np.array(a.phases, dtype=float))
    if np.any((phases < 0.0) | (phases >= ref.duration)):
        ap.error(f"--phases must lie in [0, {ref.duration:.2f}) s, the trajectory's duration")
    jobs = [{"reference": str(ref_path), "policy": p, "first_policy": policies[0],
             "monitor_from": a.monitor_from, "scenario": a.scenario, "rig": rig,
             "seed": SEED_BASE + rig, "at": at, "pull": a.pull, "duration": a.duration}
            for p in policies for rig in a.rigs
            for at in [None, *(round(FLY_AT + float(ph), 4) for ph in phases)]]
    records: list[dict[str, Any]] = []
    with ProcessPoolExecutor(a.workers) as ex:
        for r in tqdm(ex.map(one, jobs), total=len(jobs), unit="flight", desc="snag sweep"):
            records.append(r)
    text = summarise(records, policies)
    cmd = " ".join(["bench/snag_sweep.py", *sys.argv[1:]])
    print(text)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"command": cmd, "records": records}, indent=1))
    if a.docs is not None:
        a.docs.write_text(f"# Tether snags at every phase ({a.trajectory}, {a.scenario})\n\n"
                          f"Regenerate: `.venv/bin/python {cmd}`\n\n"
                          f"Training rigs {', '.join(map(str, a.rigs))}; one snag of "
                          f"{1e3 * a.pull:.2f} mN for {1e3 * a.duration:.0f} ms per flight, "
                          + (f"every {a.step:g} s of the trajectory" if a.phases is None
                             else "at the phases named") + "; random snags off.\n\n"
                          + text + "\n")


if __name__ == "__main__":
    main()
