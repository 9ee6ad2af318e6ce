"""Scenario files: loading, inheritance, validation."""

from __future__ import annotations

from pathlib import Path

import pytest

from flight_server.estimator import load_ukf_config
from plant_emulator import DEFAULT_SCENARIOS_DIR, load_scenario
from protocol import ConfigError

SHIPPED = ["nominal", "mapping_error_33", "wind_160", "mapping_error_33_wind_160", "ideal",
           "model_error", "latency_plus_10ms"]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenarios_load(name: str) -> None:
    sc = load_scenario(name)
    assert sc.name == name
    assert sc.substep <= sc.actuator.delay or sc.actuator.delay == 0.0


def test_nominal_carries_the_imperfections_of_the_issue() -> None:
    sc = load_scenario("nominal")
    # the issue's ~0.2 mm, ~0.3 deg and ~3 ms, as flown: a little above the lab's static figures
    assert 0.0002 <= sc.vicon.position_noise <= 0.0003
    assert 0.3 <= sc.vicon.attitude_noise * 180 / 3.141592653589793 <= 0.4
    assert 0.003 <= sc.vicon.latency <= 0.004
    assert sc.vicon.rate_hz == 400.0 and sc.vicon.jitter > 0.0
    assert 0.002 <= sc.actuator.delay <= 0.005
    assert 80.0 <= sc.actuator.cutoff_hz <= 100.0
    assert max(abs(e) for e in sc.actuator.mapping_error) <= 0.05
    assert len(set(sc.actuator.mapping_error)) == 4
    assert max(sc.disturbance.force_max) > 0.0 and max(sc.disturbance.torque_max) > 0.0


def test_latency_scenario_is_nominal_with_10_ms_more_delay() -> None:
    nom, slow = load_scenario("nominal"), load_scenario("latency_plus_10ms")
    assert slow.actuator.delay == pytest.approx(nom.actuator.delay + 0.010)
    assert slow.actuator.cutoff_hz == nom.actuator.cutoff_hz
    assert slow.vicon == nom.vicon and slow.dac == nom.dac and slow.tether == nom.tether


def test_paper_scenarios() -> None:
    me = load_scenario("mapping_error_33")
    assert max(abs(e) for e in me.actuator.mapping_error) == pytest.approx(0.33)
    assert len(set(me.actuator.mapping_error)) == 4
    w = load_scenario("wind_160")
    assert w.wind.speed == pytest.approx(1.6) and w.wind.azimuth_deg == pytest.approx(45.0)
    both = load_scenario("mapping_error_33_wind_160")
    assert both.actuator == me.actuator and both.wind == w.wind
    # inherited tables untouched
    assert w.vicon == load_scenario("nominal").vicon


def _write(tmp: Path, name: str, text: str) -> Path:
    p = tmp / f"{name}.toml"
    p.write_text(text)
    return p


def test_extends_by_path_and_override(tmp_path: Path) -> None:
    nominal = DEFAULT_SCENARIOS_DIR / "nominal.toml"
    p = _write(tmp_path, "mine", f'extends = "{nominal}"\nname = "mine"\n'
               "[vicon]\ndrop = 0.1\n")
    sc = load_scenario(str(p))
    assert sc.vicon.drop == pytest.approx(0.1)
    assert sc.vicon.duplicate == load_scenario("nominal").vicon.duplicate


def test_a_bare_extends_outside_the_scenarios_folder_finds_the_shipped_parent(
        tmp_path: Path) -> None:
    """`extends = "nominal"` in a file written anywhere (an identified rig): nominal.toml
    beside it wins, else the shipped configs/scenarios/nominal.toml."""
    p = _write(tmp_path, "myrig", 'extends = "nominal"\nname = "myrig"\n[vicon]\ndrop = 0.1\n')
    sc = load_scenario(str(p))
    assert sc.name == "myrig" and sc.vicon.drop == pytest.approx(0.1)
    assert sc.vicon.duplicate == load_scenario("nominal").vicon.duplicate
    nominal = (DEFAULT_SCENARIOS_DIR / "nominal.toml").read_text()
    _write(tmp_path, "nominal", nominal.replace('name = "nominal"', 'name = "local"')
           .replace("duplicate = ", "duplicate = 0.25 # ", 1))
    assert load_scenario(str(p)).vicon.duplicate == pytest.approx(0.25)
    with pytest.raises(ConfigError, match="no_such_parent"):
        load_scenario(str(_write(tmp_path, "orphan", 'extends = "no_such_parent"\n'
                                 'name = "orphan"\n')))


def test_unknown_key_is_refused(tmp_path: Path) -> None:
    nominal = DEFAULT_SCENARIOS_DIR / "nominal.toml"
    p = _write(tmp_path, "typo", f'extends = "{nominal}"\nname = "typo"\n[vicon]\ndorp = 0.1\n')
    with pytest.raises(ConfigError, match="dorp"):
        load_scenario(str(p))


def test_bad_value_names_key(tmp_path: Path) -> None:
    nominal = DEFAULT_SCENARIOS_DIR / "nominal.toml"
    p = _write(tmp_path, "bad", f'extends = "{nominal}"\nname = "bad"\n[vicon]\ndrop = 1.5\n')
    with pytest.raises(ConfigError, match=r"vicon\.drop"):
        load_scenario(str(p))


def test_missing_key_is_refused(tmp_path: Path) -> None:
    p = _write(tmp_path, "bare", 'name = "bare"\n[sim]\nsubstep = 0.001\n')
    with pytest.raises(ConfigError, match="missing"):
        load_scenario(str(p))


def test_circular_extends(tmp_path: Path) -> None:
    _write(tmp_path, "a", 'extends = "b"\nname = "a"\n')
    _write(tmp_path, "b", 'extends = "a"\nname = "b"\n')
    with pytest.raises(ConfigError, match="circular"):
        load_scenario("a", tmp_path)


def test_the_estimator_is_configured_like_a_lab_not_from_the_emulators_truth() -> None:
    """configs/estimator.toml holds what a lab measured, with error: the nominal rig's true
    latency and noise differ from it by a realistic amount (10-40 %), so no flight result
    rests on an estimator that knows the plant's sensor exactly."""
    sc = load_scenario("nominal")
    ukf = load_ukf_config()
    for true, assumed in ((sc.vicon.latency, ukf.latency_s),
                          (sc.vicon.position_noise, ukf.r_position_std),
                          (sc.vicon.attitude_noise, ukf.r_attitude_std)):
        assert 0.10 <= abs(true - assumed) / assumed <= 0.40, (true, assumed)
