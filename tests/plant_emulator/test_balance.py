"""The emulated force balance (plant_emulator.balance, `hil balance`)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from plant_emulator import load_scenario
from plant_emulator.actuation.amplifier import AmplifierChain
from plant_emulator.balance import balance_lifts, calibration_toml
from protocol import REPO
from robot_model import load_actuators

BANK, DAC = load_actuators(REPO / "configs" / "actuators.toml")


def test_the_averaged_plants_balance_reads_its_true_maps_through_the_amplifiers() -> None:
    sc = load_scenario("nominal")
    volts = [0.0, 800.0, 1400.0, 1850.0]
    lifts = balance_lifts(sc, BANK, DAC, volts)
    chain = AmplifierChain(sc.amplifier, DAC.amplifier_gain, DAC.dac_full_scale)
    true = BANK.scaled(tuple(1.0 + e for e in sc.actuator.mapping_error))
    for v, row in zip(volts, lifts, strict=True):
        want = true.forces(np.asarray(chain.voltages([v] * 4)))
        np.testing.assert_allclose(row, want, rtol=1e-12, atol=0.0)
    assert np.all(lifts[0] == 0.0) and np.all(lifts[2] > 1.5e-3)


def test_the_wing_plants_balance_is_its_own_lift_curve(tmp_path: Path) -> None:
    """Monotone in the amplitude, module 3 (stroke +2.5 %) above module 4 (-2.5 %) by about
    the square of their stroke ratio, and written as tables the server loads back exactly."""
    sc = load_scenario("wing_resolved")
    volts = [0.0, 500.0, 1000.0, 1400.0, 1900.0]
    lifts = balance_lifts(sc, BANK, DAC, volts)
    assert np.all(np.diff(lifts, axis=0) > 0.0)
    assert sc.wing is not None
    e = sc.wing.drive.stroke_gain_error
    ratio = float(lifts[3, 2] / lifts[3, 3])
    assert ratio == pytest.approx(((1 + e[2]) / (1 + e[3])) ** 2, rel=0.05)
    # it is not the configured f2v map: more lift low, less at the top
    assert lifts[2, 0] > 1.1 * float(BANK.maps[0].force(np.array(1000.0)))
    assert lifts[4, 0] < 0.9 * float(BANK.maps[0].force(np.array(1900.0)))
    path = tmp_path / "cal.toml"
    path.write_text(calibration_toml(volts, lifts, BANK, DAC, "test"))
    bank, dac = load_actuators(path)
    assert dac == DAC
    for i, m in enumerate(bank.maps):
        for k, v in enumerate(volts):
            if v <= m.v_max:
                assert float(m.force(np.array(v))) == pytest.approx(lifts[k, i], rel=1e-6)


def test_hil_balance_writes_a_calibration_the_server_flies(tmp_path: Path) -> None:
    from flight_server.core import build_core
    from hil.commands import balance
    from hil.runconfig import write_run_config

    out = tmp_path / "wing.toml"
    ns = argparse.Namespace(scenario="wing_resolved", rig_seed=None, out=out,
                            actuators_config=REPO / "configs" / "actuators.toml", plot=None)
    assert balance.run(ns) == 0
    core = build_core(write_run_config(tmp_path / "run", actuators=out).config)
    assert all(m.kind == "table" for m in core.bank.maps)
    ns.scenario = "no_such_scenario"
    assert balance.run(ns) == 2


def test_the_shipped_wing_calibration_is_what_the_balance_measures_today() -> None:
    """configs/actuators_wing_resolved.toml is `hil balance --scenario wing_resolved`'s output:
    regenerate it when the wing plant changes."""
    from plant_emulator.balance import DEFAULT_VOLTS

    sc = load_scenario("wing_resolved")
    text = calibration_toml(list(DEFAULT_VOLTS), balance_lifts(sc, BANK, DAC), BANK, DAC,
                            "scenario wing_resolved")
    assert (REPO / "configs" / "actuators_wing_resolved.toml").read_text() == text
