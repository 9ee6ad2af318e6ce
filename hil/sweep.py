"""`hil sweep`: the paper's experiments as HIL runs, resumable, then docs/RESULTS.md.

Experiments (ids are the folder names under the sweep directory):
- rate_<Hz>_<ctrl>: the saccade at feedback rates 1000/500/330/200/100/50 Hz;
- delay_rate_<Hz>_<ctrl>: the same on DELAY_SCENARIO, the rig with 10 ms more loop delay
  (where the cliff of our loop lies at 50 Hz, as the paper's robot's did);
- hidden_<n>: the saccade with 8/16/32/64/128 hidden neurons (nn only);
- robust_<scenario>_<ctrl>: the repeated saccade under mapping_error_33 and wind_160;
- lib_<trajectory>_<ctrl>: every trajectory of the paper under nominal, nn and baseline;
- wing_<trajectory>_nn: every library trajectory with a shipped policy (hover too) on the
  wing-resolved plant (WING_SCENARIO), WING_REPEATS flights on held-out emulator seeds, the
  shipped policies and the server's maps as configured (no retraining, no recalibration);
- heldout_<experiment>_<ctrl>: HELDOUT_EXPERIMENTS on HELDOUT_REPEATS held-out rigs, one rig
  and one emulator seed per repeat from hil.seeds (rigs no training step saw). The breadth of
  the held-out evaluation (every experiment, the expert beside) is `rtmpc heldout`, in lockstep.
An experiment whose metrics.json exists is skipped unless forced, so an interrupted sweep
resumes where it stopped; one that needs a policy artifact that does not exist is recorded
as not flown (DIR/skipped.json) and RESULTS.md says so.
"""

from __future__ import annotations

import fnmatch
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from hil.run import Experiment, run_experiment
from hil.seeds import HELDOUT_SEEDS, heldout_flights
from protocol import REPO

Progress = Callable[[str], None]
DEFAULT_SWEEP = REPO / "runs" / "hil" / "sweep"
"""The sweep directory of `hil sweep` and `hil results`: one folder per experiment."""
RATES = (1000, 500, 330, 200, 100, 50)
HIDDEN = (8, 16, 32, 64, 128)
DELAY_SCENARIO = "latency_plus_10ms"
ROBUST_SCENARIOS = ("mapping_error_33", "wind_160")
LIBRARY = ("saccade", "repeated_saccade", "x_shape", "plus_shape", "figure8", "circle",
           "flip", "flips_10")
"""The paper's trajectories (hover, the 30 s station keeping, is not one of its results)."""


@dataclass(frozen=True)
class SweepItem:
    """id: folder name; group: rate | delay_rate | hidden | robust | library | heldout | wing;
    exp: what to fly."""

    id: str
    group: str
    exp: Experiment


def sweep_items(repeats: int = 5, controllers: Sequence[str] = ("nn",),
                seed: int = 1) -> list[SweepItem]:
    """Every experiment of the sweep. controllers: who flies the rate and robustness
    experiments (the library is always flown by both, the hidden sweep by the NN)."""
    items: list[SweepItem] = []
    for c in controllers:
        for r in RATES:
            items.append(SweepItem(f"rate_{r}_{c}", "rate",
                                   Experiment("saccade", "nominal", c, r)))
    for c in controllers:
        for r in RATES:
            items.append(SweepItem(f"delay_rate_{r}_{c}", "delay_rate",
                                   Experiment("saccade", DELAY_SCENARIO, c, r)))
    for n in HIDDEN:
        items.append(SweepItem(f"hidden_{n}", "hidden",
                               Experiment("saccade", "nominal", "nn", hidden=n)))
    for c in controllers:
        for sc in ROBUST_SCENARIOS:
            items.append(SweepItem(f"robust_{sc}_{c}", "robust",
                                   Experiment("repeated_saccade", sc, c)))
    for traj in LIBRARY:
        for c in ("nn", "baseline"):
            items.append(SweepItem(f"lib_{traj}_{c}", "library",
                                   Experiment(traj, "nominal", c)))
    items = [replace(it, exp=replace(it.exp, repeats=repeats, seed=seed)) for it in items]
    return items + heldout_items(controllers) + wing_items()


WING_SCENARIO = "wing_resolved"
WING_LIBRARY = ("hover", *LIBRARY)
"""The wing group's trajectories: the library and the hover (each has a shipped policy)."""
WING_REPEATS = 10
WING_SEED = 152_000
"""First emulator seed of the wing group (held out: hil.seeds.HELDOUT_SEEDS)."""


def wing_items(repeats: int = WING_REPEATS) -> list[SweepItem]:
    """The wing group: the shipped NN on the wing-resolved plant, repeat k seed WING_SEED + k."""
    check_heldout_seeds(range(WING_SEED, WING_SEED + repeats))
    return [SweepItem(f"wing_{traj}_nn", "wing",
                      Experiment(traj, WING_SCENARIO, "nn", repeats=repeats, seed=WING_SEED))
            for traj in WING_LIBRARY]


HELDOUT_EXPERIMENTS: tuple[tuple[str, str, str], ...] = (
    ("repeated_saccade_mapping_error_33", "repeated_saccade", "mapping_error_33"),
    ("repeated_saccade_wind_160", "repeated_saccade", "wind_160"),
    ("figure8", "figure8", "nominal"),
)
"""(id, trajectory, scenario) flown through the real processes on held-out rigs."""
HELDOUT_REPEATS = 20
"""Held-out rigs per experiment through the real processes (one flight each)."""


def heldout_items(controllers: Sequence[str] = ("nn",),
                  repeats: int = HELDOUT_REPEATS) -> list[SweepItem]:
    """The held-out group: repeat k flies held-out rig k with held-out emulator seed k."""
    first = heldout_flights(repeats)[0]  # checks every repeat's rig and seed is held out
    return [SweepItem(f"heldout_{eid}_{c}", "heldout",
                      Experiment(traj, sc, c, repeats=repeats, seed=first.seed,
                                 rig_seed=first.rig_seed))
            for eid, traj, sc in HELDOUT_EXPERIMENTS for c in controllers]


def check_heldout_seeds(seeds: range) -> None:
    """ValueError unless every emulator seed is a held-out one."""
    if seeds.start not in HELDOUT_SEEDS or seeds.stop - 1 not in HELDOUT_SEEDS:
        raise ValueError(f"emulator seeds {seeds.start}-{seeds.stop - 1} are not held out")


def select(items: list[SweepItem], only: Sequence[str] | None) -> list[SweepItem]:
    """Items whose id or group matches one of the patterns (fnmatch; a bare word also
    matches as a prefix: `rate` = `rate*`)."""
    if not only:
        return items

    def hit(it: SweepItem, pat: str) -> bool:
        if it.group == pat:
            return True
        if not any(ch in pat for ch in "*?["):
            pat += "*"
        return fnmatch.fnmatchcase(it.id, pat)

    return [it for it in items if any(hit(it, p) for p in only)]


def run_sweep(out: Path, items: list[SweepItem], *, force: bool = False,
              progress: Progress | None = None, command: str = "") -> dict[str, str]:
    """Fly every item not yet done. Returns id -> "done" | "skipped: ..." | "flown"."""
    say = progress or (lambda s: None)
    status: dict[str, str] = {}
    for k, it in enumerate(items):
        d = out / it.id
        if (d / "metrics.json").exists() and not force:
            status[it.id] = "done"
            say(f"({k + 1}/{len(items)}) {it.id}: done already (--force to fly again)")
            continue
        say(f"({k + 1}/{len(items)}) {it.id}: {it.exp.trajectory} / {it.exp.scenario} / "
            f"{it.exp.controller}" + (f" @ {it.exp.rate_hz} Hz" if it.exp.rate_hz else "")
            + (f", {it.exp.hidden} neurons" if it.exp.hidden else ""))
        try:
            run_experiment(it.exp, d, say, command)
        except FileNotFoundError as exc:
            d.mkdir(parents=True, exist_ok=True)
            (d / "skipped.json").write_text(json.dumps({"reason": str(exc)}) + "\n")
            status[it.id] = f"skipped: {exc}"
            say(f"  skipped: {exc}")
            continue
        (d / "skipped.json").unlink(missing_ok=True)
        status[it.id] = "flown"
    return status

