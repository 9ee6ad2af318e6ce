"""Allocation to amplitudes: equal to the foundation's chain, round trips, clamps."""

from __future__ import annotations

import numpy as np
import pytest

from flight_server.control import AmplitudeAllocator
from robot_model import RobotParams, allocate_unit_forces, forces_to_wrench, load_actuators

ROBOT = RobotParams()
BANK, _ = load_actuators()
LX, LY = ROBOT.arm_x, ROBOT.arm_y


def _random_u(rng: np.random.Generator, n: int, scale: float = 1.0) -> np.ndarray:
    u = np.empty((n, 3))
    u[:, 0] = rng.uniform(-1e-3, 1.6e-2 * scale, n)
    u[:, 1:] = rng.normal(scale=4e-5 * scale, size=(n, 2))
    return u


def test_equals_the_paper_chain_without_torque_priority() -> None:
    rng = np.random.default_rng(1)
    al = AmplitudeAllocator(BANK, ROBOT, torque_priority=False)
    for u in _random_u(rng, 500, scale=1.5):
        te = rng.normal(scale=1e-5, size=3)
        f = allocate_unit_forces(u, LX, LY, te)
        want = BANK.voltages(f)
        got = al(u, te)
        np.testing.assert_allclose(al.forces, f, rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)


def test_round_trip_through_forces_and_wrench() -> None:
    rng = np.random.default_rng(2)
    al = AmplitudeAllocator(BANK, ROBOT)
    n_checked = 0
    for u in _random_u(rng, 500, scale=0.5):
        te = rng.normal(scale=5e-6, size=3)
        v = al(u, te)
        if al.saturated or al.raised or al.lowered or u[0] <= 0:
            continue
        n_checked += 1
        produced = forces_to_wrench(BANK.forces(v), LX, LY)
        # the external torque is compensated: produced + tau_ext = commanded torque
        np.testing.assert_allclose(produced, [u[0], u[1] - te[0], u[2] - te[1]],
                                   rtol=1e-9, atol=1e-12)
    assert n_checked > 200


def test_non_negative_and_clamped() -> None:
    rng = np.random.default_rng(3)
    al = AmplitudeAllocator(BANK, ROBOT)
    for u in _random_u(rng, 500, scale=4.0):
        v = al(u, None)
        assert np.all(al.forces >= -1e-18)
        assert np.all(v >= 0.0) and np.all(v <= BANK.v_max + 1e-9)
        over = al.forces > BANK.f_max
        assert al.saturated == sum(1 << i for i in range(4) if over[i])
        np.testing.assert_allclose(v[over], BANK.v_max[over])


def test_full_thrust_saturates_every_module() -> None:
    al = AmplitudeAllocator(BANK, ROBOT, torque_priority=False)
    v = al(np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(v, BANK.v_max)
    assert al.saturated == 0b1111
    # with torque priority the collective drops to the weakest module's f_max: zero torque
    pri = AmplitudeAllocator(BANK, ROBOT)
    w = forces_to_wrench(BANK.forces(pri(np.array([1.0, 0.0, 0.0]))), LX, LY)
    assert pri.lowered and pri.saturated == 0
    assert w[0] == pytest.approx(4 * BANK.f_max.min(), rel=1e-9)
    np.testing.assert_allclose(w[1:], 0.0, atol=1e-15)


def test_large_torque_at_low_thrust_raises_the_collective() -> None:
    al = AmplitudeAllocator(BANK, ROBOT)
    v = al(np.array([0.0, 5e-5, 0.0]))
    assert al.raised and not al.saturated
    assert np.min(al.forces) == pytest.approx(0.0, abs=1e-18)
    produced = forces_to_wrench(BANK.forces(v), LX, LY)
    assert produced[1] == pytest.approx(5e-5, rel=1e-9)


def test_torque_priority_keeps_the_torque_when_thrust_saturates() -> None:
    u = np.array([0.017, 4e-5, -3e-5])  # near full thrust plus a torque
    pri = AmplitudeAllocator(BANK, ROBOT, torque_priority=True)
    raw = AmplitudeAllocator(BANK, ROBOT, torque_priority=False)
    w_pri = forces_to_wrench(BANK.forces(pri(u)), LX, LY)
    w_raw = forces_to_wrench(BANK.forces(raw(u)), LX, LY)
    assert pri.lowered and pri.saturated == 0
    np.testing.assert_allclose(w_pri[1:], u[1:], rtol=1e-9)
    assert w_pri[0] < u[0]
    assert raw.saturated != 0
    assert abs(w_raw[1] - u[1]) > 0.2 * abs(u[1])  # clipping distorts the torque


def test_out_buffer_and_zero() -> None:
    al = AmplitudeAllocator(BANK, ROBOT)
    buf = np.zeros(4)
    assert al(np.array([ROBOT.weight, 0.0, 0.0]), out=buf) is buf
    assert np.all(buf > 1000.0)
    z = al.zero()
    np.testing.assert_array_equal(z, np.zeros(4))
    assert al.saturated == 0 and not al.raised
