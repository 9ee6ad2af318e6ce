"""Attitude math of one quaternion in float arithmetic, for the emulator's per-step paths.

Conventions of robot_model.attitude (scalar-first [w, x, y, z], Hamilton, body-to-world), with
its operations in the same order, so the results agree with it to the bit; numpy's per-call
overhead dominates on 3- and 4-element arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Quat = tuple[float, float, float, float]


def quat_mul_exp(q: Sequence[float], rx: float, ry: float, rz: float) -> Quat:
    """q ⊗ exp(r): the unit quaternion q (4 floats) turned by the body-frame rotation vector
    r = (rx, ry, rz) (rad); `quat_mul(q, quat_exp(r))` of robot_model.attitude."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-8:
        k = 0.5 - angle * angle / 48.0
    else:
        k = math.sin(0.5 * angle) / angle
    bw, bx, by, bz = math.cos(0.5 * angle), k * rx, k * ry, k * rz
    aw, ax, ay, az = q[0], q[1], q[2], q[3]
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def quat_to_euler_xyz(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Vicon Euler XYZ angles (a, b, c) in rad of the quaternion (w, x, y, z): the float form of
    robot_model.attitude.quat_to_euler_xyz (the same gimbal-lock branch, libm's hypot)."""
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    r00 = 1 - 2 * (yy + zz)
    r01 = 2 * (xy - wz)
    r02 = 2 * (xz + wy)
    cb = float(np.hypot(r00, r01))
    b = math.atan2(r02, cb)
    if cb < 1e-8:
        return math.atan2(2 * (yz + wx), 1 - 2 * (xx + zz)), b, 0.0
    return math.atan2(-(2 * (yz - wx)), 1 - 2 * (xx + yy)), b, math.atan2(-r01, r00)
