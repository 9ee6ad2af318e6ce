"""The safe reference generator: headline figures, rest on the ground, refusal, artifacts, CLI."""

from __future__ import annotations

import copy
import math
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from protocol import REPO, decode_reference
from robot_model import body_deviation_angle, load_actuators, load_robot_params
from rtmpc.cli import main
from rtmpc.problem import ReferenceViolation, load_rtmpc_config
from rtmpc.reference import (
    PlannedReference,
    build_reference,
    parse_trajectory,
    plan_named,
    write_reference,
)

SMOOTH = ("hover", "saccade", "repeated_saccade", "x_shape", "plus_shape", "figure8", "circle")
FLIPS = {"flip": 1, "flips_10": 10}


@cache
def planned(name: str) -> PlannedReference:
    return plan_named(name)


def _seg_mask(ref) -> np.ndarray:
    m = np.zeros(ref.t.size, dtype=bool)
    for a, b in ref.segments:
        m |= (ref.t >= a - 1e-9) & (ref.t <= b + 1e-9)
    return m


def _speed(x: np.ndarray) -> np.ndarray:
    return np.linalg.norm(x[:, 3:6], axis=1)


def _check_rest_on_ground(ref, airborne: np.ndarray | None = None) -> None:
    weight = load_robot_params().weight
    for k in (0, -1):
        x = ref.x[k]
        assert abs(x[2]) < 1e-9 and np.max(np.abs(x[3:6])) < 1e-9
        assert np.max(np.abs(x[10:13])) < 1e-9
        assert math.degrees(float(body_deviation_angle(x[6:10]))) < 1e-6
        assert abs(ref.u[k, 0]) < 1e-12  # thrust spun down on the ground
    if airborne is not None:
        idx = np.flatnonzero(airborne)
        for k in (idx[0], idx[-1]):
            np.testing.assert_allclose(ref.u[k], [weight, 0.0, 0.0], atol=1e-9 * weight)
        assert np.all(ref.x[~airborne, 2] == 0.0)


@pytest.mark.parametrize("name", SMOOTH)
def test_smooth_reference_rests_on_the_ground_and_is_on_the_grid(name: str) -> None:
    p = planned(name)
    ref = p.artifact
    _check_rest_on_ground(ref, p.airborne)
    np.testing.assert_allclose(np.diff(ref.t), 0.005, atol=1e-12)
    assert ref.x[:, 2].min() >= 0.0
    np.testing.assert_allclose(ref.x[-1, 0:3], ref.x[0, 0:3], atol=1e-9)  # lands at takeoff


def test_hover_holds_ten_centimetres_for_thirty_seconds() -> None:
    ref = planned("hover").artifact
    (a, b), = ref.segments
    assert b - a == pytest.approx(30.0)
    seg = _seg_mask(ref)
    np.testing.assert_allclose(ref.x[seg, 2], 0.10, atol=1e-9)


def test_saccade_headline_figures() -> None:
    ref = planned("saccade").artifact
    (a, b), = ref.segments
    assert b - a == pytest.approx(0.47)
    seg = _seg_mask(ref)
    dx = ref.x[seg, 0].max() - ref.x[seg, 0].min()
    assert dx == pytest.approx(0.30, abs=0.01)
    assert _speed(ref.x).max() == pytest.approx(1.24, abs=0.03)
    # lands at the takeoff point after braking at the left setpoint
    assert ref.x[seg, 0][-1] < -0.14


def _turns(ref) -> int:
    """Stops (speed minima near zero) strictly inside the maneuver segment."""
    seg = _seg_mask(ref)
    s = _speed(ref.x)[seg]
    inner = s[1:-1]
    minima = (inner <= s[:-2]) & (inner < s[2:]) & (inner < 1e-3)
    return int(np.sum(minima))


def test_repeated_saccade_switches_four_times() -> None:
    ref = planned("repeated_saccade").artifact
    seg = _seg_mask(ref)
    x = ref.x[seg, 0]
    crossings = np.sum(np.diff(np.sign(x)) != 0)
    assert crossings == 4
    assert _speed(ref.x).max() == pytest.approx(1.24, abs=0.03)


def test_x_shape_nine_turns_in_five_and_a_half_seconds() -> None:
    ref = planned("x_shape").artifact
    (a, b), = ref.segments
    assert b - a == pytest.approx(5.5)
    assert _turns(ref) == 9
    assert _speed(ref.x[_seg_mask(ref)]).mean() == pytest.approx(0.411, abs=0.02)
    assert np.ptp(ref.x[:, 1]) == 0.0  # xz-plane


def test_plus_shape_eight_turns() -> None:
    ref = planned("plus_shape").artifact
    assert _turns(ref) == 8
    assert _speed(ref.x[_seg_mask(ref)]).mean() == pytest.approx(0.40, abs=0.02)


def test_figure8_upper_lobe_and_peak_speed() -> None:
    ref = planned("figure8").artifact
    assert _speed(ref.x[_seg_mask(ref)]).max() >= 1.97
    airborne = planned("figure8").airborne
    z_c = 0.35
    upper = airborne & (ref.x[:, 2] >= z_c)
    assert np.ptp(ref.x[upper, 0]) == pytest.approx(0.70, abs=0.01)
    assert np.ptp(ref.x[upper, 2]) == pytest.approx(0.20, abs=0.01)
    assert np.ptp(ref.x[:, 1]) == 0.0


def test_circle_speed_on_the_perimeter() -> None:
    ref = planned("circle").artifact
    seg = _seg_mask(ref)
    s = _speed(ref.x[seg])
    assert s.min() > 1.50 and s.max() < 1.54
    r = np.linalg.norm(ref.x[seg, 0:2], axis=1)
    np.testing.assert_allclose(r, 0.30, atol=2e-3)
    np.testing.assert_allclose(ref.x[seg, 2], 0.30, atol=1e-9)  # level flight


def _turns_about_y(x: np.ndarray) -> float:
    """Total rotation (turns) about body y from the continuous quaternion."""
    ang = np.unwrap(2.0 * np.arctan2(x[:, 8], x[:, 6]))
    return float((ang[-1] - ang[0]) / (2 * np.pi))


@pytest.mark.parametrize("name", sorted(FLIPS))
def test_shipped_flip_references(name: str) -> None:
    """The committed artifacts (rtmpc plan --all --out references): rotations, rate, rest."""
    ref = decode_reference((REPO / "references" / f"{name}.npz").read_bytes())
    n = FLIPS[name]
    assert ref.flips == n
    assert _turns_about_y(ref.x) == pytest.approx(n, abs=1e-6)
    rate = np.degrees(np.linalg.norm(ref.x[:, 10:13], axis=1))
    assert 1900.0 <= rate.max() <= 2000.0 + 1e-3
    assert body_deviation_angle(ref.x[:, 6:10]).max() == pytest.approx(np.pi, abs=1e-3)
    _check_rest_on_ground(ref)
    if n == 10:
        assert 10.0 <= ref.duration <= 12.0


@pytest.mark.slow
def test_flip_optimisation_is_dynamically_consistent() -> None:
    from robot_model import rk4_step
    from rtmpc.problem import TrajectoryLimits, default_sets
    from rtmpc.reference import FlipSpec, optimize_flip

    params = load_robot_params()
    sets = default_sets(params, TrajectoryLimits(rate_max_dps=2000.0))
    sol = optimize_flip(params, sets, np.array([0.0, 0.0, 0.3]), FlipSpec(nodes=30), 0.005)
    x = sol.x[0].copy()
    for k in range(len(sol.u)):
        x = rk4_step(x, sol.u[k], 0.005, params)
        assert np.max(np.abs(x - sol.x[k + 1])) < 1e-5
    assert _turns_about_y(sol.x) == pytest.approx(1.0, abs=1e-9)
    f = sets.u_ref.unit_forces(sol.u)
    assert np.all(f <= sets.u_ref.f_max + 1e-9) and np.all(f >= sets.u_ref.f_min - 1e-9)


FAST: dict[str, Any] = {
    "kind": "smooth", "plane": "xz",
    "waypoints": [
        {"p": [0.0, 0.0, 0.0]},
        {"name": "a", "duration": 1.0, "p": [0.0, 0.0, 0.2], "stop": True},
        {"name": "b", "duration": 0.25, "p": [0.3, 0.0, 0.2], "stop": True},
        {"duration": 1.0, "p": [0.0, 0.0, 0.0]},
    ],
    "segments": [{"start": "a", "end": "b"}],
}


def _build(data: dict):
    spec = parse_trajectory(data, "test.toml", stem=None)
    params = load_robot_params()
    bank, _ = load_actuators()
    return build_reference(spec, params, load_rtmpc_config(), bank.f_max)


def test_too_aggressive_reference_is_refused_with_time_and_bound() -> None:
    with pytest.raises(ReferenceViolation) as exc:
        _build(copy.deepcopy(dict(FAST, name="fast")))
    msg = str(exc.value)
    assert "'fast'" in msg and "U_ref" in msg and "module" in msg and "f_max" in msg
    t = float(msg.split("at t = ")[1].split(" s")[0])
    assert 1.3 <= t <= 1.6  # during the 0.25 s dash, after the 0.3 s dwell and 1 s climb


def test_speed_limit_is_enforced_per_trajectory() -> None:
    data = copy.deepcopy(dict(FAST, name="slowcap"))
    data["waypoints"][2]["duration"] = 1.0
    data["limits"] = {"speed_max": 0.5}
    with pytest.raises(ReferenceViolation,
                       match=r"speed 0\.5\d+ m/s > speed_max = 0\.500 m/s at t = 1\.\d+ s"):
        _build(data)


def test_leaving_the_arena_is_refused() -> None:
    data = copy.deepcopy(dict(FAST, name="wall"))
    data["waypoints"][2].update(duration=2.0, p=[0.48, 0.0, 0.2])
    with pytest.raises(ReferenceViolation, match=r"position x = 0\.4[5-8]\d* m beyond p_max"):
        _build(data)


def test_artifact_round_trip(tmp_path: Path) -> None:
    p = planned("saccade")
    paths = write_reference(p, tmp_path, plot=True)
    assert paths[1].stat().st_size > 10_000  # the plot was drawn
    back = decode_reference(paths[0].read_bytes())
    ref = p.artifact
    np.testing.assert_array_equal(back.t, ref.t)
    np.testing.assert_array_equal(back.x, ref.x)
    np.testing.assert_array_equal(back.u, ref.u)
    assert back.segments == ref.segments and back.plane == "xz" and back.flips == 0
    assert back.provenance["config_hash"] == ref.provenance["config_hash"]
    assert len(back.provenance["config_hash"]) == 16


def test_reference_is_reproducible() -> None:
    a = plan_named("saccade").artifact
    b = planned("saccade").artifact
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.u, b.u)


def test_cli_plan_writes_and_refuses(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["plan", "saccade", "--out", str(tmp_path), "--no-plot"]) == 0
    assert (tmp_path / "saccade.npz").is_file()
    assert "saccade" in capsys.readouterr().out
    bad = tmp_path / "dash.toml"
    bad.write_text("""kind = "smooth"
plane = "xz"
[[waypoints]]
p = [0.0, 0.0, 0.0]
[[waypoints]]
name = "a"
duration = 1.0
p = [0.0, 0.0, 0.2]
stop = true
[[waypoints]]
name = "b"
duration = 0.25
p = [0.3, 0.0, 0.2]
stop = true
[[waypoints]]
duration = 1.0
p = [0.0, 0.0, 0.0]
[[segments]]
start = "a"
end = "b"
""")
    assert main(["plan", str(bad), "--out", str(tmp_path), "--no-plot"]) == 1
    assert "REFUSED" in capsys.readouterr().out
    assert not (tmp_path / "dash.npz").exists()


def test_reference_sets_lie_inside_the_mpc_sets() -> None:
    from rtmpc.problem import default_sets

    params = load_robot_params()
    s = default_sets(params)
    bank, _ = load_actuators()
    np.testing.assert_allclose(s.u_mpc.f_max, bank.f_max)  # the calibration polytope
    assert np.all(s.u_ref.f_max < s.u_mpc.f_max) and np.all(s.u_ref.f_min > s.u_mpc.f_min)
    assert all(a > b for a, b in zip(s.x_ref.p_min[:2], s.x_mpc.p_min[:2], strict=True))
    assert all(a < b for a, b in zip(s.x_ref.p_max, s.x_mpc.p_max, strict=True))
    assert s.x_ref.p_min[2] == s.x_mpc.p_min[2] == 0.0  # the ground
    assert s.x_ref.speed_max < s.x_mpc.speed_max and s.x_ref.rate_max < s.x_mpc.rate_max
    # hover is strictly inside U_ref
    g, h = s.u_ref.G, s.u_ref.h
    assert np.all(g @ np.array([params.weight, 0.0, 0.0]) < h)


def test_bad_rtmpc_config_names_the_key(tmp_path: Path) -> None:
    from protocol import ConfigError

    text = (REPO / "configs" / "rtmpc.toml").read_text()
    bad = tmp_path / "rtmpc.toml"
    bad.write_text(text.replace("u_ref_fmax_fraction = 0.85", "u_ref_fmax_fraction = 1.5"))
    with pytest.raises(ConfigError, match=r"sets\.u_ref_fmax_fraction: must be <= 1\.0"):
        load_rtmpc_config(bad)
    bad.write_text(text.replace("wall_margin = 0.05", "wall_margn = 0.05"))
    with pytest.raises(ConfigError, match="wall_margn"):
        load_rtmpc_config(bad)
