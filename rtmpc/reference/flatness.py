"""Reference states and inputs from a flat output p(t) (differential flatness of this robot).

Thrust acts along body z and there is no yaw torque. From m a = F z_b - m g e3 - c_tra v:
    t = m a + m g e3 + c_tra v,   F = |t|,   z_b = t / F.
Yaw is not controllable, and with I_xx = I_yy and zero yaw torque the body yaw rate only
decays, so the consistent attitude has omega_z = 0: body x and y are parallel-transported
along z_b(t) (world angular velocity omega_w = z_b x dz_b/dt, no component along z_b),
starting from the initial heading q0. Then
    omega_b = R^T (z_b x dz_b/dt),   domega_b/dt = R^T (z_b x d2z_b/dt2),
    tau = I domega_b/dt + omega_b x I omega_b + c_rot omega_b |omega_b|,
with dz_b/dt, d2z_b/dt2 from jerk and snap. tau_z comes out zero by construction (returned so
callers can check it). Units SI; arrays (T, 3) per derivative, states (T, 13), inputs (T, 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot_model import RobotParams, quat_mul, quat_normalize, quat_to_rotmat


@dataclass(frozen=True)
class FlatReference:
    """x (T, 13), u (T, 3) and the diagnostics tau_z (T,) N m and omega_dot (T, 3) rad/s^2."""

    x: np.ndarray
    u: np.ndarray
    tau_z: np.ndarray
    omega_dot: np.ndarray


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=-1, keepdims=True)


def minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Quaternions (T, 4) of the smallest rotations taking unit vectors a to b (T, 3).

    Undefined for antiparallel a, b (raises ValueError).
    """
    c = _dot(a, b)
    if np.any(c < -1.0 + 1e-9):
        raise ValueError("minimal rotation between antiparallel vectors is undefined")
    return quat_normalize(np.concatenate((1.0 + c, np.cross(a, b)), axis=-1))


def flat_to_state(params: RobotParams, p: np.ndarray, v: np.ndarray, a: np.ndarray,
                  j: np.ndarray, s: np.ndarray, q0: np.ndarray | None = None) -> FlatReference:
    """x_ref, u_ref from the flat output and its derivatives (each (T, 3), world frame).

    q0: attitude (4,) at the first sample; its body z must match the thrust direction there
    (default: upright, identity). Requires F > 0 (never free fall) at every sample.
    """
    m, g = params.mass, params.gravity
    c = params.drag_translational
    e3 = np.array([0.0, 0.0, 1.0])
    tv = m * a + m * g * e3 + c * v
    t1 = m * j + c * a
    t2 = m * s + c * j
    thrust = np.linalg.norm(tv, axis=1, keepdims=True)
    if np.any(thrust <= 1e-9 * m * g):
        k = int(np.argmin(thrust[:, 0]))
        raise ValueError(f"thrust vanishes at sample {k}: the flat output is in free fall")
    z = tv / thrust
    fdot = _dot(z, t1)
    zd = (t1 - z * fdot) / thrust
    zdd = (t2 - z * _dot(z, t2) - 2.0 * zd * fdot - z * _dot(zd, t1)) / thrust
    w_world = np.cross(z, zd)
    a_world = np.cross(z, zdd)

    n = len(z)
    q = np.empty((n, 4))
    q[0] = np.array([1.0, 0.0, 0.0, 0.0]) if q0 is None else quat_normalize(np.asarray(q0))
    steps = minimal_rotation(z[:-1], z[1:])
    # first sample: rotate q0 so that its body z is exactly z[0]
    bz0 = quat_to_rotmat(q[0])[:, 2]
    q[0] = quat_normalize(quat_mul(minimal_rotation(bz0[None], z[:1])[0], q[0]))
    for k in range(n - 1):
        q[k + 1] = quat_mul(steps[k], q[k])
    q = quat_normalize(q)
    rot = quat_to_rotmat(q)
    w_body = np.einsum("tji,tj->ti", rot, w_world)
    a_body = np.einsum("tji,tj->ti", rot, a_world)
    inertia = params.inertia_vec
    cr = params.drag_rotational
    tau = (inertia * a_body + np.cross(w_body, inertia * w_body)
           + cr * w_body * np.abs(w_body))
    x = np.concatenate((p, v, q, w_body), axis=1)
    u = np.concatenate((thrust, tau[:, :2]), axis=1)
    return FlatReference(x=x, u=u, tau_z=tau[:, 2].copy(), omega_dot=a_body)
