"""rtmpc.evaluation.fit_report: a policy's label error along the trajectory."""

from __future__ import annotations

import numpy as np
import pytest

from rtmpc.evaluation import format_report
from rtmpc.evaluation.fit_report import fit_report
from rtmpc.imitation import Normalization, Weights


def constant_policy(out_mean: np.ndarray, out_std: np.ndarray, hidden: int = 4) -> Weights:
    """A network whose output is out_mean for every input (last layer zero)."""
    layers = (np.ones((hidden, 14)), np.zeros(hidden), np.ones((hidden, hidden)),
              np.zeros(hidden), np.zeros((3, hidden)), np.zeros(3))
    return Weights(layers, Normalization(np.zeros(14), np.ones(14), out_mean, out_std), "tanh")


def test_bins_hold_the_squared_error_of_their_rows() -> None:
    rng = np.random.default_rng(0)
    n = 3000
    X = rng.normal(size=(n, 14))
    X[:, 13] = rng.uniform(0.0, 3.0, n)  # trajectory time (s)
    Y = rng.normal(size=(n, 3))
    Y[X[:, 13] >= 2.0] *= 3.0  # the last second fitted worse
    out_mean, out_std = np.array([0.5, 0.0, -0.2]), np.array([2.0, 1.0, 0.5])
    r = fit_report(constant_policy(out_mean, out_std), X, Y, bin_s=1.0)
    assert r.error.shape == (3, 3) and r.rows.sum() == n
    k = np.floor((X[:, 13] - X[:, 13].min()) / 1.0).astype(int)
    for b in range(3):
        m = k == b
        want = np.mean(((out_mean - Y[m]) / out_std) ** 2, axis=0)
        np.testing.assert_allclose(r.error[b], want, rtol=1e-12)
    assert np.all(r.error[2] > 5.0 * r.error[0])
    np.testing.assert_allclose(r.overall, np.mean(((out_mean - Y) / out_std) ** 2, axis=0))
    table = format_report(r, 1.0)
    assert table.count("\n") == 3 + 2 and "| all | 3000 |" in table


def test_bad_input_is_refused() -> None:
    w = constant_policy(np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="bin"):
        fit_report(w, np.zeros((2, 14)), np.zeros((2, 3)), bin_s=0.0)
    with pytest.raises(ValueError, match="expected"):
        fit_report(w, np.zeros((2, 13)), np.zeros((2, 3)))
