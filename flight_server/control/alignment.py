"""Frame alignment R_match of the Supplement ("Frame alignment, unit force allocation ...").

The robot has no yaw torque, so its yaw floats, while the policy was trained at the yaw of the
expert trajectory. The NN frame is the body frame turned about the body z-axis until its
x-axis points as nearly as possible along the reference body x-axis r1 = R1_mpc(t) (world):

    z_nn = R3,   y_nn = normalize(R3 x r1),   x_nn = normalize(y_nn x z_nn)

(the Supplement's construction, columns of R_nn = [x_nn, y_nn, z_nn], body-to-world).
Because R_nn and R share their third column, R_nn = R Rz(delta): a pure rotation about the
body z-axis by delta = atan2(b_y, b_x), where b = R^T r1 is r1 in body coordinates.

Conventions used here (and by `rtmpc` for training, through the same functions):
- R_match := R_nn^T R = Rz(-delta) (3x3) maps body-frame coordinates to NN-frame coordinates.
  Then omega_nn = R_match omega and tau = R_match^T tau_nn, exactly the Supplement's
  equations S2-S3; its q_nn = quat(R_match R) holds when R is read world-to-body, which is
  R_nn^T. With our body-to-world quaternions: q_nn = q ⊗ quat(Rz(delta)) = quat(R_nn).
- When the body is upright (R = Rz(psi)) and r1 = Rz(psi_ref) e_x, R_match = Rz(psi - psi_ref)
  is a pure yaw correction, and the identity when the yaws already match.
- Only rotational states are aligned; p and v stay in the world frame. The NN frame is a
  relabelling of the body axes about body z: thrust (along body z = NN z) and hence the
  translational dynamics are unchanged, and the trajectory's positions are world-fixed, so
  rotating p or v would only corrupt them.
- Because R_match is a rotation about z, a torque (tau_x, tau_y, 0) in the NN frame maps to a
  torque with zero z-component in the body frame: the output stays producible.
- Degenerate case: when the body z-axis is (nearly) parallel to r1 there is no unique
  NN x-axis; below `DEGENERATE_SIN` the alignment is the identity (delta = 0).
- Quaternion sign: the MLP sees the four numbers of q_nn, so q and -q differ for it. Use
  `same_hemisphere` against the expert's quaternion at the same time, here and in training.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from robot_model import quat_mul

DEGENERATE_SIN = 1e-6
"""Below this |R3 x r1| the NN x-axis is undefined and no correction is applied."""


def yaw_correction(q: np.ndarray, r1_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(cos delta, sin delta) of R_nn = R Rz(delta), batched: q (..., 4), r1_ref (..., 3)."""
    q = np.asarray(q, dtype=float)
    r1 = np.asarray(r1_ref, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # first two rows of R^T applied to r1: b = R^T r1 (columns of R are the body axes)
    bx = ((1 - 2 * (y * y + z * z)) * r1[..., 0] + 2 * (x * y + w * z) * r1[..., 1]
          + 2 * (x * z - w * y) * r1[..., 2])
    by = (2 * (x * y - w * z) * r1[..., 0] + (1 - 2 * (x * x + z * z)) * r1[..., 1]
          + 2 * (y * z + w * x) * r1[..., 2])
    n = np.hypot(bx, by)
    ok = n > DEGENERATE_SIN
    safe = np.where(ok, n, 1.0)
    c = np.where(ok, bx / safe, 1.0)
    s = np.where(ok, by / safe, 0.0)
    return c, s


def _rz(c: np.ndarray, s: np.ndarray) -> np.ndarray:
    zero = np.zeros_like(c)
    one = np.ones_like(c)
    return np.stack((np.stack((c, -s, zero), -1), np.stack((s, c, zero), -1),
                     np.stack((zero, zero, one), -1)), -2)


def _half_angle_quat(c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """quat(Rz(delta)) with w >= 0 from (cos delta, sin delta), (...,) -> (..., 4)."""
    # [cos(d/2), 0, 0, sin(d/2)] = normalize([1 + c, 0, 0, s]); at c = -1 it is [0, 0, 0, 1]
    w = 1.0 + c
    n = np.hypot(w, s)
    flip = n < 1e-12
    nn = np.where(flip, 1.0, n)
    zero = np.zeros_like(c)
    return np.stack((np.where(flip, 0.0, w / nn), zero, zero, np.where(flip, 1.0, s / nn)), -1)


def align(q: np.ndarray, omega: np.ndarray, r1_ref: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched pure alignment: (q_nn (..., 4), omega_nn (..., 3), R_match (..., 3, 3)).

    q: body-to-world unit quaternions (..., 4); omega: body rates (..., 3) in rad/s;
    r1_ref: reference body x-axis in the world (..., 3), need not be exactly unit.
    omega_nn = R_match omega; torques go back with `torque_to_body`.
    """
    q = np.asarray(q, dtype=float)
    omega = np.asarray(omega, dtype=float)
    c, s = yaw_correction(q, r1_ref)
    r_match = np.swapaxes(_rz(c, s), -1, -2)
    q_nn = quat_mul(q, _half_angle_quat(c, s))
    omega_nn = np.einsum("...ij,...j->...i", r_match, omega)
    return q_nn, omega_nn, r_match


def torque_to_body(tau_nn: np.ndarray, r_match: np.ndarray) -> np.ndarray:
    """tau = R_match^T tau_nn, batched: tau_nn (..., 3) or (..., 2) (z taken as 0)."""
    t = np.asarray(tau_nn, dtype=float)
    if t.shape[-1] == 2:
        t = np.concatenate((t, np.zeros((*t.shape[:-1], 1))), axis=-1)
    return np.einsum("...ji,...j->...i", r_match, t)


def same_hemisphere(q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """q or -q, whichever has a non-negative dot product with q_ref, batched (..., 4)."""
    q = np.asarray(q, dtype=float)
    d = np.sum(q * np.asarray(q_ref, dtype=float), axis=-1, keepdims=True)
    return np.where(d < 0.0, -q, q)


class Aligner:
    """The same alignment for one state, in scalar arithmetic with preallocated outputs.

    `update(q, omega, r1)` fills `q_nn` (4,), `omega_nn` (3,) and (cos, sin) of delta;
    `torque_to_body(tx_nn, ty_nn)` returns the body torques (tau_x, tau_y) (its z is 0).
    """

    __slots__ = ("c", "omega_nn", "q_nn", "s")

    def __init__(self, q_nn: np.ndarray | None = None,
                 omega_nn: np.ndarray | None = None) -> None:
        """q_nn (4,), omega_nn (3,): optional float64 buffers to write into (e.g. views of
        a network's input vector)."""
        self.q_nn = np.array([1.0, 0.0, 0.0, 0.0]) if q_nn is None else q_nn
        self.omega_nn = np.zeros(3) if omega_nn is None else omega_nn
        if q_nn is not None:
            q_nn[:] = (1.0, 0.0, 0.0, 0.0)
        if omega_nn is not None:
            omega_nn[:] = 0.0
        self.c = 1.0
        self.s = 0.0

    def update(self, q: np.ndarray | Sequence[float], omega: np.ndarray | Sequence[float],
               r1: np.ndarray | Sequence[float],
               q_ref: np.ndarray | Sequence[float] | None = None) -> None:
        """Align one state; with q_ref, q_nn is put in q_ref's hemisphere."""
        w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else q
        r0, r1_, r2 = r1.tolist() if isinstance(r1, np.ndarray) else r1
        # b = R^T r1, first two components
        bx = (1 - 2 * (y * y + z * z)) * r0 + 2 * (x * y + w * z) * r1_ + 2 * (x * z - w * y) * r2
        by = 2 * (x * y - w * z) * r0 + (1 - 2 * (x * x + z * z)) * r1_ + 2 * (y * z + w * x) * r2
        n = math.hypot(bx, by)
        if n > DEGENERATE_SIN:
            c, s = bx / n, by / n
        else:
            c, s = 1.0, 0.0
        self.c, self.s = c, s
        hw = 1.0 + c
        hn = math.hypot(hw, s)
        if hn < 1e-12:
            hw, hz = 0.0, 1.0
        else:
            hw, hz = hw / hn, s / hn
        # q ⊗ [hw, 0, 0, hz]
        qw = w * hw - z * hz
        qx = x * hw + y * hz
        qy = y * hw - x * hz
        qz = z * hw + w * hz
        if q_ref is not None and (qw * q_ref[0] + qx * q_ref[1] + qy * q_ref[2]
                                  + qz * q_ref[3]) < 0.0:
            qw, qx, qy, qz = -qw, -qx, -qy, -qz
        self.q_nn[:] = (qw, qx, qy, qz)
        wx, wy, wz = omega.tolist() if isinstance(omega, np.ndarray) else omega
        self.omega_nn[:] = (c * wx + s * wy, -s * wx + c * wy, wz)

    def torque_to_body(self, tx_nn: float, ty_nn: float) -> tuple[float, float]:
        """Body torques (tau_x, tau_y) of an NN-frame torque (tx_nn, ty_nn, 0)."""
        c, s = self.c, self.s
        return c * tx_nn - s * ty_nn, s * tx_nn + c * ty_nn


def yaw_cs(q: np.ndarray | Sequence[float],
           r1: np.ndarray | Sequence[float]) -> tuple[float, float]:
    """Scalar `yaw_correction` for one state: (cos delta, sin delta) of R_nn = R Rz(delta)."""
    w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else (float(v) for v in q)
    r0, r1_, r2 = r1.tolist() if isinstance(r1, np.ndarray) else (float(v) for v in r1)
    bx = (1 - 2 * (y * y + z * z)) * r0 + 2 * (x * y + w * z) * r1_ + 2 * (x * z - w * y) * r2
    by = 2 * (x * y - w * z) * r0 + (1 - 2 * (x * x + z * z)) * r1_ + 2 * (y * z + w * x) * r2
    n = math.hypot(bx, by)
    if n > DEGENERATE_SIN:
        return bx / n, by / n
    return 1.0, 0.0
