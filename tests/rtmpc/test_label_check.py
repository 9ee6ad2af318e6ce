"""rtmpc.evaluation.label_check: the NMPC against its tangential predictor, with a stand-in NMPC."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np

from robot_model import input_polytope, load_robot_params
from rtmpc.evaluation import compare, rms_by_bin
from rtmpc.expert import input_scale

PARAMS = load_robot_params()
U_SET = input_polytope(PARAMS.arm_x, PARAMS.arm_y, np.full(4, 3.0e-3))
SCALE = input_scale(PARAMS)
T = 40
DT = 0.005


class CurvedNmpc:
    """u*(x) = u_mpc + K (x - x_mpc) + c |x - x_mpc|^2 e_F: first order exactly K."""

    def __init__(self, x_mpc: np.ndarray, u_mpc: np.ndarray, K: np.ndarray, c: float) -> None:
        self.x_mpc, self.u_mpc, self.K, self.c = x_mpc, u_mpc, K, c

    def reset(self) -> None:
        pass

    def solve(self, x: np.ndarray, t: float, ref: Any) -> Any:
        k = round(t / DT)
        d = x - self.x_mpc[k]
        u = self.u_mpc[k] + self.K[k] @ d + np.array([self.c * float(d @ d), 0.0, 0.0])
        return SimpleNamespace(u0=u, stats=SimpleNamespace(success=True))


def _demo() -> tuple[np.ndarray, ...]:
    t = DT * np.arange(T)
    x = np.zeros((T, 13))
    x[:, 2] = 0.1
    x[:, 6] = 1.0
    u = np.tile([PARAMS.mass * PARAMS.gravity, 0.0, 0.0], (T, 1))
    K = np.random.default_rng(1).normal(size=(T, 3, 13)) * np.array([1e-3, 1e-7, 1e-7])[:, None]
    # no attitude draws: the renormalised quaternion would make the step not exactly linear
    dx = np.array([0.01, 0.01, 0.01, 0.05, 0.05, 0.05, 0.0, 0.0, 0.0, 0.0, 0.5, 0.5, 0.2])
    return t, x, u, K, dx


def test_a_curved_nmpc_errs_as_the_square_of_the_perturbation() -> None:
    t, x, u, K, dx = _demo()
    ref = SimpleNamespace(duration=float(t[-1]))
    res = compare(CurvedNmpc(x, u, K, c=0.5), ref, t, x, u, K, dx, [0.5, 1.0], U_SET, SCALE)
    e_half, e_one = res[0.5]["error"], res[1.0]["error"]
    assert np.all(res[1.0]["ok"])
    # no label clipped here: the error is the curvature term alone, 4x for twice the step
    np.testing.assert_allclose(e_one[:, 0], 4.0 * e_half[:, 0], rtol=1e-6)
    np.testing.assert_allclose(e_one[:, 1:], 0.0, atol=1e-12)
    assert np.all(e_one[:, 0] > 0)


def test_an_nmpc_that_is_its_predictor_leaves_no_error() -> None:
    t, x, u, K, dx = _demo()
    ref = SimpleNamespace(duration=float(t[-1]))
    res = compare(CurvedNmpc(x, u, K, c=0.0), ref, t, x, u, K, dx, [1.0], U_SET, SCALE)
    np.testing.assert_allclose(res[1.0]["error"], 0.0, atol=1e-12)
    assert np.abs(res[1.0]["feedback"]).max() > 0


def test_rms_by_bin() -> None:
    t = np.arange(10) * 0.1
    e = np.ones((10, 3))
    e[5:] = 3.0
    rows = rms_by_bin(t, e, 0.5)
    assert [(round(a, 1), round(b, 1)) for a, b, _ in rows] == [(0.0, 0.5), (0.5, 1.0)]
    np.testing.assert_allclose(rows[0][2], 1.0)
    np.testing.assert_allclose(rows[1][2], 3.0)
