"""CasADi form of the robot dynamics, built from the same RobotParams as robot_model.dynamics.

`casadi_dynamics(params)` is x_dot = f(x, u) (Methods, eq. 1-4) and `casadi_rk4` its RK4
discretisation with the quaternion renormalised after each substep, exactly as
robot_model.dynamics.rk4_step. A test holds both equal to the NumPy versions to 1e-9.
Shapes: x (13,), u (3,) = [F (N), tau_x, tau_y (N m)].
"""

from __future__ import annotations

from typing import Any

from robot_model import NU, NX, RobotParams


def _xdot(ca: Any, x: Any, u: Any, params: RobotParams) -> Any:
    """Symbolic x_dot; same algebra, term for term, as robot_model.dynamics.dynamics."""
    m = params.mass
    vx, vy, vz = x[3], x[4], x[5]
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    wx, wy, wz = x[10], x[11], x[12]
    thrust = u[0]
    bz0 = 2.0 * (qx * qz + qw * qy)
    bz1 = 2.0 * (qy * qz - qw * qx)
    bz2 = 1.0 - 2.0 * (qx * qx + qy * qy)
    cd = params.drag_translational / m
    ixx, iyy, izz = params.inertia
    c = params.drag_rotational
    tx = u[1] - c * wx * ca.fabs(wx)
    ty = u[2] - c * wy * ca.fabs(wy)
    tz = -c * wz * ca.fabs(wz)
    return ca.vertcat(
        vx, vy, vz,
        thrust * bz0 / m - cd * vx,
        thrust * bz1 / m - cd * vy,
        thrust * bz2 / m - params.gravity - cd * vz,
        0.5 * (-qx * wx - qy * wy - qz * wz),
        0.5 * (qw * wx + qy * wz - qz * wy),
        0.5 * (qw * wy - qx * wz + qz * wx),
        0.5 * (qw * wz + qx * wy - qy * wx),
        (tx - (izz - iyy) * wy * wz) / ixx,
        (ty - (ixx - izz) * wz * wx) / iyy,
        (tz - (iyy - ixx) * wx * wy) / izz,
    )


def casadi_dynamics(params: RobotParams) -> Any:
    """casadi.Function 'f': (x (13), u (3)) -> x_dot (13)."""
    import casadi as ca  # casadi: loaded only when a CasADi model is built

    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    return ca.Function("f", [x, u], [_xdot(ca, x, u, params)], ["x", "u"], ["xdot"])


def casadi_rk4(params: RobotParams, dt: float, substeps: int = 1,
               normalize: bool = True) -> Any:
    """casadi.Function 'F': (x (13), u (3)) -> x after dt (s), `substeps` RK4 steps of dt/substeps.

    u is held over dt. With `normalize` the quaternion is renormalised after every substep
    (as robot_model.dynamics.rk4_step does by default).
    """
    import casadi as ca  # casadi: loaded only when a CasADi model is built

    if dt <= 0 or substeps < 1:
        raise ValueError(f"casadi_rk4 needs dt > 0 and substeps >= 1, got {dt}, {substeps}")
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    h = dt / substeps
    xs = x
    for _ in range(substeps):
        k1 = _xdot(ca, xs, u, params)
        k2 = _xdot(ca, xs + 0.5 * h * k1, u, params)
        k3 = _xdot(ca, xs + 0.5 * h * k2, u, params)
        k4 = _xdot(ca, xs + h * k3, u, params)
        xs = xs + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        if normalize:
            qn = ca.sqrt(ca.sumsqr(xs[6:10]))
            xs = ca.vertcat(xs[0:6], xs[6:10] / qn, xs[10:13])
    return ca.Function("F", [x, u], [xs], ["x", "u"], ["xnext"])
