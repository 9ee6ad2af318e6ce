"""Attitude math in two forms: batched arrays, and scalars for one quaternion.

Quaternions are scalar-first [w, x, y, z], Hamilton product, body-to-world (v_w = R(q) v_b).
MRPs are e = q_vec / (1 + q_w): |e| <= 1 on the principal set, and e = tan(angle/4) * axis.
The array functions broadcast over leading dimensions. The scalar forms (names ending in 1)
take and return plain numbers for the per-step paths, where NumPy's per-call overhead
dominates on 3- and 4-element arrays. They do the same operations in the same order as the
array forms, so the two agree to the bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

_EPS = 1e-12


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b, shapes (..., 4)."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (inverse of a unit quaternion), (..., 4)."""
    out = np.array(q, dtype=float, copy=True)
    out[..., 1:] *= -1.0
    return out


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion, (..., 4)."""
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_canonical(q: np.ndarray) -> np.ndarray:
    """The representative with w >= 0 of ±q."""
    q = np.asarray(q, dtype=float)
    sign = np.where(q[..., :1] < 0.0, -1.0, 1.0)
    return q * sign


def quat_exp(rotvec: np.ndarray) -> np.ndarray:
    """Quaternion of a rotation vector (axis * angle, rad), (..., 3) -> (..., 4)."""
    rotvec = np.asarray(rotvec, dtype=float)
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle, with its series near zero
    small = angle < 1e-8
    k = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate((np.cos(half), k * rotvec), axis=-1)


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a unit quaternion, principal branch, (..., 4) -> (..., 3)."""
    q = quat_canonical(q)
    vnorm = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(vnorm, q[..., :1])
    small = vnorm < 1e-12
    k = np.where(small, 2.0 / np.maximum(q[..., :1], _EPS), angle / np.where(small, 1.0, vnorm))
    return k * q[..., 1:]


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix body-to-world, (..., 4) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    r = np.empty((*q.shape[:-1], 3, 3))
    r[..., 0, 0] = 1 - 2 * (yy + zz)
    r[..., 0, 1] = 2 * (xy - wz)
    r[..., 0, 2] = 2 * (xz + wy)
    r[..., 1, 0] = 2 * (xy + wz)
    r[..., 1, 1] = 1 - 2 * (xx + zz)
    r[..., 1, 2] = 2 * (yz - wx)
    r[..., 2, 0] = 2 * (xz - wy)
    r[..., 2, 1] = 2 * (yz + wx)
    r[..., 2, 2] = 1 - 2 * (xx + yy)
    return r


def rotmat_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w >= 0) of a rotation matrix, (..., 3, 3) -> (..., 4). Shepperd's method."""
    r = np.asarray(r, dtype=float)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack((tr, m00, m11, m22), axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty((*r.shape[:-2], 4))
    # case 0: w largest
    s0 = np.sqrt(np.maximum(1.0 + tr, _EPS)) * 2.0
    c0 = np.stack((0.25 * s0, (r[..., 2, 1] - r[..., 1, 2]) / s0,
                   (r[..., 0, 2] - r[..., 2, 0]) / s0, (r[..., 1, 0] - r[..., 0, 1]) / s0), -1)
    s1 = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, _EPS)) * 2.0
    c1 = np.stack(((r[..., 2, 1] - r[..., 1, 2]) / s1, 0.25 * s1,
                   (r[..., 0, 1] + r[..., 1, 0]) / s1, (r[..., 0, 2] + r[..., 2, 0]) / s1), -1)
    s2 = np.sqrt(np.maximum(1.0 + m11 - m00 - m22, _EPS)) * 2.0
    c2 = np.stack(((r[..., 0, 2] - r[..., 2, 0]) / s2, (r[..., 0, 1] + r[..., 1, 0]) / s2,
                   0.25 * s2, (r[..., 1, 2] + r[..., 2, 1]) / s2), -1)
    s3 = np.sqrt(np.maximum(1.0 + m22 - m00 - m11, _EPS)) * 2.0
    c3 = np.stack(((r[..., 1, 0] - r[..., 0, 1]) / s3, (r[..., 0, 2] + r[..., 2, 0]) / s3,
                   (r[..., 1, 2] + r[..., 2, 1]) / s3, 0.25 * s3), -1)
    kk = k[..., None]
    q = np.where(kk == 0, c0, np.where(kk == 1, c1, np.where(kk == 2, c2, c3)))
    return quat_canonical(quat_normalize(q))


def quat_to_mrp(q: np.ndarray) -> np.ndarray:
    """MRP of a unit quaternion on the principal set (|e| <= 1), (..., 4) -> (..., 3).

    The shadow set is taken automatically: q and -q give the same MRP.
    """
    q = quat_canonical(q)
    return q[..., 1:] / (1.0 + q[..., :1])


def mrp_to_quat(e: np.ndarray) -> np.ndarray:
    """Unit quaternion of an MRP (any magnitude), (..., 3) -> (..., 4)."""
    e = np.asarray(e, dtype=float)
    n2 = np.sum(e * e, axis=-1, keepdims=True)
    return np.concatenate(((1.0 - n2) / (1.0 + n2), 2.0 * e / (1.0 + n2)), axis=-1)


def mrp_shadow(e: np.ndarray) -> np.ndarray:
    """Shadow MRP -e/|e|^2 (same attitude), (..., 3)."""
    e = np.asarray(e, dtype=float)
    n2 = np.sum(e * e, axis=-1, keepdims=True)
    return -e / np.maximum(n2, _EPS)


def mrp_error(q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """MRP of q relative to q_ref in the body frame: mrp(q_ref^-1 ⊗ q), (..., 3)."""
    return quat_to_mrp(quat_mul(quat_conj(q_ref), q))


def apply_mrp(q_ref: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Attitude q_ref ⊗ quat(e): the inverse of `mrp_error`, (..., 4)."""
    return quat_mul(q_ref, mrp_to_quat(e))


def _rx(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack((np.stack((o, z, z), -1), np.stack((z, c, -s), -1),
                     np.stack((z, s, c), -1)), -2)


def _ry(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack((np.stack((c, z, s), -1), np.stack((z, o, z), -1),
                     np.stack((-s, z, c), -1)), -2)


def _rz(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack((np.stack((c, -s, z), -1), np.stack((s, c, z), -1),
                     np.stack((z, z, o), -1)), -2)


def euler_xyz_to_rotmat(angles: np.ndarray) -> np.ndarray:
    """Vicon's Euler XYZ (rad): R = Rx(a) Ry(b) Rz(c) (intrinsic x, then y', then z''). (..., 3)."""
    angles = np.asarray(angles, dtype=float)
    return _rx(angles[..., 0]) @ _ry(angles[..., 1]) @ _rz(angles[..., 2])


def euler_xyz_to_quat(angles: np.ndarray) -> np.ndarray:
    """Quaternion (w >= 0) of Vicon Euler XYZ angles (rad), (..., 3) -> (..., 4)."""
    angles = np.asarray(angles, dtype=float)
    half = 0.5 * angles
    c, s = np.cos(half), np.sin(half)
    z = np.zeros(angles.shape[:-1])
    qx = np.stack((c[..., 0], s[..., 0], z, z), -1)
    qy = np.stack((c[..., 1], z, s[..., 1], z), -1)
    qz = np.stack((c[..., 2], z, z, s[..., 2]), -1)
    return quat_canonical(quat_mul(quat_mul(qx, qy), qz))


def euler_xyz_to_quat1(a: float, b: float, c: float) -> tuple[float, float, float, float]:
    """`euler_xyz_to_quat` of one set of angles (rad) in scalar arithmetic: (w, x, y, z)."""
    ca, sa = math.cos(0.5 * a), math.sin(0.5 * a)
    cb, sb = math.cos(0.5 * b), math.sin(0.5 * b)
    cc, sc = math.cos(0.5 * c), math.sin(0.5 * c)
    w0, x0, y0, z0 = ca * cb, sa * cb, ca * sb, sa * sb  # Rx(a) Ry(b)
    w = w0 * cc - z0 * sc
    x = x0 * cc + y0 * sc
    y = y0 * cc - x0 * sc
    z = w0 * sc + z0 * cc
    if w < 0.0:
        return (-w, -x, -y, -z)
    return (w, x, y, z)


def quat_to_euler_xyz(q: np.ndarray) -> np.ndarray:
    """Vicon Euler XYZ angles (rad) of a quaternion: inverse of `euler_xyz_to_quat`.

    b in [-pi/2, pi/2]; at gimbal lock (|b| = pi/2) c is set to 0. (..., 4) -> (..., 3).
    cos b is taken as hypot(R00, R01), not cos(arcsin R02), which loses half the digits near
    the lock; below 1e-8 (where a and c alone are lost in rounding) the lock branch is used,
    so the rotation is reproduced to ~1e-7 everywhere.
    """
    r = quat_to_rotmat(q)
    # R = Rx(a) Ry(b) Rz(c): R[0,2] = sin b, R[1,2] = -sin a cos b, R[2,2] = cos a cos b,
    # R[0,0] = cos b cos c, R[0,1] = -cos b sin c.
    cb = np.hypot(r[..., 0, 0], r[..., 0, 1])
    b = np.arctan2(r[..., 0, 2], cb)
    lock = cb < 1e-8
    a = np.where(lock, np.arctan2(r[..., 2, 1], r[..., 1, 1]),
                 np.arctan2(-r[..., 1, 2], r[..., 2, 2]))
    c = np.where(lock, 0.0, np.arctan2(-r[..., 0, 1], r[..., 0, 0]))
    return np.stack((a, b, c), axis=-1)


def body_z(q: np.ndarray) -> np.ndarray:
    """Body z-axis in the world frame (third column of R), (..., 4) -> (..., 3)."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack((2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)), -1)


def body_deviation_angle(q: np.ndarray) -> np.ndarray:
    """Angle (rad) between body z and world z, yaw-free: arccos(R33), (..., 4) -> (...)."""
    return np.arccos(np.clip(body_z(q)[..., 2], -1.0, 1.0))


def tilt_angles(q: np.ndarray) -> np.ndarray:
    """theta = [acos R13, acos R23, acos R33] of the tube monitor (rad), (..., 4) -> (..., 3)."""
    return np.arccos(np.clip(body_z(q), -1.0, 1.0))


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix, (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    z = np.zeros(v.shape[:-1])
    return np.stack((np.stack((z, -v[..., 2], v[..., 1]), -1),
                     np.stack((v[..., 2], z, -v[..., 0]), -1),
                     np.stack((-v[..., 1], v[..., 0], z), -1)), -2)


# ----------------------------------------------------------------------------- scalar forms
Quat = tuple[float, float, float, float]


def quat_mul1(a: Sequence[Any], b: Sequence[Any]) -> tuple[Any, Any, Any, Any]:
    """`quat_mul` of two quaternions given as 4 numbers each (floats, or CasADi symbols)."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def quat_mul_exp1(q: Sequence[float], rx: float, ry: float, rz: float) -> Quat:
    """q ⊗ exp(r): the unit quaternion q (4 floats) turned by the body-frame rotation vector
    r = (rx, ry, rz) in rad. The scalar form of `quat_mul(q, quat_exp(r))`."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-8:
        k = 0.5 - angle * angle / 48.0
    else:
        k = math.sin(0.5 * angle) / angle
    return quat_mul1(q, (math.cos(0.5 * angle), k * rx, k * ry, k * rz))


def quat_to_euler_xyz1(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Vicon Euler XYZ angles (a, b, c) in rad of the quaternion (w, x, y, z). The scalar form
    of `quat_to_euler_xyz`, with the same gimbal-lock branch, and NumPy's hypot and arctan2:
    NumPy's SIMD arctan2 differs from libm's math.atan2 by an ulp on some CPUs, so the scalar
    form calls the array form's functions to stay equal to it to the bit on every host."""
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    r00 = 1 - 2 * (yy + zz)
    r01 = 2 * (xy - wz)
    r02 = 2 * (xz + wy)
    cb = float(np.hypot(r00, r01))
    b = float(np.arctan2(r02, cb))
    if cb < 1e-8:
        return float(np.arctan2(2 * (yz + wx), 1 - 2 * (xx + zz))), b, 0.0
    return (float(np.arctan2(-(2 * (yz - wx)), 1 - 2 * (xx + yy))), b,
            float(np.arctan2(-r01, r00)))
