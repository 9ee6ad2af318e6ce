"""Held-out figures (rtmpc.evaluation.heldout, heldout_report) and training on drawn rigs."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flight_server.control import TubeConfig
from hil.results import heldout_section
from hil.seeds import HELDOUT_RIGS, TRAINING_RIGS, SeedLeak
from rtmpc.budgets import BUDGETS
from rtmpc.chain import budget_key, training_rigs
from rtmpc.evaluation.heldout import paper_checks, summarise
from rtmpc.evaluation.heldout_report import render_heldout
from rtmpc.evaluation.monitor import held_level, would_exit
from rtmpc.imitation import DaggerConfig
from rtmpc.imitation.dagger import dagger, rollout_rig


def _rec(exp: str, ctl: str, rig: int, rms: float, success: bool = True,
         fallback: bool = False) -> dict[str, Any]:
    m = {"success": success, "fallback_engaged": fallback, "rms_position_cm": rms,
         "rms_lateral_cm": rms, "rms_altitude_cm": rms / 2, "max_speed_cms": 200.0,
         "mean_speed_cms": 150.0, "tube_exits": int(fallback), "crash": None}
    return {"job": {"experiment": exp, "controller": ctl, "rig_seed": rig,
                    "seed": 100_000 + rig - 1000}, "metrics": m}


def test_a_handover_to_the_fallback_is_a_failure_and_ratios_use_common_rigs() -> None:
    recs = [_rec("saccade", "nn", 1000, 1.0), _rec("saccade", "nn", 1001, 2.0),
            _rec("saccade", "nn", 1002, 0.5, fallback=True),
            _rec("saccade", "expert", 1000, 1.0), _rec("saccade", "baseline", 1000, 0.5),
            _rec("saccade", "baseline", 1001, 1.5), _rec("saccade", "baseline", 1002, 9.0,
                                                         success=False)]
    s = summarise(recs)["saccade"]
    assert s["nn"]["successes"] == 2 and s["nn"]["flights"] == 3
    assert s["nn"]["failed_rigs"] == [1002]
    assert "fallback" in s["nn"]["failures"]["1002"]
    assert s["nn"]["rms_mean_cm"] == pytest.approx(1.5)
    assert s["nn_over_expert"] == pytest.approx(1.0) and s["nn_over_expert_rigs"] == 1
    assert s["nn_over_baseline"] == pytest.approx(1.5 / 1.0)  # rigs 1000 and 1001
    assert s["baseline"]["successes"] == 2


def test_the_report_names_every_miss_and_the_paper_rows() -> None:
    recs = [_rec("figure8", "nn", 1000 + k, 1.2) for k in range(19)]
    recs += [_rec("figure8", "nn", 1019, 1.0, fallback=True)]
    recs += [_rec("figure8", "baseline", 1000 + k, 1.0) for k in range(20)]
    recs += [_rec("figure8", "expert", 1000 + k, 1.0) for k in range(5)]
    summary = summarise(recs)
    doc = {"command": "rtmpc heldout --rigs 20", "summary": summary,
           "paper": paper_checks(summary)}
    text = render_heldout(doc)
    assert "19/20" in text and "success 95% < 98%" in text
    assert "NN/expert 1.200 > 1.10" in text and "NN/baseline 1.200 > 1" in text
    # columns: NN success, mean, p90, then the expert's, then the baseline's
    assert "| figure8 | 19/20 | 1.20 | 1.20 | 5/5 | 1.00 | 20/20 | 1.00 |" in text
    assert "| figure8 | rms_lateral_cm | <= 2.6 cm | 1.20 | met |" in text
    assert "| figure8 | nn | 1019 |" in text
    assert "Missed on 1 of 1 experiments: figure8." in text


def test_results_md_embeds_the_lockstep_breadth_and_the_real_process_group(
        tmp_path: Path) -> None:
    (tmp_path / "heldout.md").write_text("# Rigs it was not tuned on\n\nbody\n\n"
                                         "![p](heldout_rms.png)\n\n## sub\n")
    runs = [{"success": True, "fallback_engaged": False, "rms_position_cm": 1.0},
            {"success": True, "fallback_engaged": True, "rms_position_cm": 3.0},
            {"success": False, "error": "fly refused: robot is 7 cm from the start"}]
    entries = {"heldout_figure8_nn": {"metrics": {"runs": runs}}}
    text = "\n".join(heldout_section(entries, tmp_path))
    assert "## Rigs it was not tuned on" in text
    assert "| heldout_figure8_nn | 1/2 | 1.00 | 1.00 | 1 |" in text
    assert "![p](results/heldout_rms.png)" in text and "### sub" in text
    assert "Not flown: the server refused `fly`" in text
    # the flight handed to the fallback is named, with its rig and how tracking ended
    assert "- heldout_figure8_nn run 2: not completed by the controller" in text
    (tmp_path / "run2").mkdir()
    (tmp_path / "run2" / "diagnostics.json").write_text(json.dumps(
        {"rig_seed": 1006, "seed": 100006, "tracking_exit": "RECOVERY", "tracking_s": 2.447}))
    flown = {"heldout_figure8_nn": {"metrics": {"runs": runs[:2]}, "dir": tmp_path}}
    text = "\n".join(heldout_section(flown, tmp_path))
    assert "Not flown:" not in text
    assert ("- heldout_figure8_nn run 2 (rig 1006, emulator seed 100006): tracking ended in "
            "RECOVERY after 2.45 s") in text
    assert "run 1" not in text
    assert heldout_section({}, None) == []


def test_dagger_rollouts_fly_the_training_rigs_in_turn() -> None:
    cfg = DaggerConfig(iterations=3, rollouts=2, rigs=(4, 5, 6))
    got = [rollout_rig(cfg, i, r) for i in range(1, 4) for r in range(2)]
    assert got == [4, 5, 6, 4, 5, 6]
    assert rollout_rig(DaggerConfig(), 1, 0) is None


def test_a_budget_with_rigs_trains_on_training_rigs_and_keeps_old_hashes() -> None:
    full = BUDGETS["full"]
    # the configuration hash of earlier runs holds
    assert "rigs" not in budget_key(full) and "tube_family" not in budget_key(full)
    assert "anchored" not in budget_key(full) and "envelope_rigs" not in budget_key(full)
    assert "dagger_snags" not in budget_key(full) and "tube_snags" not in budget_key(full)
    assert budget_key(full) == {k: v for k, v in asdict(full).items()
                                if k not in ("rigs", "tube_family", "anchored", "envelope_rigs",
                                             "dagger_snags", "tube_snags")}
    assert budget_key(replace(full, envelope_rigs=32))["envelope_rigs"] == 32
    b = replace(full, rigs=4)
    assert budget_key(b)["rigs"] == 4
    assert budget_key(replace(full, tube_family=8))["tube_family"] == 8
    assert budget_key(replace(full, anchored=1))["anchored"] == 1
    assert training_rigs(b) == list(TRAINING_RIGS[:4]) and training_rigs(full) == [None]


def test_dagger_on_a_heldout_rig_is_refused() -> None:
    cfg = DaggerConfig(iterations=1, rigs=(HELDOUT_RIGS[0],))
    with pytest.raises(SeedLeak):
        dagger(None, None, None, lambda _w: None, None, (None, None), None,  # type: ignore[arg-type]
               cfg, None)  # type: ignore[arg-type]


def test_a_refused_fly_is_listed_apart_and_not_counted_against_the_controller() -> None:
    recs = [_rec("wind", "nn", 1000, 1.0), _rec("wind", "nn", 1001, 20.0, success=False)]
    recs[1]["fly_accepted"] = False
    recs[1]["fly_refused"] = "robot is 5.8 cm from the start"
    s = summarise(recs)["wind"]["nn"]
    assert s["flights"] == 1 and s["successes"] == 1
    assert s["not_flown"] == {"1001": "robot is 5.8 cm from the start"}
    text = render_heldout({"command": "x", "summary": summarise(recs), "paper": []})
    assert "1 rigs not flown" in text and "not flown: robot is 5.8 cm" in text


def test_a_recorded_flight_is_flown_again_when_its_policy_changes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """run_heldout keys its records on the artifacts' content, not on the names alone."""
    from rtmpc.evaluation import heldout
    from rtmpc.workspace import SerialExecutor

    (tmp_path / "refs").mkdir()
    (tmp_path / "pols").mkdir()
    (tmp_path / "refs" / "saccade.npz").write_bytes(b"reference")
    (tmp_path / "pols" / "saccade.npz").write_bytes(b"policy 1")
    flown: list[str] = []

    def fake(job: Any) -> dict[str, Any]:
        flown.append(job.key)
        return {"job": asdict(job), "artifacts": job.artifacts(), "metrics": {}}

    monkeypatch.setattr(heldout, "fly_job", fake)
    jobs = heldout.plan_jobs([("saccade", "saccade", "nominal")], rigs=2,
                             controllers=("nn", "baseline"), references=tmp_path / "refs",
                             policies=tmp_path / "pols")
    heldout.run_heldout(jobs, tmp_path / "out", SerialExecutor())
    assert len(flown) == 4
    flown.clear()
    heldout.run_heldout(jobs, tmp_path / "out", SerialExecutor())
    assert flown == []                                   # the same files: nothing again
    (tmp_path / "pols" / "saccade.npz").write_bytes(b"policy 2")
    heldout.run_heldout(jobs, tmp_path / "out", SerialExecutor())
    assert sorted(flown) == ["saccade-nn-r1000", "saccade-nn-r1001"]   # the NN's only
    flown.clear()
    rec = tmp_path / "out" / "flights" / "saccade-baseline-r1000.json"
    rec.write_text('{"job": {}, "metrics": {}}')          # a record without its artifacts
    heldout.run_heldout(jobs, tmp_path / "out", SerialExecutor())
    assert flown == ["saccade-baseline-r1000"]
    flown.clear()
    cfg = tmp_path / "cfg"
    cfg.mkdir()
    (cfg / "emulator.toml").write_text("controller = 'controller.toml'\n")
    (cfg / "controller.toml").write_text("[feedback]\n")
    jobs = [replace(j, config=str(cfg / "emulator.toml")) for j in jobs]
    heldout.run_heldout(jobs, tmp_path / "out", SerialExecutor())
    assert len(flown) == 4                                # another server configuration
    flown.clear()
    (cfg / "controller.toml").write_text("[feedback]\nthrust_gain_tau_s = 1.0\n")
    heldout.run_heldout(jobs, tmp_path / "out", SerialExecutor())
    assert len(flown) == 4                                # a file it names has changed
    flown.clear()
    monkeypatch.setattr(heldout, "code_digest", lambda paths: "another source tree")
    heldout.run_heldout(jobs, tmp_path / "out", SerialExecutor())
    assert len(flown) == 4                                # the code it runs has changed


def test_a_serial_run_writes_each_record_before_the_next_flight(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With the serial executor each record is on disk before the next flight starts, so a
    run stopped part-way (Ctrl-C, a crash) resumes where it stopped."""
    from rtmpc.evaluation import heldout
    from rtmpc.workspace import SerialExecutor

    (tmp_path / "refs").mkdir()
    (tmp_path / "pols").mkdir()
    (tmp_path / "refs" / "saccade.npz").write_bytes(b"reference")
    (tmp_path / "pols" / "saccade.npz").write_bytes(b"policy")
    flights = tmp_path / "out" / "flights"
    on_disk: list[list[str]] = []

    def fake(job: Any) -> dict[str, Any]:
        on_disk.append(sorted(f.name for f in flights.glob("*.json")))
        return {"job": asdict(job), "artifacts": job.artifacts(), "metrics": {}}

    monkeypatch.setattr(heldout, "fly_job", fake)
    jobs = heldout.plan_jobs([("saccade", "saccade", "nominal")], rigs=3, controllers=("nn",),
                             references=tmp_path / "refs", policies=tmp_path / "pols")
    heldout.run_heldout(jobs, tmp_path / "out", SerialExecutor())
    assert on_disk == [[], ["saccade-nn-r1000.json"],
                       ["saccade-nn-r1000.json", "saccade-nn-r1001.json"]]


def test_held_level_is_what_the_worst_component_holds_for_the_exit_time() -> None:
    """The monitor hands over when its worst component stays outside for exit_after_s: a
    short spike far outside counts less than a long stay just outside, whichever component
    is the worst at each tick, and an ignored component not at all."""
    t = np.arange(1000) * 1e-3
    half = np.ones(12)
    dev = np.full((1000, 12), 0.2)
    dev[100:120, 0] = 3.0          # 20 ms at 3 half-widths in px
    dev[500:530, 2] = 1.1          # 60 ms just outside: pz for 30 ms, then vx for 30 ms
    dev[530:560, 3] = 1.1
    assert held_level(t, dev, half, 0.05) == pytest.approx(1.1)
    assert held_level(t, dev, half, 0.015) == pytest.approx(3.0)
    assert held_level(t, dev, half, 0.05, ignore=("vx",)) == pytest.approx(0.2)
    assert held_level(t, dev, 2.0 * half, 0.05) == pytest.approx(0.55)


def test_would_exit_replays_the_monitors_rule_on_the_worst_component() -> None:
    """60 ms just outside (pz, then vx) is handed over by the single 50 ms dwell, not when
    shallow excursions are given 100 ms; 60 ms at 3 half-widths by both."""
    t = np.arange(1000) * 1e-3
    half = np.ones(12)
    dev = np.full((1000, 12), 0.2)
    dev[500:530, 2] = 1.1
    dev[530:560, 3] = 1.1
    single = TubeConfig(exit_after_s=0.05)
    graded = TubeConfig(exit_after_s=0.05, shallow_depth=1.5, shallow_exit_after_s=0.1)
    assert would_exit(t, dev, half, single) and not would_exit(t, dev, half, graded)
    assert not would_exit(t, dev, half, replace(single, ignore=("vx",)))
    dev[800:860, 0] = 3.0
    assert would_exit(t, dev, half, graded)


def test_a_miss_just_below_the_target_does_not_read_as_equal_to_it() -> None:
    recs = [_rec("flip", "nn", 1000 + k, 1.0) for k in range(39)]
    recs += [_rec("flip", "nn", 1039, 1.0, fallback=True)]
    summary = summarise(recs)
    text = render_heldout({"command": "rtmpc heldout --rigs 40", "summary": summary,
                           "paper": paper_checks(summary)})
    assert "| flip | 39/40 |" in text and "success 97.5% < 98.0%" in text
