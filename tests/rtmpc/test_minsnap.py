"""Minimum-snap polynomials and the differential-flatness map of this robot."""

from __future__ import annotations

import numpy as np
import pytest

from robot_model import RobotParams, body_z, rk4_step
from rtmpc.reference import flat_to_state, min_snap

P = RobotParams()


def _snap_cost(pp, n: int = 20001) -> float:
    t = np.linspace(pp.times[0], pp.times[-1], n)
    s = pp.evaluate(t, 4)
    return float(np.trapezoid(np.sum(s * s, axis=1), t))


def _loop():
    """A free-flowing loop through 8 points in the xy-plane between two stops."""
    th = np.linspace(0.0, 2 * np.pi, 9)
    pts = np.stack((0.2 * np.cos(th), 0.2 * np.sin(th), 0.3 + 0.05 * np.sin(2 * th)), axis=1)
    pts = np.vstack(([0.0, 0.0, 0.3], pts, [0.0, 0.0, 0.3]))
    times = np.concatenate(([0.0], 1.0 + 0.15 * np.arange(9), [3.4]))
    stops = [True] + [False] * 9 + [True]
    return times, pts, stops


def test_rest_to_rest_is_the_ninth_order_smoothstep() -> None:
    pp = min_snap([0.0, 0.6], np.array([[0.0, 0.0, 0.0], [0.3, -0.1, 0.2]]), [True, True])
    t = np.linspace(0.0, 0.6, 61)
    s = t / 0.6
    step = 126 * s**5 - 420 * s**6 + 540 * s**7 - 315 * s**8 + 70 * s**9
    expect = np.outer(step, [0.3, -0.1, 0.2])
    np.testing.assert_allclose(pp.evaluate(t), expect, atol=1e-10)
    for order in range(1, 5):
        ends = pp.evaluate(np.array([0.0, 0.6]), order)
        np.testing.assert_allclose(ends, 0.0, atol=1e-8)


def test_free_waypoints_pass_and_join_smoothly() -> None:
    times, pts, stops = _loop()
    pp = min_snap(times, pts, stops)
    np.testing.assert_allclose(pp.evaluate(times), pts, atol=1e-9)
    for k in range(1, len(times) - 1):
        for order in range(1, 7):
            left = pp.evaluate(np.array([times[k] - 1e-7]), order)
            right = pp.evaluate(np.array([times[k] + 1e-7]), order)
            scale = 1.0 + float(np.max(np.abs(left)))
            assert np.max(np.abs(left - right)) < 1e-3 * scale, (k, order)


def test_imposed_velocity_is_met() -> None:
    times, pts, stops = _loop()
    fixed: list[dict[int, np.ndarray]] = [{} for _ in times]
    fixed[3] = {1: np.array([0.5, -0.2, 0.0])}
    pp = min_snap(times, pts, stops, fixed)
    np.testing.assert_allclose(pp.evaluate(times[3:4], 1)[0], [0.5, -0.2, 0.0], atol=1e-8)


def test_solution_has_least_snap() -> None:
    """Imposing any other velocity at a free waypoint can only raise the snap cost."""
    times, pts, stops = _loop()
    best = min_snap(times, pts, stops)
    cost = _snap_cost(best)
    rng = np.random.default_rng(3)
    for _ in range(5):
        k = int(rng.integers(1, len(times) - 1))
        fixed: list[dict[int, np.ndarray]] = [{} for _ in times]
        fixed[k] = {1: best.evaluate(times[k:k + 1], 1)[0] + rng.normal(0.0, 0.05, 3)}
        assert _snap_cost(min_snap(times, pts, stops, fixed)) > cost


def test_over_constrained_input_is_refused() -> None:
    with pytest.raises(ValueError, match="increasing"):
        min_snap([0.0, 0.0], np.zeros((2, 3)), [True, True])
    with pytest.raises(ValueError, match="first and last"):
        min_snap([0.0, 1.0, 2.0], np.zeros((3, 3)), [True, True, False])


def _flat_loop(dt: float = 0.005):
    times, pts, stops = _loop()
    pp = min_snap(times, pts, stops)
    t = np.arange(0.0, times[-1] + 1e-9, dt)
    d = [pp.evaluate(t, k) for k in range(5)]
    return t, d, flat_to_state(P, *d)


def test_flat_thrust_and_attitude_follow_the_acceleration() -> None:
    _, d, fr = _flat_loop()
    need = P.mass * (d[2] + [0.0, 0.0, P.gravity]) + P.drag_translational * d[1]
    np.testing.assert_allclose(fr.u[:, 0], np.linalg.norm(need, axis=1), rtol=1e-12)
    bz = body_z(fr.x[:, 6:10])
    np.testing.assert_allclose(bz, need / np.linalg.norm(need, axis=1, keepdims=True),
                               atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(fr.x[:, 6:10], axis=1), 1.0, atol=1e-12)


def test_no_yaw_torque_and_no_yaw_rate() -> None:
    _, _, fr = _flat_loop()
    torque = np.max(np.abs(fr.u[:, 1:]))
    assert torque > 1e-7  # the loop does turn the body
    assert np.max(np.abs(fr.tau_z)) < 1e-9 * torque
    assert np.max(np.abs(fr.x[:, 12])) < 1e-12


@pytest.mark.parametrize("k0", [150, 230, 300, 420, 560])
def test_integrating_the_flat_inputs_reproduces_the_states(k0: int) -> None:
    """From x_ref(t0), RK4 of robot_model.dynamics with u_ref (held at the step midpoint)
    stays on x_ref over a 0.1 s window (the open-loop robot is unstable)."""
    dt = 0.005
    _, _, fr = _flat_loop(dt)
    x = fr.x[k0].copy()
    for k in range(k0, k0 + 20):
        x = rk4_step(x, 0.5 * (fr.u[k] + fr.u[k + 1]), dt, P)
    ref = fr.x[k0 + 20]
    assert np.max(np.abs(x[0:3] - ref[0:3])) < 2e-5      # m
    assert np.max(np.abs(x[3:6] - ref[3:6])) < 5e-4      # m/s
    assert np.max(np.abs(x[10:13] - ref[10:13])) < 5e-3  # rad/s
    assert abs(abs(float(np.dot(x[6:10], ref[6:10]))) - 1.0) < 1e-7
