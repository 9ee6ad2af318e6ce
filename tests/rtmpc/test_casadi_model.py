"""The CasADi dynamics equal the NumPy dynamics (one model, two consumers)."""

from __future__ import annotations

import numpy as np
import pytest

from robot_model import RobotParams, load_robot_params, rk4_step
from robot_model.dynamics import dynamics
from rtmpc.problem import casadi_dynamics, casadi_rk4


def _random_states(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    x = np.empty((n, 13))
    x[:, 0:3] = rng.uniform(-1.0, 1.0, (n, 3))
    x[:, 3:6] = rng.uniform(-3.0, 3.0, (n, 3))
    q = rng.normal(size=(n, 4))
    x[:, 6:10] = q / np.linalg.norm(q, axis=1, keepdims=True)
    x[:, 10:13] = rng.uniform(-40.0, 40.0, (n, 3))  # includes flip rates, both signs
    u = np.column_stack((rng.uniform(0.0, 0.02, n), rng.uniform(-1e-4, 1e-4, (n, 2))))
    return x, u


@pytest.mark.parametrize("params", [load_robot_params(),
                                    RobotParams().perturbed(1.1, 0.9, 1.05)])
def test_dynamics_equal_numpy(params: RobotParams) -> None:
    rng = np.random.default_rng(1)
    x, u = _random_states(rng, 200)
    f = casadi_dynamics(params)
    ref = dynamics(x, u, params)
    got = np.asarray(f(x.T, u.T)).T
    scale = np.maximum(1.0, np.abs(ref))
    assert np.max(np.abs(got - ref) / scale) < 1e-9


@pytest.mark.parametrize(("dt", "substeps"), [(0.005, 1), (0.05, 1), (0.05, 4)])
def test_rk4_equal_numpy(dt: float, substeps: int) -> None:
    params = load_robot_params()
    rng = np.random.default_rng(2)
    x, u = _random_states(rng, 100)
    F = casadi_rk4(params, dt, substeps)
    ref = x.copy()
    for _ in range(substeps):
        ref = rk4_step(ref, u, dt / substeps, params)
    got = np.asarray(F(x.T, u.T)).T
    assert np.max(np.abs(got - ref) / np.maximum(1.0, np.abs(ref))) < 1e-9


def test_rk4_without_normalisation_keeps_raw_step() -> None:
    params = load_robot_params()
    rng = np.random.default_rng(3)
    x, u = _random_states(rng, 20)
    F = casadi_rk4(params, 0.05, normalize=False)
    ref = rk4_step(x, u, 0.05, params, normalize=False)
    got = np.asarray(F(x.T, u.T)).T
    assert np.max(np.abs(got - ref) / np.maximum(1.0, np.abs(ref))) < 1e-9
    # fast rotations make the raw step leave the unit sphere: the flag does something
    assert np.max(np.abs(np.linalg.norm(got[:, 6:10], axis=1) - 1.0)) > 1e-6


def test_bad_step_refused() -> None:
    with pytest.raises(ValueError, match="dt > 0"):
        casadi_rk4(RobotParams(), 0.0)
