"""Scalar (pure-float) form of `robot_model.dynamics.dynamics` for one state, and its RK4.

The emulator integrates one state a thousand times per second in real time; numpy's per-call
overhead on 13-element arrays dominates there (~27 us per derivative against ~4 us here).
The equations are exactly those of robot_model.dynamics (tests hold the two equal to rounding):
x = [p, v, q, omega]; thrust along body z; drag -c_tra (v - v_air) (world) and
-c_rot omega |omega| (body); F_ext (world, N), tau_ext (body, N m).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from robot_model import RobotParams


class ScalarDynamics:
    """Derivative and RK4 of the rigid body for fixed parameters (SI units)."""

    def __init__(self, params: RobotParams,
                 rate_damping: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        """rate_damping: linear body-rate damping (N m s/rad, body x, y, z) added to the
        model's quadratic drag (the emulator's flapping counter-torque; 0 = the model)."""
        self.m = params.mass
        self.g = params.gravity
        self.ctra_m = params.drag_translational / params.mass
        self.crot = params.drag_rotational
        self.ixx, self.iyy, self.izz = params.inertia
        self.dx, self.dy, self.dz = (float(c) for c in rate_damping)
        # rate-dependent lift (set per substep by the emulator): torque -= M [wx, wy],
        # thrust -= cf . [wx, wy]; zero = the model
        self.mxx = self.mxy = self.myx = self.myy = 0.0
        self.cfx = self.cfy = 0.0

    def deriv(self, x: Sequence[float], u: Sequence[float], fe: Sequence[float],
              te: Sequence[float], va: Sequence[float]) -> list[float]:
        """x_dot (13 floats) for state x (13), u = [F, tau_x, tau_y]."""
        _, _, _, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = x
        f = (u[0] - self.cfx * wx - self.cfy * wy) / self.m
        k = self.ctra_m
        m = self.m
        ax = f * 2.0 * (qx * qz + qw * qy) - k * (vx - va[0]) + fe[0] / m
        ay = f * 2.0 * (qy * qz - qw * qx) - k * (vy - va[1]) + fe[1] / m
        az = f * (1.0 - 2.0 * (qx * qx + qy * qy)) - self.g - k * (vz - va[2]) + fe[2] / m
        c = self.crot
        tx = u[1] - (c * abs(wx) + self.dx) * wx - self.mxx * wx - self.mxy * wy + te[0]
        ty = u[2] - (c * abs(wy) + self.dy) * wy - self.myx * wx - self.myy * wy + te[1]
        tz = -(c * abs(wz) + self.dz) * wz + te[2]
        ixx, iyy, izz = self.ixx, self.iyy, self.izz
        return [
            vx, vy, vz, ax, ay, az,
            0.5 * (-qx * wx - qy * wy - qz * wz),
            0.5 * (qw * wx + qy * wz - qz * wy),
            0.5 * (qw * wy - qx * wz + qz * wx),
            0.5 * (qw * wz + qx * wy - qy * wx),
            (tx - (izz - iyy) * wy * wz) / ixx,
            (ty - (ixx - izz) * wz * wx) / iyy,
            (tz - (iyy - ixx) * wx * wy) / izz,
        ]

    def rk4(self, x: Sequence[float], u0: Sequence[float], um: Sequence[float],
            u1: Sequence[float], h: float, fe: Sequence[float], te: Sequence[float],
            va: Sequence[float]) -> tuple[list[float], list[float]]:
        """One RK4 step of length h with inputs u0 (start), um (middle), u1 (end); the
        quaternion renormalized. Returns (x_next, k1) with k1 the derivative at the start."""
        d = self.deriv
        k1 = d(x, u0, fe, te, va)
        hh = 0.5 * h
        k2 = d(_axpy(x, hh, k1), um, fe, te, va)
        k3 = d(_axpy(x, hh, k2), um, fe, te, va)
        k4 = d(_axpy(x, h, k3), u1, fe, te, va)
        h6 = h / 6.0
        xn = [a + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
              for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)]
        n = 1.0 / math.sqrt(xn[6] ** 2 + xn[7] ** 2 + xn[8] ** 2 + xn[9] ** 2)
        xn[6] *= n
        xn[7] *= n
        xn[8] *= n
        xn[9] *= n
        return xn, k1


def _axpy(x: Sequence[float], a: float, k: Sequence[float]) -> list[float]:
    """x + a k for 13-element x and k."""
    x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12 = x
    k0, k1, k2, k3, k4, k5, k6, k7, k8, k9, k10, k11, k12 = k
    return [x0 + a * k0, x1 + a * k1, x2 + a * k2, x3 + a * k3, x4 + a * k4, x5 + a * k5,
            x6 + a * k6, x7 + a * k7, x8 + a * k8, x9 + a * k9, x10 + a * k10, x11 + a * k11,
            x12 + a * k12]
