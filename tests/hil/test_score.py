"""hil score: a recorded lockstep flight scored from its server log's mocap poses agrees with
the truth-based metrics, writes metrics.json and the plots, and reads no truth."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from hil.commands import score as score_cmd
from hil.evaluate import Flight
from hil.metrics import METRIC_KEYS
from hil.recorded import fly_recorded
from hil.run import load_library_reference
from hil.score import frame_line, score_log
from protocol import REPO, read_flight_log
from tests.support.opens import record_opens

LATENCY = 0.003  # configs/estimator.toml latency_s


@pytest.fixture(scope="module")
def flown(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Flight]:
    """The saccade by the baseline on a held-out rig, with its server flight log."""
    path = tmp_path_factory.mktemp("score") / "flight.mcap"
    f = fly_recorded(load_library_reference("saccade"), path, seed=100_007, rig_seed=1007)
    return path, f


def test_frame_line_removes_jitter_and_stalls() -> None:
    rng = np.random.default_rng(3)
    frames = np.arange(1000, 3000)
    t = 2.0 + 0.0025 * (frames - 1000) + 0.0035 + rng.normal(0.0, 1e-4, frames.size)
    t[500:504] += 0.008  # a stall holds four frames back
    a, period, keep = frame_line(frames, t)
    assert period == pytest.approx(0.0025, rel=1e-5)
    assert a + period * 1000 == pytest.approx(2.0035, abs=2e-5)
    assert not keep[500:504].any()


def test_the_log_holds_the_poses_and_commands(flown: tuple[Path, Flight]) -> None:
    path, f = flown
    log = read_flight_log(path)
    assert len(log) == len(f.result.rows)
    # the rigs' Vicon runs at 300-500 Hz
    assert log.mocap["p"].shape[1] == 3 and len(log.mocap["t"]) > 250 * f.result.t[-1]
    assert len(np.unique(log.dac["cycle"])) > 300 * (f.result.t[-1] - 1.0)
    assert not any("truth" in k or k.startswith("x") for k in log.ticks)


def test_score_agrees_with_the_truth_metrics(flown: tuple[Path, Flight]) -> None:
    path, f = flown
    ref = load_library_reference("saccade")
    s = score_log(path, ref, LATENCY)
    truth, mocap = f.metrics, s.metrics
    assert truth["success"] and mocap["success"]
    for k in ("rms_lateral_cm", "rms_altitude_cm", "rms_position_cm"):
        assert abs(mocap[k] - truth[k]) < 0.15, k
    assert mocap["max_speed_cms"] == pytest.approx(truth["max_speed_cms"], rel=0.05)
    assert mocap["max_body_angle_deg"] == pytest.approx(truth["max_body_angle_deg"], abs=2.0)
    assert s.t_start == pytest.approx(f.t_start, abs=1e-9)


def test_hil_score_writes_metrics_and_plots_and_reads_no_truth(
        flown: tuple[Path, Flight], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path, _ = flown
    (path.parent / "truth.mcap").write_bytes(b"not to be read")
    opened = record_opens(monkeypatch)
    out = tmp_path / "scored"
    ns = argparse.Namespace(log=path, trajectory="saccade", out=out, scenario="lab",
                            estimator_config=REPO / "configs" / "estimator.toml")
    assert score_cmd.run(ns) == 0
    monkeypatch.undo()
    scenarios = str(REPO / "configs" / "scenarios")
    assert str(path) in opened
    assert not [p for p in opened if "truth" in p or p.startswith(scenarios)]
    m = json.loads((out / "metrics.json").read_text())
    assert set(METRIC_KEYS) <= set(m) and m["source"] == "mocap" and m["success"]
    assert (out / "flight.png").stat().st_size > 0 and (out / "path.png").stat().st_size > 0


def test_a_log_without_poses_cannot_be_scored(tmp_path: Path) -> None:
    from protocol import FlightLogWriter

    p = tmp_path / "old.mcap"
    w = FlightLogWriter(p, threaded=False)
    for i in range(10):
        w.log_tick(i * 1e-3, {"mode": "TRACKING(saccade)", "t_traj": i * 1e-3})
    w.close()
    with pytest.raises(ValueError, match="no /mocap poses"):
        score_log(p, load_library_reference("saccade"), LATENCY)
