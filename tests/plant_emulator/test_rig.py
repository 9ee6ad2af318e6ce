"""Rig families (plant_emulator.rig): declared in scenarios, drawn by rig seed, validated."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from plant_emulator.rig import draw_rig, family_from_dict
from plant_emulator.scenario import DEFAULT_SCENARIOS_DIR, load_scenario
from protocol import ConfigError

NOMINAL = load_scenario("nominal")


def test_nominal_declares_every_physical_family_member_with_a_reason() -> None:
    names = set(NOMINAL.family.names())
    for required in ("plant.mass_scale", "plant.inertia_scale", "plant.arm_scale",
                     "actuator.mapping_error", "actuator.cutoff_hz", "actuator.delay",
                     "amplifier.gain_error", "amplifier.offset", "aero.rate_damping",
                     "vicon.rate_hz", "vicon.latency", "vicon.jitter", "vicon.position_noise",
                     "vicon.attitude_noise", "vicon.drop", "tether.length", "ground.friction"):
        assert required in names
    assert all(len(v.why) > 20 for v in NOMINAL.family.variations)


def test_no_rig_seed_is_the_rig_as_written() -> None:
    assert NOMINAL.rig is None
    assert NOMINAL.plant.mass_scale == 1.0 and NOMINAL.vicon.latency == 0.0035


def test_a_rig_seed_draws_one_reproducible_member_inside_the_declared_spread() -> None:
    a = load_scenario("nominal", rig_seed=1000)
    b = load_scenario("nominal", rig_seed=1000)
    c = load_scenario("nominal", rig_seed=1001)
    assert a == b
    assert a.rig is not None and a.rig.seed == 1000
    assert a.plant != c.plant and a.actuator != c.actuator
    for k in range(1000, 1040):
        s = load_scenario("nominal", rig_seed=k)
        assert abs(s.plant.mass_scale - 1.0) <= 0.05 + 1e-12
        assert abs(s.vicon.latency - NOMINAL.vicon.latency) <= 0.001 + 1e-12
        assert s.vicon.rate_hz in (300.0, 400.0, 500.0)
        assert 100.0 * 0.8 - 1e-9 <= s.actuator.cutoff_hz <= 100.0 * 1.2 + 1e-9
        for drawn, base in zip(s.actuator.mapping_error, NOMINAL.actuator.mapping_error,
                               strict=True):
            assert abs(drawn - base) <= 0.04 + 1e-12
        # what the family does not vary stays as written
        assert s.dac == NOMINAL.dac and s.disturbance == NOMINAL.disturbance


def test_vector_elements_are_drawn_each_on_their_own() -> None:
    s = load_scenario("nominal", rig_seed=1234)
    d = [x - y for x, y in zip(s.actuator.mapping_error, NOMINAL.actuator.mapping_error,
                               strict=True)]
    assert len({round(x, 12) for x in d}) == 4


def test_scenarios_extending_nominal_inherit_its_family() -> None:
    w = load_scenario("wind_160", rig_seed=1000)
    n = load_scenario("nominal", rig_seed=1000)
    assert w.family == n.family
    assert w.plant == n.plant and w.vicon == n.vicon
    assert w.wind.speed != n.wind.speed


@pytest.mark.parametrize("path", sorted(DEFAULT_SCENARIOS_DIR.glob("*.toml")), ids=lambda p: p.stem)
def test_every_scenario_loads_with_a_rig_seed(path: Path) -> None:
    s = load_scenario(str(path), rig_seed=1999)
    assert s.rig is not None


def _data() -> dict:
    return {"plant": {"mass_scale": 1.0, "inertia_scale": 1.0},
            "vicon": {"rate_hz": 400.0, "latency": 0.003}}


@pytest.mark.parametrize("spec, message", [
    ({"plant": {"mass_scale": {"add": 0.05}}}, "why"),
    ({"plant": {"mass_scale": {"add": 0.05, "scale": 0.1, "why": "x"}}}, "exactly one"),
    ({"plant": {"mass_scale": {"scale": 1.5, "why": "x"}}}, "below 1"),
    ({"plant": {"mass_scale": {"add": -0.1, "why": "x"}}}, ">= 0"),
    ({"plant": {"mass_scale": {"add": 0.1, "why": "x", "spread": 2}}}, "unknown keys"),
    ({"plant": {"mass_scale": 0.05}}, "inline table"),
    ({"vicon": {"rate_hz": {"choice": [], "why": "x"}}}, "non-empty"),
])
def test_a_bad_family_entry_is_refused_with_its_key(spec: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        family_from_dict(spec, "test.rig")


def test_varying_a_parameter_the_scenario_lacks_is_refused() -> None:
    fam = family_from_dict({"plant": {"arm_scale": {"add": 0.1, "why": "x"}}}, "t.rig")
    with pytest.raises(ConfigError, match=r"no plant\.arm_scale"):
        draw_rig(_data(), fam, 1, "t")


def test_a_rig_seed_without_a_family_or_negative_is_refused() -> None:
    with pytest.raises(ConfigError, match="declares no"):
        draw_rig(_data(), family_from_dict(None, "t.rig"), 1, "t")
    fam = family_from_dict({"plant": {"mass_scale": {"add": 0.1, "why": "x"}}}, "t.rig")
    with pytest.raises(ConfigError, match=">= 0"):
        draw_rig(_data(), fam, -1, "t")


def test_a_family_reaching_outside_a_parameters_range_fails_at_load(tmp_path: Path) -> None:
    (tmp_path / "wide.toml").write_text(
        f'extends = "{DEFAULT_SCENARIOS_DIR / "nominal.toml"}"\nname = "wide"\n'
        '[rig.plant]\nmass_scale = { add = 5.0, why = "far too wide" }\n')
    failed = 0
    for k in range(5):
        try:
            load_scenario(str(tmp_path / "wide.toml"), rig_seed=k)
        except ConfigError as exc:
            assert "mass_scale" in str(exc) and "rig seed" in str(exc)
            failed += 1
    assert failed >= 3  # mass_scale in [0.5, 2] holds for 1.5 of the 10 wide: most draws fail


def test_the_rig_draw_is_recorded_for_the_run_folder() -> None:
    s = load_scenario("nominal", rig_seed=1500)
    assert s.rig is not None
    rec = s.rig.as_dict()
    assert rec["rig_seed"] == 1500
    assert math.isclose(rec["values"]["plant.mass_scale"], s.plant.mass_scale)
    assert rec["values"]["actuator.mapping_error"] == list(s.actuator.mapping_error)


def test_a_child_scenario_replaces_a_variation_whole() -> None:
    ideal = load_scenario("ideal", rig_seed=1000)
    kinds = {v.name: v.kind for v in ideal.family.variations}
    assert kinds["vicon.latency"] == "scale" and kinds["plant.mass_scale"] == "add"
    assert ideal.vicon.latency == 0.0 and ideal.actuator.mapping_error == (0.0, 0.0, 0.0, 0.0)
    nominal = load_scenario("nominal", rig_seed=1000)
    # the same draws on the robot: ideal's base values equal nominal's for these two
    assert ideal.plant.mass_scale == nominal.plant.mass_scale
    assert ideal.plant.arm_scale == nominal.plant.arm_scale
