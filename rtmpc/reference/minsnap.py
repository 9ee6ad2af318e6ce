"""Minimum-snap piecewise polynomials through waypoints at given times.

Each piece is a polynomial of degree `degree` (default 9) in the local time tau = (t - t_k) / T_k
in [0, 1], per axis. The coefficients minimise sum_k int |d^4 p / dt^4|^2 dt subject to:
the positions at every waypoint; at a *stop* waypoint, velocity, acceleration, jerk and snap
equal zero (the robot hovers there: F = m g, no torque); at a free waypoint, continuity of the
derivatives 1..`continuity` (default 6), or a given derivative value (e.g. a velocity) instead
of continuity for that order. Degree 9 lets a piece join two stops with zero snap at both ends,
so the torques of the flat inputs start and end at zero. The problem is an equality-constrained
QP solved through its KKT system, the same matrix for the three axes.

Units: t in s, p in m; derivative order n is in m / s^n.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from math import factorial

import numpy as np

SNAP = 4
STOP_ORDERS = (1, 2, 3, 4)


@dataclass(frozen=True)
class PiecewisePoly:
    """A piecewise polynomial trajectory in R^3.

    times: (K + 1,) knot times (s), strictly increasing.
    coeffs: (K, degree + 1, 3), coefficients of tau^i of piece k, tau = (t - t_k) / T_k.
    """

    times: np.ndarray
    coeffs: np.ndarray

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])

    @property
    def degree(self) -> int:
        return int(self.coeffs.shape[1] - 1)

    def evaluate(self, t: np.ndarray, order: int = 0) -> np.ndarray:
        """d^order p / dt^order at times t (n,) -> (n, 3); t is clipped to the knot range."""
        t = np.clip(np.asarray(t, dtype=float), self.times[0], self.times[-1])
        k = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        span = self.times[k + 1] - self.times[k]
        tau = (t - self.times[k]) / span
        n = self.degree + 1
        powers = np.arange(n)
        factor = np.array([float(_falling(int(i), order)) for i in powers])
        expo = np.maximum(powers - order, 0)
        basis = factor[None, :] * tau[:, None] ** expo[None, :]  # (n_t, n)
        out = np.einsum("ti,tij->tj", basis, self.coeffs[k])
        return out / span[:, None] ** order


def _falling(i: int, n: int) -> int:
    """i (i-1) ... (i-n+1), the n-th derivative factor of tau^i (0 when n > i)."""
    if n > i:
        return 0
    return factorial(i) // factorial(i - n)


def _row(degree: int, order: int, tau: float) -> np.ndarray:
    """Row r with r . c = d^order/dtau^order sum_i c_i tau^i at tau."""
    r = np.zeros(degree + 1)
    for i in range(order, degree + 1):
        r[i] = _falling(i, order) * tau ** (i - order)
    return r


def _snap_hessian(degree: int) -> np.ndarray:
    """H with c^T H c = int_0^1 (d^4/dtau^4 sum c_i tau^i)^2 dtau."""
    n = degree + 1
    h = np.zeros((n, n))
    for i in range(SNAP, n):
        for j in range(SNAP, n):
            h[i, j] = _falling(i, SNAP) * _falling(j, SNAP) / (i + j - 2 * SNAP + 1)
    return h


def min_snap(
    times: Sequence[float] | np.ndarray,
    positions: np.ndarray,
    stops: Sequence[bool],
    fixed: Sequence[Mapping[int, np.ndarray]] | None = None,
    degree: int = 9,
    continuity: int = 6,
) -> PiecewisePoly:
    """Minimum-snap trajectory through `positions` (K + 1, 3) at `times` (K + 1,).

    stops[k]: the robot is at rest at waypoint k (derivatives 1..4 are zero; the first and
    last waypoints must be stops). fixed[k]: {order: value (3,)} derivatives imposed at a free
    waypoint. Raises ValueError on inconsistent input.
    """
    t = np.asarray(times, dtype=float)
    p = np.asarray(positions, dtype=float)
    nk = len(t) - 1
    if nk < 1 or p.shape != (nk + 1, 3):
        raise ValueError(f"need >= 2 waypoints with (K+1, 3) positions, got {p.shape}")
    if np.any(np.diff(t) <= 0):
        raise ValueError("waypoint times must be strictly increasing")
    if len(stops) != nk + 1 or not (stops[0] and stops[-1]):
        raise ValueError("stops must give one flag per waypoint, first and last True")
    if not SNAP <= continuity <= degree - 1 or degree < 2 * SNAP + 1:
        raise ValueError(f"degree {degree} / continuity {continuity} unsupported")
    fixed = list(fixed) if fixed is not None else [{} for _ in range(nk + 1)]
    span = np.diff(t)
    n = degree + 1
    nvar = nk * n

    rows: list[np.ndarray] = []
    rhs: list[np.ndarray] = []

    def add(entries: list[tuple[int, np.ndarray]], value: np.ndarray) -> None:
        r = np.zeros(nvar)
        for k, coeff_row in entries:
            r[k * n:(k + 1) * n] += coeff_row
        rows.append(r)
        rhs.append(np.asarray(value, dtype=float))

    zero = np.zeros(3)
    for k in range(nk):
        add([(k, _row(degree, 0, 0.0))], p[k])
        add([(k, _row(degree, 0, 1.0))], p[k + 1])
    for w in range(nk + 1):
        given = {int(o): np.asarray(v, dtype=float) for o, v in fixed[w].items()}
        if stops[w]:
            given.update({o: zero for o in STOP_ORDERS})
            orders = list(STOP_ORDERS)
        else:
            orders = list(range(1, continuity + 1))
        for o in orders:
            if o in given:
                # value imposed on each adjacent piece (scaled to tau units)
                if w > 0:
                    add([(w - 1, _row(degree, o, 1.0))], given[o] * span[w - 1] ** o)
                if w < nk:
                    add([(w, _row(degree, o, 0.0))], given[o] * span[w] ** o)
            elif 0 < w < nk:
                # continuity of d^o/dt^o: left piece end = right piece start
                left = _row(degree, o, 1.0) / span[w - 1] ** o
                right = _row(degree, o, 0.0) / span[w] ** o
                scale = (span[w - 1] * span[w]) ** (0.5 * o)
                add([(w - 1, left * scale), (w, -right * scale)], zero)
    a = np.vstack(rows)
    b = np.vstack(rhs)
    norms = np.linalg.norm(a, axis=1, keepdims=True)
    a, b = a / norms, b / norms
    hess = np.zeros((nvar, nvar))
    hs = _snap_hessian(degree)
    weights = span ** (1 - 2 * SNAP)
    weights = weights / weights.max()
    for k in range(nk):
        hess[k * n:(k + 1) * n, k * n:(k + 1) * n] = weights[k] * hs
    m = a.shape[0]
    if m > nvar:
        raise ValueError(f"over-constrained: {m} conditions for {nvar} coefficients")
    # null-space method: c = c_p + N z keeps the conditions exact; minimise over z
    qmat, rmat = np.linalg.qr(a.T, mode="complete")
    rank = int(np.sum(np.abs(np.diag(rmat[:m])) > 1e-10 * np.abs(rmat[0, 0])))
    if rank < m:
        raise ValueError(f"waypoint conditions are redundant or contradictory (rank {rank} < {m})")
    q1, nsp = qmat[:, :m], qmat[:, m:]
    c_p = q1 @ np.linalg.solve(rmat[:m].T, b)
    if nsp.shape[1] > 0:
        red = nsp.T @ hess @ nsp
        z = np.linalg.solve(red, -(nsp.T @ hess @ c_p))
        c = c_p + nsp @ z
    else:
        c = c_p
    resid = float(np.max(np.abs(a @ c - b)))
    if resid > 1e-9 * max(1.0, float(np.max(np.abs(c)))):
        raise ValueError(f"waypoint conditions cannot be met (residual {resid:.3g})")
    return PiecewisePoly(times=t.copy(), coeffs=c.reshape(nk, n, 3))
