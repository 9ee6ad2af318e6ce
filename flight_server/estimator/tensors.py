"""Quaternion algebra as constant tensors, and scalar quaternion-MRP helpers.

Quaternions are [w, x, y, z]. The product and the rotation matrix are written as bilinear
and quadratic forms, so that whole sigma sets are multiplied with one matrix product. The
float helpers apply and extract an MRP relative to a reference quaternion
(robot_model.attitude conventions: q = q_ref ⊗ quat(e)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from robot_model import quat_mul1


# quaternion product as a bilinear form: (a ⊗ b)_k = sum_ij C[k, i, j] a_i b_j
def _product_tensor() -> np.ndarray:
    c = np.zeros((4, 4, 4))
    c[0, 0, 0], c[0, 1, 1], c[0, 2, 2], c[0, 3, 3] = 1, -1, -1, -1
    c[1, 0, 1], c[1, 1, 0], c[1, 2, 3], c[1, 3, 2] = 1, 1, 1, -1
    c[2, 0, 2], c[2, 1, 3], c[2, 2, 0], c[2, 3, 1] = 1, -1, 1, 1
    c[3, 0, 3], c[3, 1, 2], c[3, 2, 1], c[3, 3, 0] = 1, 1, -1, 1
    return c


# rotation matrix of a unit quaternion as a quadratic form: R_kl = sum_ij T[k, l, i, j] q_i q_j
def _rotation_tensor() -> np.ndarray:
    t = np.zeros((3, 3, 4, 4))

    def put(k: int, l: int, terms: list[tuple[float, int, int]]) -> None:
        for coef, i, j in terms:
            t[k, l, i, j] += 0.5 * coef
            t[k, l, j, i] += 0.5 * coef

    put(0, 0, [(1, 0, 0), (1, 1, 1), (-1, 2, 2), (-1, 3, 3)])
    put(0, 1, [(2, 1, 2), (-2, 0, 3)])
    put(0, 2, [(2, 1, 3), (2, 0, 2)])
    put(1, 0, [(2, 1, 2), (2, 0, 3)])
    put(1, 1, [(1, 0, 0), (-1, 1, 1), (1, 2, 2), (-1, 3, 3)])
    put(1, 2, [(2, 2, 3), (-2, 0, 1)])
    put(2, 0, [(2, 1, 3), (-2, 0, 2)])
    put(2, 1, [(2, 2, 3), (2, 0, 1)])
    put(2, 2, [(1, 0, 0), (-1, 1, 1), (-1, 2, 2), (1, 3, 3)])
    return t


_C3 = _product_tensor()
QPROD = _C3.reshape(4, 16)                                   # a ⊗ b = QPROD @ kron(a, b)
LEFT = np.ascontiguousarray(_C3.transpose(1, 0, 2).reshape(4, 16))  # L(a) = (a @ LEFT) (4, 4)
_T4 = _rotation_tensor()
BZ = np.ascontiguousarray(_T4[:, 2].reshape(3, 16))           # body z = BZ @ kron(q, q)
# R(q_ref) @ BZ = (kron(q_ref, q_ref) @ RBZ).reshape(3, 16)
RBZ = np.einsum("klij,lm->ijkm", _T4, BZ).reshape(16, 48)
_CONJ = np.array([1.0, -1.0, -1.0, -1.0])


def _left_matrix(a: np.ndarray) -> np.ndarray:
    """L(a) (4, 4) with a ⊗ b = L(a) b."""
    return (a @ LEFT).reshape(4, 4)


def _apply_mrp_f(q: Sequence[float], e: Sequence[float]) -> np.ndarray:
    """q ⊗ quat(e), normalized, from floats (4,)."""
    e0, e1, e2 = e
    n2 = e0 * e0 + e1 * e1 + e2 * e2
    d = 1.0 / (1.0 + n2)
    r = quat_mul1(q, ((1.0 - n2) * d, 2.0 * e0 * d, 2.0 * e1 * d, 2.0 * e2 * d))
    s = 1.0 / math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2] + r[3] * r[3])
    return np.array([r[0] * s, r[1] * s, r[2] * s, r[3] * s])


def _mrp_rel_f(q_ref: Sequence[float], q: Sequence[float]) -> tuple[float, float, float]:
    """mrp(q_ref^-1 ⊗ q) on the principal set, from floats."""
    w, x, y, z = quat_mul1((q_ref[0], -q_ref[1], -q_ref[2], -q_ref[3]), q)
    d = 1.0 + w if w >= 0.0 else -(1.0 - w)
    return x / d, y / d, z / d
