"""A loop 13.6 ms slower than nominal's, flown in lockstep with and without the server's
prediction over the excess delay ([core] predict_ahead_ms, set as `rtmpc identify` sets it)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from hil.evaluate import fly
from hil.runconfig import write_run_config
from plant_emulator import load_scenario
from protocol import REPO, load_policy, load_reference
from rtmpc.identify import server_core_for

RIG = 30        # a training rig of latency_plus_10ms's family: actuator delay 16.1 ms
SEED = 500


@pytest.mark.parametrize("controller", ["baseline", "nn"])
def test_the_prediction_lets_the_shipped_controllers_fly_a_slow_rig(tmp_path: Path,
                                                                    controller: str) -> None:
    """The baseline's default gains and the shipped saccade policy tip the robot over on this
    rig; with the prediction the same controllers fly the saccade (the held-out figures:
    docs/results/retrain_latency_plus_10ms.md)."""
    delay = load_scenario("latency_plus_10ms", rig_seed=RIG).actuator.delay
    core = server_core_for(delay)
    assert core["predict_ahead_ms"] > 13.0
    ref = load_reference(REPO / "references" / "saccade.npz")
    pol = load_policy(REPO / "policies" / "saccade.npz")
    flights = {}
    for label, keys in (("default", {}), ("predicted", core)):
        cfg = write_run_config(tmp_path / label, core=keys).config
        flights[label] = fly(ref, policy=pol, scenario="latency_plus_10ms", seed=SEED,
                             rig_seed=RIG, flown_by=controller, config=cfg).metrics
    pred, default = flights["predicted"], flights["default"]
    assert pred["success"] and not pred.get("fallback_engaged")
    assert pred["rms_position_cm"] < 1.5
    assert not default["success"] or not math.isfinite(default["rms_position_cm"])
