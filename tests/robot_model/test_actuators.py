"""Force-to-voltage maps f2v_i and their inverses (Supplement: voltage mapping, saturation)."""

from __future__ import annotations

import numpy as np
import pytest

from protocol import ConfigError
from robot_model import (
    ActuatorBank,
    DacParams,
    ForceVoltageMap,
    drive_waveform,
    load_actuators,
    load_robot_params,
)

BANK, DAC = load_actuators()
QUAD = ForceVoltageMap("quadratic", v0=500.0, gain=2.3e-9, v_max=1900.0)
TABLE = ForceVoltageMap("table", volts=(0.0, 500.0, 700.0, 900.0, 1100.0, 1300.0, 1500.0),
                        forces=(0.0, 0.0, 1e-4, 4e-4, 4e-4, 2e-3, 3e-3), v_max=1500.0)
MAPS = {"quadratic": QUAD, "table": TABLE, **{f"config{i}": m for i, m in enumerate(BANK.maps)}}


@pytest.mark.parametrize("name", sorted(MAPS))
def test_inverse_round_trip_on_forces(rng: np.random.Generator, name: str) -> None:
    m = MAPS[name]
    f = np.concatenate((rng.uniform(0, m.f_max, 2000), [1e-12, 1e-7, m.f_max]))
    v = m.voltage(f)
    assert np.all((v > 0) & (v <= m.v_max))
    np.testing.assert_allclose(m.force(v), f, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("name", sorted(MAPS))
def test_inverse_round_trip_on_voltages(rng: np.random.Generator, name: str) -> None:
    m = MAPS[name]
    v = rng.uniform(0, m.v_max, 2000)
    f = m.force(v)
    strictly = np.diff(m.force(np.stack((v - 1e-3, v + 1e-3))), axis=0)[0] > 0
    assert strictly.sum() > 1000
    np.testing.assert_allclose(m.voltage(f[strictly]), v[strictly], rtol=1e-9)
    # where force is flat the voltage differs, but it produces the same force
    np.testing.assert_allclose(m.force(m.voltage(f)), f, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("name", sorted(MAPS))
def test_monotone(name: str) -> None:
    m = MAPS[name]
    v = np.linspace(-100.0, m.v_max + 500.0, 20_001)
    f = m.force(v)
    assert np.all(np.diff(f) >= 0)
    assert np.all(f >= 0)
    fs = np.linspace(-1e-3, 2 * m.f_max, 20_001)
    assert np.all(np.diff(m.voltage(fs)) >= 0)


@pytest.mark.parametrize("name", sorted(MAPS))
def test_v_max_clamp(name: str) -> None:
    m = MAPS[name]
    big = np.array([m.f_max * (1 + 1e-9), 2 * m.f_max, 1.0, np.inf])
    np.testing.assert_array_equal(m.voltage(big), m.v_max)
    np.testing.assert_array_equal(m.force(np.array([m.v_max, m.v_max + 1, 1e6])), m.f_max)
    np.testing.assert_array_equal(m.voltage(np.array([0.0, -1e-3, -np.inf])), 0.0)
    assert m.v_max <= DAC.v_limit


def test_quadratic_formula() -> None:
    v = np.array([0.0, 400.0, 500.0, 1000.0, 1900.0])
    np.testing.assert_allclose(QUAD.force(v), [0, 0, 0, 2.3e-9 * 500**2, 2.3e-9 * 1400**2])
    assert QUAD.f_max == pytest.approx(2.3e-9 * 1400**2)
    assert QUAD.voltage(np.array(2.3e-9 * 900**2)) == pytest.approx(1400.0)


def test_table_is_piecewise_linear_and_capped_where_force_stops_increasing() -> None:
    assert TABLE.force(np.array(600.0)) == pytest.approx(0.5e-4)
    assert TABLE.force(np.array(1000.0)) == pytest.approx(4e-4)  # flat run
    m = ForceVoltageMap("table", volts=(0.0, 1000.0, 1500.0, 1800.0), forces=(0.0, 1e-3, 2e-3,
                                                                          2e-3), v_max=1900.0)
    assert m.v_max == 1500.0  # the derivative vanishes beyond 1500 V
    assert m.f_max == pytest.approx(2e-3)


def test_table_capped_between_points_keeps_the_interpolated_range() -> None:
    m = ForceVoltageMap("table", volts=(0.0, 1000.0, 2000.0), forces=(0.0, 1e-3, 2e-3),
                        v_max=1500.0)
    assert m.v_max == 1500.0
    assert m.f_max == pytest.approx(1.5e-3)
    assert m.voltage(np.array(1.2e-3)) == pytest.approx(1200.0)


@pytest.mark.parametrize(("volts", "forces", "v_max"), [
    ((0.0,), (0.0,), 1000.0),
    ((0.0, 500.0, 400.0), (0.0, 1e-3, 2e-3), 1000.0),     # volts not increasing
    ((0.0, 500.0, 1000.0), (0.0, 2e-3, 1e-3), 1000.0),    # forces decreasing
    ((0.0, 500.0), (-1e-3, 1e-3), 1000.0),                # negative force
    ((0.0, 500.0, 1000.0), (0.0, 0.0, 0.0), 1000.0),      # no lift at all
    ((100.0, 500.0), (0.0, 1e-3), 50.0),                  # v_max below the table
    ((0.0, 500.0), (0.0, 1e-3, 2e-3), 1000.0),            # lengths differ
])
def test_bad_tables_are_refused(volts: tuple, forces: tuple, v_max: float) -> None:
    with pytest.raises(ConfigError):
        ForceVoltageMap("table", volts=volts, forces=forces, v_max=v_max)


@pytest.mark.parametrize(("v0", "gain", "v_max"), [(500.0, 0.0, 1900.0), (1900.0, 1e-9, 1900.0),
                                                   (-1.0, 1e-9, 1900.0)])
def test_bad_quadratics_are_refused(v0: float, gain: float, v_max: float) -> None:
    with pytest.raises(ConfigError):
        ForceVoltageMap("quadratic", v0=v0, gain=gain, v_max=v_max)


def test_unknown_kind_refused() -> None:
    with pytest.raises(ConfigError, match="kind"):
        ForceVoltageMap("cubic")


@pytest.mark.parametrize("name", ["quadratic", "table"])
@pytest.mark.parametrize("factor", [0.67, 0.95, 1.05, 1.33])
def test_scaled_maps(rng: np.random.Generator, name: str, factor: float) -> None:
    m = MAPS[name]
    s = m.scaled(factor)
    assert s.v_max == m.v_max
    v = rng.uniform(0, m.v_max, 500)
    np.testing.assert_allclose(s.force(v), factor * m.force(v), rtol=1e-12)
    f = rng.uniform(0, m.f_max, 500)
    np.testing.assert_allclose(s.voltage(factor * f), m.voltage(f), rtol=1e-9)
    assert s.f_max == pytest.approx(factor * m.f_max)
    with pytest.raises(ConfigError):
        m.scaled(0.0)


def test_bank_is_vectorized_per_module(rng: np.random.Generator) -> None:
    f = rng.uniform(0, 4e-3, (7, 5, 4))
    v = BANK.voltages(f)
    assert v.shape == f.shape
    for i, m in enumerate(BANK.maps):
        np.testing.assert_array_equal(v[..., i], m.voltage(f[..., i]))
        np.testing.assert_array_equal(BANK.forces(v)[..., i], m.force(v[..., i]))
    np.testing.assert_array_equal(BANK.v_max, [m.v_max for m in BANK.maps])
    np.testing.assert_array_equal(BANK.f_max, [m.f_max for m in BANK.maps])
    s = BANK.scaled((1.0, 0.9, 1.1, 1.2))
    assert isinstance(s, ActuatorBank)
    np.testing.assert_allclose(s.f_max, BANK.f_max * [1.0, 0.9, 1.1, 1.2], rtol=1e-12)
    with pytest.raises(ConfigError):
        BANK.scaled((1.0, 1.0, 1.0))


def test_configured_modules_can_fly_the_paper_maneuvers() -> None:
    """Hover needs m g / 4 per module; saccades about 1.6 m g; each module must exceed that."""
    weight = load_robot_params().weight
    assert np.all(BANK.f_max > 1.6 * weight / 4)
    assert np.all(BANK.f_max < 4 * weight / 4)  # lift-to-weight well below 4: plausible DEA
    hover_v = BANK.voltages(np.full(4, weight / 4))
    assert np.all((hover_v > 1000.0) & (hover_v < BANK.v_max))


def test_drive_waveform_and_dac_params() -> None:
    f = DAC.flap_frequency
    assert f == 330.0 and DAC.period == pytest.approx(1 / 330.0)
    assert DAC.v_limit == pytest.approx(2000.0)
    t = np.array([0.0, 0.25, 0.5, 0.75]) / f
    np.testing.assert_allclose(drive_waveform(np.array(1500.0), t, f),
                               [1500.0 / np.sqrt(2), 1500.0, 1500.0 / np.sqrt(2), 0.0], atol=1e-9)
    tt = np.linspace(0.0, 1 / f, 10_001)[:-1]
    v = drive_waveform(np.array(1000.0), tt, f)
    assert np.max(v) == pytest.approx(1000.0) and np.min(v) >= 0.0
    assert np.mean(v**2) == pytest.approx(1000.0**2 / 2, rel=1e-6)
    assert DacParams().v_limit == DAC.v_limit
