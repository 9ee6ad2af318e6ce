"""A robot resting tilted on its legs settles flat (gravity tips it onto all four feet)."""

from __future__ import annotations

import math

import numpy as np

from plant_emulator import PlantCore, load_scenario
from plant_emulator.body.ground import _settle
from robot_model import (
    body_deviation_angle,
    euler_xyz_to_quat,
    load_actuators,
    load_robot_params,
    make_state,
    quat_to_rotmat,
)


def _heading(q: np.ndarray) -> float:
    r = quat_to_rotmat(q)
    return math.atan2(float(r[1, 0]), float(r[0, 0]))


def test_settle_removes_the_tilt_and_keeps_the_heading() -> None:
    q = euler_xyz_to_quat(np.array([0.2, -0.1, 1.0]))
    half = _settle(q, 0.5)
    flat = _settle(q, 1.0)
    tilt = float(body_deviation_angle(q))
    assert math.isclose(float(body_deviation_angle(half)), 0.5 * tilt, rel_tol=1e-9)
    assert float(body_deviation_angle(flat)) < 1e-9
    assert abs(_heading(flat) - _heading(q)) < math.radians(1.0)
    assert np.allclose(_settle(np.array([1.0, 0, 0, 0]), 1.0), [1.0, 0, 0, 0])


def test_a_robot_resting_tilted_settles_flat_within_a_few_time_constants() -> None:
    robot = load_robot_params()
    bank, dac = load_actuators()
    sc = load_scenario("nominal")
    q0 = euler_xyz_to_quat(np.array([math.radians(8.0), 0.0, 0.3]))
    plant = PlantCore(robot, bank, dac, sc, np.random.default_rng(3),
                      x0=make_state(q=tuple(q0)))
    plant.advance(10 * sc.ground.settle_time)
    x = plant.x
    assert plant.crash is None and x[2] == 0.0
    assert math.degrees(float(body_deviation_angle(x[6:10]))) < 0.1
