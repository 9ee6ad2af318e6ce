"""Generic unscented-transform and Kalman-update math on NumPy arrays.

Merwe's scaled sigma points and weights, the weighted mean and covariance of a sigma set,
the Joseph-form update for H = [I_m 0], and fast Cholesky factor and inverse of small
matrices. Nothing here knows the filter's state layout.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np


def merwe_weights(n: int, alpha: float, beta: float,
                  kappa: float) -> tuple[float, np.ndarray, np.ndarray]:
    """(lambda, Wm (2n+1,), Wc (2n+1,)) of Merwe's scaled sigma points."""
    lam = alpha * alpha * (n + kappa) - n
    wm = np.full(2 * n + 1, 0.5 / (n + lam))
    wc = wm.copy()
    wm[0] = lam / (n + lam)
    wc[0] = lam / (n + lam) + 1.0 - alpha * alpha + beta
    return lam, wm, wc


def sigma_points(x: np.ndarray, p: np.ndarray, scale: float, out: np.ndarray) -> np.ndarray:
    """Sigma points as columns: out (n, 2n+1) = [x, x + L_l, x - L_l], L = chol(scale P).

    Raises numpy.linalg.LinAlgError when P is not positive definite.
    """
    n = x.shape[0]
    low = np.linalg.cholesky(p * scale)
    out[:, 0] = x
    np.add(x[:, None], low, out=out[:, 1:n + 1])
    np.subtract(x[:, None], low, out=out[:, n + 1:])
    return out


def weighted_mean_cov(sig: np.ndarray, wm: np.ndarray, wc: np.ndarray,
                      noise: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (n,) and covariance (n, n) of columns sig (n, 2n+1), plus noise.

    noise: (n, n), or (n,) for a diagonal.
    """
    mean = sig @ wm
    d = sig - mean[:, None]
    cov = (d * wc) @ d.T
    if noise.ndim == 1:
        cov.ravel()[:: cov.shape[0] + 1] += noise
    else:
        cov += noise
    return mean, cov


def joseph_update(x: np.ndarray, p: np.ndarray, y: np.ndarray,
                  r: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Kalman update with H = [I_m 0] (m = len(y)) in Joseph form.

    x (n,) mean, p (n, n), y (m,) innovation z - H x, r (m, m). Returns (x+, P+, NIS)
    with K = P H^T S^-1, S = H P H^T + R, P+ = (I - K H) P (I - K H)^T + K R K^T.
    """
    m = y.shape[0]
    n = p.shape[0]
    s = p[:m, :m] + r
    rhs = np.empty((m, n + 1))
    rhs[:, :n] = p[:m, :]
    rhs[:, n] = y
    sol = np.linalg.solve(s, rhs)
    kt = sol[:, :n]              # K^T = S^-1 H P (S symmetric)
    k = kt.T
    nis = float(y @ sol[:, n])
    ikh = np.eye(n)
    ikh[:, :m] -= k
    p_new = ikh @ p @ ikh.T
    p_new += k @ r @ kt
    p_new = 0.5 * (p_new + p_new.T)
    return x + k @ y, p_new, nis


_CHOLESKY_LO: Callable[[np.ndarray], np.ndarray] | None
_INV: Callable[[np.ndarray], np.ndarray] | None
try:  # the gufuncs behind numpy.linalg.cholesky / inv, without ~8 us of Python wrapping
    from numpy.linalg import _umath_linalg

    _CHOLESKY_LO = _umath_linalg.cholesky_lo
    _INV = _umath_linalg.inv
except (ImportError, AttributeError):  # pragma: no cover - other NumPy layouts
    _CHOLESKY_LO = _INV = None

# the gufuncs fill a failed result with NaN and raise the FP "invalid" flag; `_cholesky`
# and `_inverse` then raise LinAlgError themselves, so that warning carries no information
for _name in ("cholesky_lo", "inv"):
    warnings.filterwarnings("ignore", message=f"invalid value encountered in {_name}",
                            category=RuntimeWarning)


def _inverse(a: np.ndarray) -> np.ndarray:
    """Inverse of a (n, n); LinAlgError when a is singular."""
    if _INV is not None:
        try:
            inv = _INV(a)
        except FloatingPointError:
            return np.linalg.inv(a)
        if inv[0, 0] == inv[0, 0]:
            return inv
    return np.linalg.inv(a)


def _cholesky(a: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of a (n, n); LinAlgError when a is not positive definite."""
    if _CHOLESKY_LO is not None:
        try:
            low = _CHOLESKY_LO(a)
        except FloatingPointError:   # np.seterr(invalid="raise") in force
            return np.linalg.cholesky(a)
        if low[-1, -1] == low[-1, -1]:   # not NaN
            return low
    return np.linalg.cholesky(a)
