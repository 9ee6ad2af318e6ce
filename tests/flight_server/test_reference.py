"""Reference tracks: sampling, segments, and the model-based modes' profiles."""

from __future__ import annotations

import numpy as np
import pytest

from flight_server.control import (
    ReferenceConfig,
    ReferenceTrack,
    hover_reference,
    landing_reference,
    takeoff_reference,
)
from protocol import ReferenceArtifact
from robot_model import RobotParams, quat_exp
from robot_model.dynamics import dynamics

ROBOT = RobotParams()
CFG = ReferenceConfig()


def _artifact() -> ReferenceArtifact:
    dt = 0.1
    t = np.arange(11) * dt
    x = np.zeros((11, 13))
    x[:, 0] = t**2
    x[:, 3] = 2 * t
    x[:, 6:10] = quat_exp(np.stack((0 * t, 0.3 * t, 0 * t), -1))
    x[5, 6:10] *= -1.0  # a sign flip in the middle must not matter
    x[:, 10] = t
    u = np.zeros((11, 3))
    u[:, 0] = ROBOT.weight + t
    return ReferenceArtifact("r", dt, t, x, u, ((0.2, 0.5), (0.7, 0.9)))


def test_sample_on_the_grid_between_and_clamped() -> None:
    art = _artifact()
    tr = ReferenceTrack(art)
    x, u, _ = tr.sample(0.3)
    np.testing.assert_allclose(x, art.x[3], atol=1e-12)
    np.testing.assert_allclose(u, art.u[3], atol=1e-15)
    x, u, _ = tr.sample(0.35)
    np.testing.assert_allclose(x[0], 0.5 * (0.09 + 0.16))
    np.testing.assert_allclose(x[10], 0.35)
    np.testing.assert_allclose(u[0], ROBOT.weight + 0.35)
    x0, _, _ = tr.sample(-2.0)
    np.testing.assert_array_equal(x0, art.x[0])
    x1, _, _ = tr.sample(5.0)
    np.testing.assert_array_equal(x1, art.x[-1])
    assert tr.duration == pytest.approx(1.0)


def test_quaternion_nlerp_is_unit_and_takes_the_short_arc() -> None:
    tr = ReferenceTrack(_artifact())
    for t in np.linspace(0.4, 0.6, 21):  # across the flipped sample 5
        x, _, _ = tr.sample(float(t))
        q = x[6:10]
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
        want = quat_exp(np.array([0.0, 0.3 * t, 0.0]))
        assert abs(float(q @ want)) == pytest.approx(1.0, abs=1e-6)


def test_acceleration_from_the_model_or_from_v() -> None:
    art = _artifact()
    with_model = ReferenceTrack(art, ROBOT)
    _, _, a = with_model.sample(0.3)
    np.testing.assert_allclose(a, dynamics(art.x[3], art.u[3], ROBOT)[3:6], rtol=1e-12)
    _, _, a2 = ReferenceTrack(art).sample(0.35)
    assert a2[0] == pytest.approx(2.0, rel=1e-9)


def test_segments() -> None:
    tr = ReferenceTrack(_artifact())
    assert tr.segment_at(0.1) is None
    assert tr.segment_at(0.3) == 0 and tr.segment_at(0.8) == 1
    assert tr.in_segment(0.5) and not tr.in_segment(0.6)


def _consistent(art: ReferenceArtifact) -> None:
    """u_ref produces the reference's own acceleration (the model-based feedforward)."""
    a_model = dynamics(art.x, art.u, ROBOT)[:, 5]
    a_fd = np.gradient(art.x[:, 5], art.dt)
    np.testing.assert_allclose(a_model[2:-2], a_fd[2:-2], atol=2e-3)
    np.testing.assert_allclose(np.gradient(art.x[:, 2], art.dt)[2:-2], art.x[2:-2, 5],
                               atol=1e-4)


def test_hover_reference() -> None:
    art = hover_reference(np.array([0.1, 0.2, 0.3]), 2.0, ROBOT)
    assert art.t[-1] >= 2.0
    np.testing.assert_allclose(art.x[:, 0:3], np.tile([0.1, 0.2, 0.3], (art.t.size, 1)))
    np.testing.assert_allclose(art.u[:, 0], ROBOT.weight)
    np.testing.assert_allclose(dynamics(art.x, art.u, ROBOT), 0.0, atol=1e-12)


def test_takeoff_reference() -> None:
    p0 = np.array([0.05, -0.02, 0.0])
    art = takeoff_reference(p0, ROBOT, CFG)
    z, vz = art.x[:, 2], art.x[:, 5]
    assert z[0] == pytest.approx(0.0) and z[-1] == pytest.approx(CFG.takeoff_height)
    assert vz[0] == 0.0 and abs(vz[-1]) < 1e-12
    assert np.max(vz) <= CFG.climb_speed + 1e-9 and np.all(np.diff(z) >= -1e-15)
    np.testing.assert_allclose(art.x[:, 0:2], np.tile(p0[:2], (art.t.size, 1)))
    assert art.u[0, 0] == pytest.approx(ROBOT.weight) and art.u[-1, 0] == pytest.approx(
        ROBOT.weight)
    _consistent(art)


def test_landing_reference() -> None:
    art = landing_reference(np.array([0.0, 0.0, 0.1]), 0.0, ROBOT, CFG)
    z, vz = art.x[:, 2], art.x[:, 5]
    assert z[0] == pytest.approx(0.1) and vz[0] == 0.0
    assert z[-1] == pytest.approx(-CFG.touchdown_sink, abs=CFG.descent_speed * CFG.dt)
    after_ramp = art.t >= CFG.landing_ramp_s
    np.testing.assert_allclose(vz[after_ramp], -CFG.descent_speed)
    assert np.all(vz >= -CFG.descent_speed - 1e-12) and np.all(np.diff(z) <= 1e-15)
    # touchdown (crossing the ground) at the descent speed
    k = int(np.argmax(z <= 0.0))
    assert vz[k] == pytest.approx(-CFG.descent_speed)
    _consistent(art)


def test_landing_from_low_height_shortens_the_ramp() -> None:
    art = landing_reference(np.array([0.0, 0.0, 0.0]), 0.0, ROBOT, CFG)
    assert art.x[-1, 2] == pytest.approx(-CFG.touchdown_sink, abs=CFG.descent_speed * CFG.dt)
    assert np.all(np.isfinite(art.x))


def test_liftoff_time() -> None:
    """The first sample at or above a height; 0 when it starts there, inf when never."""
    art = _artifact()
    x = art.x.copy()
    x[:, 2] = np.clip(art.t - 0.35, 0.0, None) * 0.1   # rests, then climbs 0.1 m/s
    tr = ReferenceTrack(ReferenceArtifact("c", art.dt, art.t, x, art.u, art.segments))
    assert tr.liftoff_time(0.01) == pytest.approx(0.5)
    assert tr.liftoff_time(0.0) == 0.0
    assert tr.liftoff_time(1.0) == float("inf")
