"""Continuous rigid-body dynamics of the paper (Methods, eq. 1-4; Supplement, Simulation) and RK4.

All functions are batched over leading dimensions: x (..., 13), u (..., 3), F_ext and v_air
(..., 3) in the world frame, tau_ext (..., 3) in the body frame. Shapes broadcast.
"""

from __future__ import annotations

import numpy as np

from robot_model.params import RobotParams
from robot_model.state import NX


def dynamics(
    x: np.ndarray,
    u: np.ndarray,
    params: RobotParams,
    f_ext: np.ndarray | None = None,
    tau_ext: np.ndarray | None = None,
    v_air: np.ndarray | None = None,
) -> np.ndarray:
    """x_dot = f(x, u) for x = [p, v, q, omega], u = [F, tau_x, tau_y].

    Thrust F (N) along body z; torques about body x and y (no yaw torque). Drag force
    -c_tra (v - v_air) in the world frame; drag torque -c_rot omega |omega| in the body frame.
    f_ext (N, world) and tau_ext (N m, body) are external disturbances.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    shape = np.broadcast_shapes(
        x.shape[:-1], u.shape[:-1],
        *(np.shape(d)[:-1] for d in (f_ext, tau_ext, v_air) if d is not None),
    )
    v = x[..., 3:6]
    q = x[..., 6:10]
    w = x[..., 10:13]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    thrust = u[..., 0]
    m = params.mass

    xd = np.empty((*shape, NX))
    xd[..., 0:3] = v
    # R [0, 0, F] = F * body z
    bz0 = 2.0 * (qx * qz + qw * qy)
    bz1 = 2.0 * (qy * qz - qw * qx)
    bz2 = 1.0 - 2.0 * (qx * qx + qy * qy)
    vrel = v if v_air is None else v - v_air
    acc = -params.drag_translational / m * vrel
    if f_ext is not None:
        acc = acc + np.asarray(f_ext) / m
    xd[..., 3] = thrust * bz0 / m + acc[..., 0]
    xd[..., 4] = thrust * bz1 / m + acc[..., 1]
    xd[..., 5] = thrust * bz2 / m - params.gravity + acc[..., 2]
    # q_dot = 0.5 q ⊗ [0, omega]
    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    xd[..., 6] = 0.5 * (-qx * wx - qy * wy - qz * wz)
    xd[..., 7] = 0.5 * (qw * wx + qy * wz - qz * wy)
    xd[..., 8] = 0.5 * (qw * wy - qx * wz + qz * wx)
    xd[..., 9] = 0.5 * (qw * wz + qx * wy - qy * wx)
    # omega_dot = I^-1 (-omega x I omega + tau + tau_drag + tau_ext)
    ixx, iyy, izz = params.inertia
    c = params.drag_rotational
    tx = u[..., 1] - c * wx * np.abs(wx)
    ty = u[..., 2] - c * wy * np.abs(wy)
    tz = -c * wz * np.abs(wz)
    if tau_ext is not None:
        te = np.asarray(tau_ext)
        tx = tx + te[..., 0]
        ty = ty + te[..., 1]
        tz = tz + te[..., 2]
    xd[..., 10] = (tx - (izz - iyy) * wy * wz) / ixx
    xd[..., 11] = (ty - (ixx - izz) * wz * wx) / iyy
    xd[..., 12] = (tz - (iyy - ixx) * wx * wy) / izz
    return xd


def rk4_step(
    x: np.ndarray,
    u: np.ndarray,
    dt: float,
    params: RobotParams,
    f_ext: np.ndarray | None = None,
    tau_ext: np.ndarray | None = None,
    v_air: np.ndarray | None = None,
    normalize: bool = True,
) -> np.ndarray:
    """One RK4 step of `dynamics` with inputs held over dt (s); the quaternion is renormalized."""
    k1 = dynamics(x, u, params, f_ext, tau_ext, v_air)
    k2 = dynamics(x + 0.5 * dt * k1, u, params, f_ext, tau_ext, v_air)
    k3 = dynamics(x + 0.5 * dt * k2, u, params, f_ext, tau_ext, v_air)
    k4 = dynamics(x + dt * k3, u, params, f_ext, tau_ext, v_air)
    out = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    if normalize:
        out[..., 6:10] /= np.linalg.norm(out[..., 6:10], axis=-1, keepdims=True)
    return out


def simulate(x0: np.ndarray, u: np.ndarray, dt: float, steps: int,
             params: RobotParams) -> np.ndarray:
    """Open-loop RK4 rollout with a constant input; returns (steps + 1, ..., 13)."""
    out = [np.asarray(x0, dtype=float)]
    for _ in range(steps):
        out.append(rk4_step(out[-1], u, dt, params))
    return np.stack(out)
