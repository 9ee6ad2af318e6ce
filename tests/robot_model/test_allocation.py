"""Unit-force allocation of the supplement: standard map and non-negative allocation."""

from __future__ import annotations

import numpy as np
import pytest

from robot_model import (
    A_PRIME,
    allocate_unit_forces,
    forces_to_wrench,
    load_robot_params,
    standard_map,
)

PARAMS = load_robot_params()
LX, LY = PARAMS.arm_x, PARAMS.arm_y
TAU_SCALE = 4 * LX * PARAMS.weight / 4  # torque of one hover share over the full arm


def _delta(u: np.ndarray, tau_ext: np.ndarray | None = None) -> np.ndarray:
    """delta = A' u' of the supplement, written out from its equations."""
    tx, ty = u[..., 1], u[..., 2]
    if tau_ext is not None:
        tx, ty = tx - tau_ext[..., 0], ty - tau_ext[..., 1]
    u_prime = 0.25 * np.stack((tx / LX, ty / LY), axis=-1)
    return u_prime @ A_PRIME.T


def _random_inputs(rng: np.random.Generator, n: int, tau_mult: float) -> np.ndarray:
    return np.column_stack((rng.uniform(0.0, 2.0 * PARAMS.weight, n),
                            rng.uniform(-tau_mult * TAU_SCALE, tau_mult * TAU_SCALE, (n, 2))))


def test_standard_map_matches_forces_to_wrench(rng: np.random.Generator) -> None:
    f = rng.uniform(0, 5e-3, (100, 4))
    a = standard_map(LX, LY)
    assert a.shape == (3, 4)
    np.testing.assert_allclose(forces_to_wrench(f, LX, LY), f @ a.T, rtol=1e-14, atol=1e-18)
    # module 2 alone (at +l_y, +l_x in body x, y) rolls positive about x, pitches negative about y
    np.testing.assert_allclose(forces_to_wrench(np.array([0, 1e-3, 0, 0]), LX, LY),
                               [1e-3, LX * 1e-3, -LY * 1e-3])


def test_round_trip_when_no_raise_is_needed(rng: np.random.Generator) -> None:
    u = _random_inputs(rng, 20_000, 1.0)
    f = allocate_unit_forces(u, LX, LY)
    no_raise = 0.25 * u[:, 0] >= -np.min(_delta(u), axis=-1)
    assert 1000 < no_raise.sum() < 19_000  # both cases are well represented
    np.testing.assert_allclose(forces_to_wrench(f[no_raise], LX, LY), u[no_raise],
                               rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(f[no_raise], 0.25 * u[no_raise, :1] + _delta(u[no_raise]),
                               rtol=1e-12, atol=1e-18)


def test_torques_exact_and_forces_non_negative_under_large_requests(
        rng: np.random.Generator) -> None:
    u = _random_inputs(rng, 20_000, 50.0)  # torques up to 50x what hover thrust can give
    u[::4, 0] = 0.0
    u[1::4, 0] = -rng.uniform(0, PARAMS.weight, len(u[1::4]))  # negative thrust: treated as 0
    f = allocate_unit_forces(u, LX, LY)
    assert np.all(f >= -1e-18)
    w = forces_to_wrench(f, LX, LY)
    np.testing.assert_allclose(w[:, 1:], u[:, 1:], rtol=1e-12, atol=1e-18)
    # the collective share is raised no more than needed: the smallest force is then zero,
    # and thrust is never below the (non-negative) command
    raised = 0.25 * np.maximum(u[:, 0], 0) < -np.min(_delta(u), axis=-1)
    assert raised.sum() > 10_000
    np.testing.assert_allclose(np.min(f[raised], axis=-1), 0.0, atol=1e-18)
    assert np.all(w[:, 0] >= np.maximum(u[:, 0], 0.0) - 1e-15)
    assert np.all(w[raised, 0] > np.maximum(u[raised, 0], 0.0))


def test_zero_and_negative_thrust() -> None:
    np.testing.assert_array_equal(allocate_unit_forces(np.zeros(3), LX, LY), np.zeros(4))
    np.testing.assert_array_equal(allocate_unit_forces(np.array([-1e-3, 0, 0]), LX, LY),
                                  np.zeros(4))
    f = allocate_unit_forces(np.array([0.0, 1e-6, 0.0]), LX, LY)
    np.testing.assert_allclose(f, [0.0, 1e-6 / (2 * LX), 1e-6 / (2 * LX), 0.0], rtol=1e-12)


def test_hover_is_an_equal_split() -> None:
    f = allocate_unit_forces(np.array([PARAMS.weight, 0.0, 0.0]), LX, LY)
    np.testing.assert_allclose(f, PARAMS.weight / 4 * np.ones(4), rtol=1e-15)


def test_external_torque_compensation(rng: np.random.Generator) -> None:
    n = 5000
    u = _random_inputs(rng, n, 1.0)
    tau_ext = rng.uniform(-0.5 * TAU_SCALE, 0.5 * TAU_SCALE, (n, 3))
    f = allocate_unit_forces(u, LX, LY, tau_ext=tau_ext)
    assert np.all(f >= -1e-18)
    w = forces_to_wrench(f, LX, LY)
    # actuator torque plus the external torque is the commanded torque
    np.testing.assert_allclose(w[:, 1:] + tau_ext[:, :2], u[:, 1:], rtol=1e-10, atol=1e-18)
    no_raise = 0.25 * u[:, 0] >= -np.min(_delta(u, tau_ext), axis=-1)
    assert no_raise.sum() > 100
    np.testing.assert_allclose(w[no_raise, 0], u[no_raise, 0], rtol=1e-12)
    # compensation equals allocating the torque difference without tau_ext
    u_minus = u.copy()
    u_minus[:, 1:] -= tau_ext[:, :2]
    np.testing.assert_allclose(f, allocate_unit_forces(u_minus, LX, LY), rtol=1e-12, atol=1e-18)


def test_batched_and_broadcast(rng: np.random.Generator) -> None:
    u = _random_inputs(rng, 12, 2.0).reshape(3, 4, 3)
    f = allocate_unit_forces(u, LX, LY, tau_ext=np.array([1e-7, -1e-7, 0.0]))
    assert f.shape == (3, 4, 4)
    for i in range(3):
        for j in range(4):
            np.testing.assert_allclose(
                f[i, j], allocate_unit_forces(u[i, j], LX, LY, np.array([1e-7, -1e-7, 0.0])))


@pytest.mark.parametrize(("lx", "ly"), [(0.015, 0.015), (0.012, 0.018)])
def test_unequal_arms(rng: np.random.Generator, lx: float, ly: float) -> None:
    u = np.column_stack((np.full(500, 3 * PARAMS.weight), rng.uniform(-1e-5, 1e-5, (500, 2))))
    f = allocate_unit_forces(u, lx, ly)
    np.testing.assert_allclose(forces_to_wrench(f, lx, ly), u, rtol=1e-12, atol=1e-18)
