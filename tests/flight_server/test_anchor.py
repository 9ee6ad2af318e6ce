"""Takeoff anchoring of the policy's horizontal state (flight_server.control.anchor)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flight_server.control import AnchorConfig, TakeoffAnchor, load_controller_config
from protocol import REPO, ConfigError

ZERO = np.zeros(3)
DT = 1e-3


def _blend(o0: tuple[float, float], *, end_before: float = 10.0,
           cfg: AnchorConfig | None = None, t_lift: float = 0.6
           ) -> tuple[TakeoffAnchor, np.ndarray, np.ndarray, np.ndarray]:
    """A robot resting at o0 (the reference at the origin) lifts off at t_lift and stays
    there at rest; returns the anchor and, from the last floor tick on, t (N,), the shown
    p (N, 3) and v (N, 3) (so the shift itself is read back)."""
    a = TakeoffAnchor(cfg or AnchorConfig())
    a.reset(end_before)
    p_floor = np.array([o0[0], o0[1], 0.0])
    ts, ps, vs = [], [], []
    t = 0.0
    while t < t_lift - 1e-12:
        pp, vv = a.shift(t, p_floor, ZERO, ZERO)
        t += DT
    ts.append(t - DT)
    ps.append(pp)
    vs.append(vv)
    p_air = np.array([o0[0], o0[1], 0.02])
    while a.active:
        pp, vv = a.shift(t, p_air, ZERO, ZERO)
        ts.append(t)
        ps.append(pp)
        vs.append(vv)
        t += DT
    return a, np.asarray(ts), np.asarray(ps), np.asarray(vs)


def test_on_the_floor_the_policy_sees_its_reference_position_and_its_own_velocity() -> None:
    """Resting 3 cm off and sliding: the position shown is the reference's in x, y and the
    robot's own in z; the velocity is the robot's (it brakes the slide); inputs unchanged."""
    a = TakeoffAnchor(AnchorConfig())
    a.reset(1.8)
    p = np.array([0.03, -0.02, 0.004])
    v = np.array([0.2, 0.1, -0.01])
    p_ref = np.array([0.001, 0.0, 0.002])
    pp, vv = a.shift(0.3, p, v, p_ref)
    np.testing.assert_allclose(pp, [0.001, 0.0, 0.004], atol=1e-15)
    np.testing.assert_array_equal(vv, v)
    np.testing.assert_array_equal(p, [0.03, -0.02, 0.004])
    assert a.active and a.lifted_at is None


def test_the_offset_returns_to_zero_smoothly_after_liftoff() -> None:
    """From liftoff the shown position starts where the floor phase left it (no jump) and
    ends at the robot's own over blend_s, with zero offset rate and acceleration at both ends
    and the rate shown the derivative of the offset; then the anchor is inactive."""
    a, t, p, v = _blend((0.05, -0.03), cfg=AnchorConfig(blend_s=0.8))
    off = np.array([0.05, -0.03]) - p[:, 0:2]    # the robot sits at o0: shown = o0 - offset
    rate = -v[:, 0:2]
    np.testing.assert_allclose(off[0], [0.05, -0.03], atol=1e-12)    # last floor tick
    np.testing.assert_allclose(off[1], [0.05, -0.03], atol=1e-12)    # liftoff tick
    np.testing.assert_allclose(rate[0:2], 0.0, atol=1e-12)
    assert a.lifted_at == pytest.approx(t[1])
    np.testing.assert_allclose(a.offset_at_lift, [0.05, -0.03])
    assert t[-1] - t[1] == pytest.approx(0.8, abs=1.5 * DT)
    np.testing.assert_allclose(off[-1], 0.0, atol=1e-12)   # the tick it went inactive
    np.testing.assert_allclose(off[-2], 0.0, atol=1e-7)
    np.testing.assert_allclose(rate[-2], 0.0, atol=1e-5)
    # halfway the quintic is at half the offset, its rate at the peak 15/8 o0 / T
    mid = 1 + 400
    np.testing.assert_allclose(off[mid], [0.025, -0.015], atol=1e-9)
    np.testing.assert_allclose(rate[mid], np.array([-0.05, 0.03]) * 15.0 / 8.0 / 0.8,
                               rtol=1e-9)
    acc = np.diff(rate[1:], axis=0) / DT
    np.testing.assert_allclose(acc[0], 0.0, atol=0.01)      # m/s^2, zero at both ends
    np.testing.assert_allclose(acc[-2], 0.0, atol=0.01)
    np.testing.assert_allclose(np.gradient(off[1:-1], DT, axis=0)[1:-1], rate[2:-2],
                               atol=2e-5)
    pp, vv = a.shift(5.0, np.array([0.1, 0.2, 0.3]), np.array([1.0, 2.0, 3.0]), ZERO)
    np.testing.assert_array_equal(pp, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(vv, [1.0, 2.0, 3.0])


def test_the_blend_ends_before_the_maneuver() -> None:
    """A late liftoff shortens the return so it ends at end_before, not below min_blend_s."""
    cfg = AnchorConfig(blend_s=0.8, min_blend_s=0.2)
    _, t, _, _ = _blend((0.02, 0.0), end_before=1.0, cfg=cfg, t_lift=0.6)
    assert t[-1] == pytest.approx(1.0, abs=1.5 * DT)
    _, t, _, _ = _blend((0.02, 0.0), end_before=0.7, cfg=cfg, t_lift=0.6)
    assert t[-1] - t[1] == pytest.approx(0.2, abs=1.5 * DT)


def test_a_robot_that_does_not_lift_is_shown_its_error_after_max_wait() -> None:
    """Still on the floor max_wait_s after the reference reached lift_height: the return
    starts anyway and the error is shown in full blend_s later."""
    cfg = AnchorConfig(blend_s=0.5, max_wait_s=0.3)
    a = TakeoffAnchor(cfg)
    a.reset(10.0, ref_liftoff=0.6)
    p = np.array([0.04, 0.0, 0.0])              # resting 4 cm off, never lifting
    t = 0.0
    while t < 0.9 - 1e-9:
        pp, _ = a.shift(t, p, ZERO, ZERO)
        assert pp[0] == pytest.approx(0.0)       # hidden on the floor
        t += DT
    pp, _ = a.shift(0.9, p, ZERO, ZERO)
    assert a.lifted_at == pytest.approx(0.9) and pp[0] == pytest.approx(0.0)
    pp, _ = a.shift(1.4 + DT, p, ZERO, ZERO)
    assert not a.active and pp[0] == pytest.approx(0.04)


def test_cancel_and_reset() -> None:
    a = TakeoffAnchor(AnchorConfig())
    assert not a.active                  # nothing shifted before a takeoff
    a.reset(1.8)
    a.shift(0.0, np.array([0.03, 0.0, 0.0]), ZERO, ZERO)
    assert a.active and a.dp[0] == pytest.approx(0.03)
    a.cancel()
    assert not a.active
    pp, _ = a.shift(0.1, np.array([0.03, 0.0, 0.0]), ZERO, ZERO)
    assert pp[0] == pytest.approx(0.03)
    with pytest.raises(ValueError, match="blend_s"):
        AnchorConfig(blend_s=0.0)
    with pytest.raises(ValueError, match="max_wait_s"):
        AnchorConfig(max_wait_s=-1.0)


def test_config_table(tmp_path: Path) -> None:
    text = (REPO / "configs" / "controller.toml").read_text()
    assert "\n[anchor]\n" in text
    cfg = load_controller_config()
    assert cfg.anchor is not None and cfg.anchor.lift_height == 0.01
    head, _, tail = text.partition("\n[anchor]\n")
    body, nxt, rest = tail.partition("\n[")   # the table's own lines up to the next table
    bad = tmp_path / "c.toml"

    def with_anchor(lines: str) -> None:
        bad.write_text(head + "\n[anchor]\n" + lines + nxt + rest)

    with_anchor(body.replace("enabled = true", "enabled = false"))
    assert load_controller_config(bad).anchor is None
    bad.write_text(head + nxt + rest)            # no table: off
    assert load_controller_config(bad).anchor is None
    with_anchor(body + "\nblend = 1.0\n")
    with pytest.raises(ConfigError, match="blend"):
        load_controller_config(bad)
    with_anchor(body.replace("blend_s = 0.8", "blend_s = -1.0"))
    with pytest.raises(ConfigError, match="blend_s"):
        load_controller_config(bad)
    # the airborne height is the tube's min_height_m: the anchor needs one
    bad.write_text(text.replace("min_height_m = 0.01", "min_height_m = 0.0"))
    with pytest.raises(ConfigError, match="min_height_m"):
        load_controller_config(bad)
