"""Held-out rigs: every library experiment flown on rigs no training step saw.

Each experiment (a library trajectory under the nominal scenario, and the repeated saccade
under 33 % mapping error and 160 cm/s wind) is flown in lockstep on held-out members of its
scenario's rig family (hil.seeds): by the NN as deployed (tube monitor and fallback on), by the
model-based baseline, and by the NMPC expert in the policy's slot without the monitor. The
rig seeds and emulator seeds come from hil.seeds.heldout_flights only, so the figures judge
rigs the policy was never trained, selected or calibrated on.

`run_heldout` writes one JSON record per flight into a folder (resumable: a flight already
recorded is not flown again) and `summarise` turns the records into per-experiment figures:
success rate, RMS position mean and 90th percentile, NN/expert and NN/baseline. An expert
flight's record also says how far the expert itself went in the NN's monitor, in its
half-widths: `monitor_excursion` per component, and `monitor_held`, the level its worst
component held for the monitor's exit_after_s (above 1 a deep excursion would be handed
over), and `monitor_exit`, whether the monitor's rule (shallow excursions given longer,
TubeConfig.exit_due) would have handed the expert over too; they tell a NN failure where
the expert holds the rig from one where the rig takes the expert out of the tube as well.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, Future, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flight_server.control import COMPONENTS, load_controller_config
from hil import PAPER_TARGETS, ROBUST_SCENARIOS
from hil.evaluate import fly
from hil.lockstep import DEFAULT_CONFIG
from hil.seeds import check_heldout, heldout_flights
from protocol import REPO, load_policy, load_reference
from robot_model import load_robot_params
from rtmpc.evaluation.expert_flights import placeholder_policy
from rtmpc.evaluation.monitor import deviations, held_level, would_exit
from rtmpc.expert import Nmpc, NmpcController, load_nmpc_config
from rtmpc.reference import file_hash
from rtmpc.workspace import TRAIN_CODE, code_digest

CONTROLLERS = ("nn", "baseline", "expert")
LIBRARY_EXPERIMENTS: tuple[tuple[str, str, str], ...] = (
    ("saccade", "saccade", "nominal"),
    ("repeated_saccade", "repeated_saccade", "nominal"),
    ("x_shape", "x_shape", "nominal"),
    ("plus_shape", "plus_shape", "nominal"),
    ("figure8", "figure8", "nominal"),
    ("circle", "circle", "nominal"),
    ("flip", "flip", "nominal"),
    ("flips_10", "flips_10", "nominal"),
    *((f"repeated_saccade_{sc}", "repeated_saccade", sc) for sc in ROBUST_SCENARIOS),
)
"""(experiment id, trajectory, scenario) of every held-out experiment."""

MEAN_KEYS = ("rms_lateral_cm", "rms_altitude_cm", "rms_position_cm", "max_speed_cms",
             "mean_speed_cms")
"""Metrics averaged over the successful flights (the paper's targets use them)."""

EXPERT_PERIOD = 0.005
"""s between NMPC solves of the expert in the policy's slot (as in `rtmpc eval`)."""


@dataclass(frozen=True)
class HeldoutJob:
    """One held-out flight: experiment, who flies, rig and emulator seed, artifact paths."""

    experiment: str
    trajectory: str
    scenario: str
    controller: str
    rig_seed: int
    seed: int
    reference: str
    policy: str
    config: str = str(DEFAULT_CONFIG)

    @property
    def key(self) -> str:
        return f"{self.experiment}-{self.controller}-r{self.rig_seed}"

    def artifacts(self) -> dict[str, str | None]:
        """sha256 (16 hex digits) of the files this flight depends on: the reference, the
        policy for the NN (the baseline and the expert do not fly it), the server's
        configuration (the config file and the TOML files beside it, which it names) and
        the source of every package a flight runs through (FLIGHT_CODE)."""
        return {"reference": _file_digest(self.reference),
                "policy": _file_digest(self.policy) if self.controller == "nn" else None,
                "config": config_digest(self.config),
                "code": code_digest(FLIGHT_CODE)[:16]}


FLIGHT_CODE = TRAIN_CODE
"""The packages a held-out flight runs through: the server core, the emulator, the lockstep
harness, and the expert's rtmpc (conservative: any edit to them flies the records again)."""


def _file_digest(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def config_digest(config: str | Path) -> str:
    """sha256 (16 hex digits) over a server config file and every TOML file in its folder
    (robot, actuators, estimator, controller: what build_core reads), by name and content."""
    path = Path(config)
    return file_hash([path, *sorted(f for f in path.parent.glob("*.toml") if f != path)])


def plan_jobs(experiments: Sequence[tuple[str, str, str]] = LIBRARY_EXPERIMENTS, *,
              rigs: int = 20, first_rig: int = 0, expert_rigs: int | None = None,
              controllers: Sequence[str] = CONTROLLERS,
              references: Path = REPO / "references",
              policies: Path = REPO / "policies",
              config: Path = DEFAULT_CONFIG) -> list[HeldoutJob]:
    """Every flight of a held-out run. expert_rigs: the expert flies the first that many
    rigs only (None: all). The NMPC is the slow one. config: the server's configuration
    (configs/emulator.toml and the files it names)."""
    for c in controllers:
        if c not in CONTROLLERS:
            raise ValueError(f"unknown controller {c!r}: choose from {', '.join(CONTROLLERS)}")
    flights = heldout_flights(rigs, first_rig)
    jobs: list[HeldoutJob] = []
    for exp, traj, sc in experiments:
        ref = references / f"{traj}.npz"
        pol = policies / f"{traj}.npz"
        for path in (ref, pol):
            if not path.exists():
                raise FileNotFoundError(f"{exp}: {path} is missing (rtmpc plan / rtmpc train)")
        for c in controllers:
            n = rigs if c != "expert" or expert_rigs is None else min(rigs, expert_rigs)
            for f in flights[:n]:
                jobs.append(HeldoutJob(exp, traj, sc, c, f.rig_seed, f.seed, str(ref),
                                       str(pol), str(config)))
    return jobs


_NMPC: list[Nmpc] = []


def _nmpc() -> Nmpc:
    """The expert's NMPC (default configuration), built once per worker process."""
    if not _NMPC:
        _NMPC.append(Nmpc(load_nmpc_config(), load_robot_params()))
    return _NMPC[0]


def fly_job(job: HeldoutJob) -> dict[str, Any]:
    """Fly one held-out job in lockstep and return its JSON record (metrics and rig)."""
    check_heldout(job.rig_seed, job.seed)
    ref = load_reference(job.reference)
    policy = load_policy(job.policy)
    extra: dict[str, Any] = {}
    if job.controller == "expert":
        nmpc = _nmpc()
        ctl: list[Any] = []

        def make(_core: Any) -> Any:
            ctl.append(NmpcController(nmpc, ref, EXPERT_PERIOD))
            return ctl[-1]

        f = fly(ref, policy=placeholder_policy(ref), controller=make, scenario=job.scenario,
                seed=job.seed, rig_seed=job.rig_seed, tube=False, config=Path(job.config))
        extra = {"expert_solves": sum(c.solves for c in ctl),
                 "expert_failures": sum(c.failures for c in ctl)}
        dev = deviations(f, policy)
        if dev is not None:   # the expert against the NN's monitor, in its half-widths
            tube = load_controller_config().tube
            half = policy.dxp * tube.scale
            extra["monitor_excursion"] = dict(zip(COMPONENTS, (dev[1].max(axis=0) / half)
                                                  .tolist(), strict=True))
            extra["monitor_held"] = held_level(dev[0], dev[1], half, tube.exit_after_s,
                                               tube.ignore)
            extra["monitor_exit"] = would_exit(dev[0], dev[1], half, tube)
    else:
        f = fly(ref, policy=policy, scenario=job.scenario, seed=job.seed,
                rig_seed=job.rig_seed, flown_by=job.controller, config=Path(job.config))
    rig = f.result.plant.scenario.rig
    fly_reply = [(ok, res) for _, cmd, ok, res in f.result.replies if cmd == "fly"]
    accepted = bool(fly_reply) and bool(fly_reply[0][0])
    return {"job": asdict(job), "artifacts": job.artifacts(),
            "metrics": _jsonable(f.metrics), **extra,
            "fly_accepted": accepted,
            "fly_refused": None if accepted or not fly_reply else str(fly_reply[0][1]),
            "rig": None if rig is None else rig.as_dict()}


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def run_heldout(jobs: Sequence[HeldoutJob], out: Path, executor: Executor,
                progress: Callable[[int, int, str], None] | None = None) -> list[dict[str, Any]]:
    """Fly every job not yet recorded in `out/flights/`, or recorded with other artifacts
    (another reference or policy file content, or a record from before artifacts were
    recorded), and return every record."""
    flights = out / "flights"
    flights.mkdir(parents=True, exist_ok=True)

    def current(j: HeldoutJob) -> bool:
        f = flights / f"{j.key}.json"
        if not f.exists():
            return False
        return bool(json.loads(f.read_text()).get("artifacts") == j.artifacts())

    todo = [j for j in jobs if not current(j)]
    done = len(jobs) - len(todo)

    def save(fut: Future[dict[str, Any]], j: HeldoutJob) -> None:
        nonlocal done
        tmp = flights / f"{j.key}.json.tmp"
        tmp.write_text(json.dumps(fut.result(), indent=1))
        tmp.replace(flights / f"{j.key}.json")
        done += 1
        if progress is not None:
            progress(done, len(jobs), j.key)

    futures: dict[Future[dict[str, Any]], HeldoutJob] = {}
    for j in todo:
        fut = executor.submit(fly_job, j)
        if fut.done():   # run at submission (the serial executor): kept before the next one
            save(fut, j)
        else:
            futures[fut] = j
    for fut in as_completed(futures):
        save(fut, futures[fut])
    return [json.loads((flights / f"{j.key}.json").read_text()) for j in jobs]


def _percentile(v: list[float], q: float) -> float:
    return float(np.percentile(v, q)) if v else math.nan


def summarise(records: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per experiment and controller: flights, successes (`_clean`), RMS position mean and
    p90 over the successful flights, and the ratios NN/expert and NN/baseline of the mean RMS
    over the rigs both flew successfully. A flight whose `fly` request the server refused
    (the robot more than the server's tolerance from the start before take-off) is no
    flight of the controller: it is listed under not_flown with the server's reason."""
    by: dict[tuple[str, str], dict[int, dict[str, Any]]] = {}
    refused: dict[tuple[str, str], dict[str, str]] = {}
    for r in records:
        j = r["job"]
        key = (j["experiment"], j["controller"])
        if r.get("fly_accepted") is False:  # never flown: the rig, not the controller
            refused.setdefault(key, {})[str(j["rig_seed"])] = str(r.get("fly_refused"))
            continue
        by.setdefault(key, {})[int(j["rig_seed"])] = r["metrics"]
    out: dict[str, dict[str, Any]] = {}
    for exp in sorted({e for e, _ in by} | {e for e, _ in refused}):
        row: dict[str, Any] = {}
        for c in CONTROLLERS:
            ms = by.get((exp, c), {})
            ok = {k: m for k, m in ms.items() if _clean(m)}
            rms = [float(m["rms_position_cm"]) for m in ok.values()]
            row[c] = {"flights": len(ms), "successes": len(ok),
                      "success_rate": len(ok) / len(ms) if ms else math.nan,
                      "rms_mean_cm": float(np.mean(rms)) if rms else math.nan,
                      "rms_p90_cm": _percentile(rms, 90.0),
                      "means": {k: float(np.mean([float(m[k]) for m in ok.values()]))
                                for k in MEAN_KEYS if ok},
                      "failed_rigs": sorted(k for k in ms if k not in ok),
                      "not_flown": refused.get((exp, c), {}),
                      "failures": {str(k): _failure(m) for k, m in ms.items() if k not in ok}}
        nn = {k: m for k, m in by.get((exp, "nn"), {}).items() if _clean(m)}
        for other in ("expert", "baseline"):
            om = {k: m for k, m in by.get((exp, other), {}).items() if _clean(m)}
            common = sorted(set(nn) & set(om))
            if common:
                a = float(np.mean([nn[k]["rms_position_cm"] for k in common]))
                b = float(np.mean([om[k]["rms_position_cm"] for k in common]))
                row[f"nn_over_{other}"] = a / b
                row[f"nn_over_{other}_rigs"] = len(common)
            else:
                row[f"nn_over_{other}"] = math.nan
                row[f"nn_over_{other}_rigs"] = 0
        out[exp] = row
    return out


def _clean(m: dict[str, Any]) -> bool:
    """A success the controller flew itself: completed, landed upright, no fallback.

    hil.metrics counts a flight whose monitor handed over to the fallback after the
    maneuver as a success. Here it is a failure, as an operator would count it.
    """
    return bool(m.get("success")) and not m.get("fallback_engaged")


def _failure(m: dict[str, Any]) -> str:
    if m.get("crash"):
        return str(m["crash"])
    if m.get("fallback_engaged"):
        return f"tube exit ({m.get('tube_exits', 0)}), the fallback landed"
    if m.get("error"):
        return str(m["error"])
    return "did not complete"


def check_records(records: Sequence[dict[str, Any]]) -> None:
    """Raise hil.seeds.SeedLeak if any record was flown on a training rig or seed."""
    for r in records:
        check_heldout(r["job"]["rig_seed"], r["job"]["seed"])


def paper_checks(summary: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The paper's hardware figures (hil.results.PAPER_TARGETS) against the NN's held-out
    means: one row per target whose experiment was flown."""
    rows = []
    for t in PAPER_TARGETS:
        exp = (t.exp_id.removeprefix("lib_").removesuffix("_nn") if t.exp_id.startswith("lib_")
               else "repeated_saccade_" + t.exp_id.removeprefix("robust_").removesuffix("_nn"))
        nn = summary.get(exp, {}).get("nn")
        if nn is None:
            continue
        v = nn.get("means", {}).get(t.metric, math.nan)
        met = bool(v <= t.paper) if t.op == "<=" else bool(v >= t.paper)
        rows.append({"experiment": exp, "label": t.label, "metric": t.metric, "op": t.op,
                     "paper": t.paper, "unit": t.unit, "ours": v,
                     "met": met and math.isfinite(v)})
    return rows
