"""Parametric sensitivity K = d u*_0 / d x_0 of the ancillary NMPC (Methods, "Data augmentation
via parametric sensitivities"), at a found solution, without re-solving.

At a KKT point (w*, lam*) with active set A (all equalities plus the inequalities whose
multiplier exceeds `active_tol`), the implicit-function theorem on

    grad_w L(w, lam, x0) = 0,   g_A(w, x0) = 0,      L = f + lam' g

gives  [H  J_A'; J_A  0] [dw; dlam] = -[d(grad_w L)/dx0; d g_A/dx0] dx0.

H (Hessian of the Lagrangian), J (constraint Jacobian) and the parameter derivatives come from
CasADi; the sparse system is factorised once by SuperLU and solved for all 13 columns.
Cleaning the active set from the multipliers matters: ipopt leaves tiny positive multipliers on
every inactive inequality, and treating those as active (which is what differentiating the
nlpsol output does) returns all-zero sensitivities.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from robot_model import NU, NX
from rtmpc.expert.nmpc import INEQ_ROWS_PER_NODE, NlpProblem, NmpcSolution


class SensitivityError(ValueError):
    """The KKT system at a solution is singular (degenerate active set, LICQ fails)."""


@dataclass(frozen=True)
class Sensitivity:
    """K (3, 13) = d u0 / d x0 in SI units; the inequality rows taken as active (indices of g)."""

    K: np.ndarray
    active: np.ndarray
    residual: float

    @property
    def n_active(self) -> int:
        return int(self.active.size)


def _to_scipy(m: Any) -> Any:
    import scipy.sparse as sp  # scipy: loaded only when a sensitivity is computed

    sparsity = m.sparsity()
    rows, cols = sparsity.get_triplet()
    return sp.csc_matrix((np.asarray(m.nonzeros(), dtype=float), (rows, cols)),
                         shape=(m.size1(), m.size2()))


class KktSensitivity:
    """Evaluates K from the KKT system of an NlpProblem (built once per problem)."""

    def __init__(self, problem: NlpProblem, active_tol: float = 1e-6) -> None:
        import casadi as ca  # casadi: loaded only when a sensitivity is built

        self.problem = problem
        self.active_tol = active_tol
        lam = ca.SX.sym("lam", problem.g.numel())
        lag = problem.f + ca.dot(lam, problem.g)
        hess, grad = ca.hessian(lag, problem.w)
        self._fun = ca.Function(
            "kkt_parts", [problem.w, lam, problem.x0, problem.pref],
            [hess, ca.jacobian(problem.g, problem.w), ca.jacobian(grad, problem.x0),
             ca.jacobian(problem.g, problem.x0)])

    def active_set(self, sol: NmpcSolution) -> np.ndarray:
        """Rows of the input inequalities with multiplier > active_tol."""
        n_eq = self.problem.n_eq
        lam_in = sol.lam_g[n_eq:]
        return n_eq + np.nonzero(lam_in > self.active_tol)[0]

    def __call__(self, sol: NmpcSolution) -> Sensitivity:
        import scipy.sparse as sp  # scipy: loaded only when a sensitivity is computed
        import scipy.sparse.linalg as spla  # scipy: likewise

        pb = self.problem
        x0, pref = sol.p[:NX], sol.p[NX:]
        h, j, lwp, gp = self._fun(sol.w, sol.lam_g, x0, pref)
        h, j, lwp, gp = _to_scipy(h), _to_scipy(j), _to_scipy(lwp), _to_scipy(gp)
        active = self.active_set(sol)
        # more active rows at a node than it has inputs cannot be linearly independent (LICQ
        # fails, the KKT matrix is singular): refused here, before SuperLU, which may crash
        # on such a matrix instead of reporting it
        per_node = np.bincount((active - pb.n_eq) // INEQ_ROWS_PER_NODE,
                               minlength=pb.horizon)
        if per_node.size and per_node.max() > NU:
            raise SensitivityError(f"KKT matrix singular at t={sol.t:.4f} s with "
                                   f"{active.size} active input rows ({per_node.max()} at "
                                   f"node {int(np.argmax(per_node))}, on {NU} inputs)")
        rows = np.concatenate((np.arange(pb.n_eq), active))
        ja = j[rows]
        kkt = sp.bmat([[h, ja.T], [ja, None]], format="csc")
        rhs = -sp.vstack((lwp, gp[rows])).toarray()
        try:
            lu = spla.splu(kkt)
        except RuntimeError as exc:
            raise SensitivityError(f"KKT matrix singular at t={sol.t:.4f} s with "
                                   f"{active.size} active input rows") from exc
        z = lu.solve(rhs)
        resid = float(np.max(np.abs(kkt @ z - rhs))) if rhs.size else 0.0
        dus = z[pb.u0_index, :]
        K = pb.u_scale[:, None] * dus
        assert K.shape == (NU, NX)
        return Sensitivity(K=K, active=active, residual=resid)
