"""Rigid-body dynamics of the paper (Methods eq. 1-4) and the RK4 step against analytic cases."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from robot_model import (
    NX,
    P,
    Q,
    RobotParams,
    V,
    W,
    hover_input,
    load_robot_params,
    make_state,
    quat_exp,
    quat_mul,
    quat_normalize,
    quat_to_rotmat,
    rk4_step,
    simulate,
)
from robot_model.dynamics import dynamics

PARAMS = load_robot_params()


def _random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    return quat_normalize(rng.normal(size=(n, 4)))


def _yaw_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    yaw = rng.uniform(-np.pi, np.pi, n)
    return np.column_stack((np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)))


def _random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    x = np.zeros((n, NX))
    x[:, P] = rng.uniform(-1, 1, (n, 3))
    x[:, V] = rng.uniform(-2, 2, (n, 3))
    x[:, Q] = _random_quats(rng, n)
    x[:, W] = rng.uniform(-30, 30, (n, 3))
    return x


def _euler_equations(w: np.ndarray, tau: np.ndarray, inertia: np.ndarray) -> np.ndarray:
    """Direct I w_dot = -w x (I w) + tau, with the full cross product."""
    return (tau - np.cross(w, inertia * w)) / inertia


def test_params_are_table_s1() -> None:
    assert PARAMS.mass == pytest.approx(8.0e-4)
    assert PARAMS.inertia == pytest.approx((4.38e-8, 4.38e-8, 8.76e-8))
    assert (PARAMS.arm_x, PARAMS.arm_y) == pytest.approx((0.015, 0.015))
    assert PARAMS.drag_translational == pytest.approx(0.002)
    assert PARAMS.drag_rotational == pytest.approx(6e-9)
    assert PARAMS.weight == pytest.approx(8.0e-4 * 9.81)


def test_hover_equilibrium_batched(rng: np.random.Generator) -> None:
    n = 10_000
    x = np.zeros((n, NX))
    x[:, P] = rng.uniform(-2, 2, (n, 3))
    x[:, Q] = _yaw_quats(rng, n)  # any yaw: body z stays world z
    u = hover_input(PARAMS.weight)
    xd = dynamics(x, u, PARAMS)
    assert xd.shape == (n, NX)
    np.testing.assert_allclose(xd, 0.0, atol=1e-12)
    x1 = x
    for _ in range(50):
        x1 = rk4_step(x1, u, 1e-3, PARAMS)
    np.testing.assert_allclose(x1, x, atol=1e-12)


def test_hover_thrust_is_needed() -> None:
    """Off-hover thrust accelerates exactly by (F - m g) / m along world z."""
    x = make_state()
    for scale in (0.0, 0.5, 1.6):
        xd = dynamics(x, hover_input(scale * PARAMS.weight), PARAMS)
        assert xd[5] == pytest.approx((scale - 1.0) * PARAMS.gravity, rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(xd[[3, 4]], 0.0, atol=1e-15)


def test_free_fall_without_drag_is_parabolic() -> None:
    params = replace(PARAMS, drag_translational=0.0)
    x0 = make_state(p=(0.1, -0.2, 1.0), v=(0.3, 0.0, 0.5))
    dt, steps = 1e-3, 500
    traj = simulate(x0, np.zeros(3), dt, steps, params)
    t = dt * steps
    g = params.gravity
    np.testing.assert_allclose(traj[-1, P], [0.1 + 0.3 * t, -0.2, 1.0 + 0.5 * t - 0.5 * g * t * t],
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj[-1, V], [0.3, 0.0, 0.5 - g * t], rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj[-1, Q], [1, 0, 0, 0], atol=1e-15)


def test_free_fall_with_linear_drag_matches_exponential() -> None:
    k = PARAMS.drag_translational / PARAMS.mass  # 1/s
    g = PARAMS.gravity
    x0 = make_state(v=(1.0, 0.0, 0.0))
    dt, steps = 1e-3, 1000
    xs = simulate(x0, np.zeros(3), dt, steps, PARAMS)
    t = dt * np.arange(steps + 1)
    vz = -g / k * (1 - np.exp(-k * t))
    z = -g / k * t + g / k**2 * (1 - np.exp(-k * t))
    vx = np.exp(-k * t)
    np.testing.assert_allclose(xs[:, 5], vz, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(xs[:, 2], z, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(xs[:, 3], vx, rtol=1e-9, atol=1e-12)


def test_drag_terminal_velocity() -> None:
    v_t = PARAMS.mass * PARAMS.gravity / PARAMS.drag_translational  # 3.924 m/s
    assert v_t == pytest.approx(3.924)
    # falling at terminal velocity is an equilibrium of v
    xd = dynamics(make_state(v=(0.0, 0.0, -v_t)), np.zeros(3), PARAMS)
    assert xd[3:6] == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)
    # and it is approached from rest: 10 s is 25 time constants m / c
    x = make_state()
    for _ in range(1000):
        x = rk4_step(x, np.zeros(3), 1e-2, PARAMS)
    assert x[5] == pytest.approx(-v_t, rel=1e-9)


def test_drag_acts_on_airspeed() -> None:
    """In a steady wind a hovering robot drifts to the wind speed; at rest it feels c v_air."""
    wind = np.array([1.6, 0.0, 0.0])
    x = make_state()
    xd = dynamics(x, hover_input(PARAMS.weight), PARAMS, v_air=wind)
    np.testing.assert_allclose(xd[V], PARAMS.drag_translational * wind / PARAMS.mass, rtol=1e-12)
    xd = dynamics(make_state(v=wind), hover_input(PARAMS.weight), PARAMS, v_air=wind)
    np.testing.assert_allclose(xd[V], 0.0, atol=1e-12)


def test_thrust_along_body_z(rng: np.random.Generator) -> None:
    n = 500
    x = np.zeros((n, NX))
    x[:, Q] = _random_quats(rng, n)
    f = rng.uniform(0.0, 0.02, n)
    u = np.column_stack((f, np.zeros((n, 2))))
    params = replace(PARAMS, drag_translational=0.0)
    xd = dynamics(x, u, params)
    bz = quat_to_rotmat(x[:, Q])[:, :, 2]
    expected = f[:, None] * bz / params.mass - np.array([0.0, 0.0, params.gravity])
    np.testing.assert_allclose(xd[:, V], expected, rtol=1e-12, atol=1e-12)


def test_torques_about_body_x_and_y_only() -> None:
    u = np.array([PARAMS.weight, 2e-7, -3e-7])
    xd = dynamics(make_state(), u, PARAMS)
    ixx, iyy, _ = PARAMS.inertia
    np.testing.assert_allclose(xd[W], [2e-7 / ixx, -3e-7 / iyy, 0.0], rtol=1e-12, atol=0)


def test_quadratic_rotational_drag() -> None:
    w = np.array([30.0, -20.0, 10.0])
    xd = dynamics(make_state(omega=w), np.zeros(3), replace(PARAMS, inertia=(1e-7, 1e-7, 1e-7)))
    # equal inertia: no gyroscopic term; drag -c w |w| per axis
    np.testing.assert_allclose(xd[W], -PARAMS.drag_rotational * w * np.abs(w) / 1e-7, rtol=1e-12)


def test_gyroscopic_term_matches_euler_equations(rng: np.random.Generator) -> None:
    params = RobotParams(inertia=(3e-8, 5e-8, 7e-8), drag_rotational=0.0)
    n = 1000
    x = _random_states(rng, n)
    u = np.column_stack((rng.uniform(0, 0.01, n), rng.uniform(-1e-6, 1e-6, (n, 2))))
    tau_ext = rng.uniform(-1e-6, 1e-6, (n, 3))
    xd = dynamics(x, u, params, tau_ext=tau_ext)
    tau = np.column_stack((u[:, 1:], np.zeros(n))) + tau_ext
    expected = _euler_equations(x[:, W], tau, params.inertia_vec)
    np.testing.assert_allclose(xd[:, W], expected, rtol=1e-10, atol=1e-9)


def test_quaternion_kinematics(rng: np.random.Generator) -> None:
    """q_dot = 0.5 q ⊗ [0, omega] with omega in the body frame."""
    x = _random_states(rng, 200)
    xd = dynamics(x, np.zeros(3), PARAMS)
    w4 = np.column_stack((np.zeros(200), x[:, W]))
    np.testing.assert_allclose(xd[:, Q], 0.5 * quat_mul(x[:, Q], w4), rtol=1e-12, atol=1e-12)


def test_constant_body_rate_matches_quat_exp() -> None:
    """About a principal axis the rate stays constant and q(t) = q0 ⊗ exp(omega t)."""
    params = replace(PARAMS, drag_rotational=0.0)
    w = np.array([0.0, 0.0, 25.0])
    q0 = quat_exp(np.array([0.3, -0.2, 0.1]))
    x = make_state(q=q0, omega=w)
    u = hover_input(0.0)
    for _ in range(1000):
        x = rk4_step(x, u, 1e-3, params)
    np.testing.assert_allclose(x[W], w, atol=1e-12)
    np.testing.assert_allclose(x[Q], quat_mul(q0, quat_exp(w * 1.0)), atol=1e-9)


def test_torque_free_tumble_conserves_norm_energy_and_momentum() -> None:
    """Long torque-free integration of an asymmetric body spinning about all three axes."""
    params = RobotParams(inertia=(3e-8, 5e-8, 7e-8), drag_rotational=0.0, drag_translational=0.0)
    x = make_state(omega=(8.0, 0.5, -6.0))
    i = params.inertia_vec

    def invariants(s: np.ndarray) -> tuple[np.ndarray, float]:
        w = s[W]
        momentum_world = quat_to_rotmat(s[Q]) @ (i * w)
        return momentum_world, 0.5 * float(w @ (i * w))

    l0, e0 = invariants(x)
    u = np.zeros(3)
    for _ in range(10_000):  # 10 s at 1 kHz, ~20 turns
        x = rk4_step(x, u, 1e-3, params, normalize=False)
    l1, e1 = invariants(x)
    assert abs(np.linalg.norm(x[Q]) - 1.0) < 1e-9
    assert np.max(np.abs(x[W] - [8.0, 0.5, -6.0])) > 0.1  # the rate did precess
    np.testing.assert_allclose(l1, l0, rtol=0, atol=1e-9 * float(np.linalg.norm(l0)))
    assert e1 == pytest.approx(e0, rel=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_rk4_is_fourth_order(seed: int) -> None:
    # the rotational drag omega |omega| is only C1 where a rate crosses zero, which lowers
    # the observed order there; the order is checked on the smooth remainder of the model
    params = replace(PARAMS, drag_rotational=0.0)
    x0 = _random_states(np.random.default_rng(seed), 1)[0]
    u = np.array([0.01, 1e-7, -1e-7])

    def run(dt: float, t_end: float = 0.2) -> np.ndarray:
        x = x0
        for _ in range(round(t_end / dt)):
            x = rk4_step(x, u, dt, params, normalize=False)
        return x

    ref = run(1e-4)
    e1 = np.linalg.norm(run(4e-3) - ref)
    e2 = np.linalg.norm(run(2e-3) - ref)
    assert 12.0 < e1 / e2 < 20.0


def test_batching_and_broadcasting(rng: np.random.Generator) -> None:
    x = _random_states(rng, 31)
    u = np.column_stack((rng.uniform(0, 0.01, 31), rng.uniform(-1e-6, 1e-6, (31, 2))))
    tau_ext = rng.uniform(-1e-6, 1e-6, 3)
    batched = rk4_step(x, u, 1e-3, PARAMS, tau_ext=tau_ext)
    single = np.stack([rk4_step(x[k], u[k], 1e-3, PARAMS, tau_ext=tau_ext) for k in range(31)])
    np.testing.assert_allclose(batched, single, rtol=1e-14, atol=1e-15)
    # a (2, 31) batch, and disturbances with more leading dimensions than the state
    xx = np.stack((x, x))
    assert dynamics(xx, u, PARAMS).shape == (2, 31, NX)
    f_ext = rng.uniform(-1e-3, 1e-3, (5, 3))
    out = dynamics(x[0], u[0], PARAMS, f_ext=f_ext)
    assert out.shape == (5, NX)
    for k in range(5):
        np.testing.assert_allclose(out[k], dynamics(x[0], u[0], PARAMS, f_ext=f_ext[k]))


def test_external_force_and_torque() -> None:
    f_ext = np.array([1e-3, -2e-3, 3e-3])
    tau_ext = np.array([1e-7, -1e-7, 2e-7])
    xd = dynamics(make_state(), hover_input(PARAMS.weight), PARAMS, f_ext=f_ext, tau_ext=tau_ext)
    np.testing.assert_allclose(xd[V], f_ext / PARAMS.mass, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(xd[W], tau_ext / PARAMS.inertia_vec, rtol=1e-12)


def test_simulate_shape_and_first_state() -> None:
    x0 = np.stack([make_state(), make_state(p=(1, 2, 3))])
    traj = simulate(x0, hover_input(PARAMS.weight), 1e-3, 7, PARAMS)
    assert traj.shape == (8, 2, NX)
    np.testing.assert_array_equal(traj[0], x0)


def test_perturbed_params() -> None:
    p = PARAMS.perturbed(mass_scale=1.1, inertia_scale=0.9, arm_scale=1.05)
    assert p.mass == pytest.approx(1.1 * PARAMS.mass)
    assert p.inertia == pytest.approx(tuple(0.9 * i for i in PARAMS.inertia))
    assert (p.arm_x, p.arm_y) == pytest.approx((1.05 * 0.015, 1.05 * 0.015))
    assert p.drag_translational == PARAMS.drag_translational
