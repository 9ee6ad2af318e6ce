"""The actuator input polytope G u <= h agrees with the allocation and the f2v limits."""

from __future__ import annotations

import numpy as np
import pytest

from robot_model import (
    allocate_unit_forces,
    forces_to_wrench,
    input_polytope,
    load_actuators,
    load_robot_params,
    standard_map,
    torque_limits_at,
    unit_force_matrix,
)

PARAMS = load_robot_params()
LX, LY = PARAMS.arm_x, PARAMS.arm_y
BANK, _ = load_actuators()
F_MAX = BANK.f_max


def test_unit_force_matrix_is_a_right_inverse_of_the_standard_map() -> None:
    m = unit_force_matrix(LX, LY)
    np.testing.assert_allclose(standard_map(LX, LY) @ m, np.eye(3), atol=1e-15)


def test_polytope_matches_allocation(rng: np.random.Generator) -> None:
    g, h = input_polytope(LX, LY, F_MAX)
    assert g.shape == (8, 3) and h.shape == (8,)
    n = 50_000
    u = np.column_stack((rng.uniform(-0.2, 2.5, n) * PARAMS.weight,
                         rng.uniform(-1, 1, (n, 2)) * 2 * LX * float(np.max(F_MAX))))
    inside = np.all(u @ g.T <= h, axis=1)
    assert 1000 < inside.sum() < n - 1000
    f = allocate_unit_forces(u, LX, LY)
    # inside: the allocation needs no raise, reproduces u and respects every module's limit
    np.testing.assert_allclose(forces_to_wrench(f[inside], LX, LY), u[inside], rtol=1e-12,
                               atol=1e-18)
    assert np.all(f[inside] >= -1e-18)
    assert np.all(f[inside] <= F_MAX + 1e-15)
    # outside: the allocation either had to raise thrust or exceeds a module's f_max
    w = forces_to_wrench(f[~inside], LX, LY)
    raised = w[:, 0] > u[~inside, 0] + 1e-15
    over = np.any(f[~inside] > F_MAX + 1e-15, axis=1)
    assert np.all(raised | over)
    # and the allocated forces are what f2v can deliver exactly when inside
    v = BANK.voltages(f[inside])
    np.testing.assert_allclose(BANK.forces(v), f[inside], rtol=1e-9, atol=1e-15)


def test_polytope_with_a_minimum_force(rng: np.random.Generator) -> None:
    f_min = np.array([1e-4, 2e-4, 0.0, 3e-4])
    g, h = input_polytope(LX, LY, F_MAX, f_min)
    m = unit_force_matrix(LX, LY)
    u = np.column_stack((rng.uniform(0, 3, 5000) * PARAMS.weight,
                         rng.uniform(-1, 1, (5000, 2)) * 1e-4))
    inside = np.all(u @ g.T <= h, axis=1)
    fu = u @ m.T
    np.testing.assert_array_equal(inside, np.all((fu >= f_min) & (fu <= F_MAX), axis=1))


def test_hover_and_saccade_thrust_are_feasible() -> None:
    g, h = input_polytope(LX, LY, F_MAX)
    for scale in (1.0, 1.6):
        assert np.all(g @ np.array([scale * PARAMS.weight, 0.0, 0.0]) < h)


@pytest.mark.parametrize("scale", [0.3, 1.0, 1.6, 2.0])
def test_torque_limits_lie_on_the_polytope_boundary(scale: float) -> None:
    thrust = scale * PARAMS.weight
    tx, ty = torque_limits_at(thrust, LX, LY, F_MAX)
    room = min(thrust / 4, float(np.min(F_MAX)) - thrust / 4)
    assert tx == pytest.approx(4 * LX * room, rel=1e-12)
    assert ty == pytest.approx(4 * LY * room, rel=1e-12)
    # with equal f_max on every module the limits are exactly on the boundary
    fm = np.full(4, float(np.min(F_MAX)))
    g, h = input_polytope(LX, LY, fm)
    for u in ([thrust, tx, 0.0], [thrust, -tx, 0.0], [thrust, 0.0, ty], [thrust, 0.0, -ty]):
        slack = h - g @ np.asarray(u)
        assert np.min(slack) == pytest.approx(0.0, abs=1e-15)
        beyond = np.asarray(u) * np.array([1.0, 1.001, 1.001])
        assert np.min(h - g @ beyond) < 0


def test_torque_limits_vanish_without_thrust_or_beyond_f_max() -> None:
    assert torque_limits_at(0.0, LX, LY, F_MAX) == (0.0, 0.0)
    assert torque_limits_at(-1e-3, LX, LY, F_MAX) == (0.0, 0.0)
    assert torque_limits_at(4 * float(np.max(F_MAX)) + 1e-3, LX, LY, F_MAX) == (0.0, 0.0)
