"""Body flips by trajectory optimisation (Methods, the reference-generator problem).

    min_{X, U, T}  sum_i ( t_total + ||x_i - x_hover||^2_Q + ||u_i - u_hover||^2_R )
    s.t.           x_{i+1} = f(x_i, u_i)          (RK4 over the full nonlinear dynamics)
                   S_k x_{j_k} = x_waypoint,k     (hover at start; inverted at mid-flip;
                                                   hover at the same point, one turn later)
                   u_i in U_ref,  x_i in X_ref

solved by ipopt over multiple shooting in two stages: (1) free final time T with `nodes`
intervals; (2) T rounded up to the control step dt and the problem re-solved on the dt grid
with the exact RK4 step of rtmpc.casadi_model, so the result is dynamically consistent with
the simulation at dt. The cost is normalised by the number of terms (the paper's sum divided
by T + 1), which leaves the minimiser unchanged. The quaternion is continuous: one turn about
the body axis takes q from [1, 0, 0, 0] to [-1, 0, 0, 0] (the same attitude), which is how the
waypoints force a full 360-degree rotation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from robot_model import NU, NX, RobotParams
from rtmpc.problem import ConstraintSets, casadi_dynamics, casadi_rk4
from rtmpc.reference.trajectories import FlipSpec


class FlipOptimizationError(RuntimeError):
    """ipopt did not find a feasible flip; the message holds its status."""


@dataclass(frozen=True)
class FlipSolution:
    """A flip on the dt grid: x (N + 1, 13) from hover to hover, u (N, 3) held over each step.

    duration: N dt (s); free_time: the stage-1 optimum (s); stats: solver figures.
    """

    x: np.ndarray
    u: np.ndarray
    dt: float
    duration: float
    free_time: float
    stats: dict[str, Any]


def hover_state(center: np.ndarray, turns: int = 0) -> np.ndarray:
    """Hover at `center` (m) after `turns` full turns (quaternion sign (-1)^turns)."""
    x = np.zeros(NX)
    x[0:3] = center
    x[6] = -1.0 if turns % 2 else 1.0
    return x


def _half_turn(axis: str) -> np.ndarray:
    """Quaternion of a half turn (pi) about body x or y: the inverted mid-flip attitude."""
    return np.array([0.0, 1.0, 0.0, 0.0]) if axis == "x" else np.array([0.0, 0.0, 1.0, 0.0])


def _guess(center: np.ndarray, axis: str, n: int, duration: float) -> tuple[np.ndarray, np.ndarray]:
    """A rotation about the axis with a smoothstep angle profile, at rest in position."""
    tau = np.linspace(0.0, 1.0, n + 1)
    ang = 2.0 * math.pi * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)
    rate = 2.0 * math.pi * (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration
    x = np.zeros((n + 1, NX))
    x[:, 0:3] = center
    x[:, 6] = np.cos(ang / 2)
    k = 7 if axis == "x" else 8
    x[:, k] = np.sin(ang / 2)
    x[:, 10 if axis == "x" else 11] = rate
    return x, np.zeros((n, NU))


def _stage(params: RobotParams, sets: ConstraintSets, spec: FlipSpec, center: np.ndarray,
           n: int, x0: np.ndarray, u0: np.ndarray, free: bool, t_guess: float,
           dt_fixed: float | None) -> tuple[np.ndarray, np.ndarray, float, dict[str, Any]]:
    import casadi as ca  # casadi: loaded only when a flip is optimised

    opti = ca.Opti()
    weight = params.weight
    u_hover = np.array([weight, 0.0, 0.0])
    tau_scale = 4.0 * params.arm_x * 0.5 * float(np.min(sets.u_ref.f_max))
    u_scale = np.array([weight, tau_scale, tau_scale])
    xs = opti.variable(NX, n + 1)
    us_n = opti.variable(NU, n)  # inputs in units of (m g, tau_scale, tau_scale): well scaled
    us = ca.diag(ca.DM(u_scale)) @ us_n
    if free:
        tt = opti.variable()
        opti.subject_to(opti.bounded(spec.duration_min, tt, spec.duration_max))
        opti.set_initial(tt, t_guess)
        f = casadi_dynamics(params)
        h = tt / n

        def step(x: Any, u: Any) -> Any:
            k1 = f(x, u)
            k2 = f(x + 0.5 * h * k1, u)
            k3 = f(x + 0.5 * h * k2, u)
            k4 = f(x + h * k3, u)
            xn = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
            return ca.vertcat(xn[0:6], xn[6:10] / ca.norm_2(xn[6:10]), xn[10:13])
        total: Any = tt
    else:
        assert dt_fixed is not None
        rk = casadi_rk4(params, dt_fixed)

        def step(x: Any, u: Any) -> Any:
            return rk(x, u)
        total = n * dt_fixed

    cost: Any = 0
    f_unit = float(np.mean(sets.u_ref.f_max))  # scale the polytope rows to O(1)
    g_mat = ca.DM(sets.u_ref.G / f_unit)
    h_vec = ca.DM(sets.u_ref.h / f_unit)
    pmin = ca.DM(sets.x_ref.p_min)
    pmax = ca.DM(sets.x_ref.p_max)
    prev_u: Any = ca.DM(u_hover)
    for i in range(n):
        opti.subject_to(xs[:, i + 1] == step(xs[:, i], us[:, i]))
        opti.subject_to(g_mat @ us[:, i] <= h_vec)
        du = (us[:, i] - prev_u)
        cost += spec.w_smooth * ((du[0] / weight) ** 2 + ca.sumsqr(du[1:3] / tau_scale))
        prev_u = us[:, i]
    du = ca.DM(u_hover) - prev_u
    cost += spec.w_smooth * ((du[0] / weight) ** 2 + ca.sumsqr(du[1:3] / tau_scale))
    for i in range(n + 1):
        xi = xs[:, i]
        opti.subject_to(opti.bounded(pmin, xi[0:3], pmax))
        opti.subject_to(ca.sumsqr(xi[3:6]) / sets.x_ref.speed_max ** 2 <= 1.0)
        opti.subject_to(ca.sumsqr(xi[10:13]) / sets.x_ref.rate_max ** 2 <= 1.0)
        cost += (spec.w_position * ca.sumsqr(xi[0:3] - ca.DM(center))
                 + spec.w_velocity * ca.sumsqr(xi[3:6])
                 + spec.w_rate * ca.sumsqr(xi[10:13]))
        if i < n:
            ui = us[:, i]
            cost += (spec.w_thrust * ((ui[0] - weight) / weight) ** 2
                     + spec.w_torque * ca.sumsqr(ui[1:3] / tau_scale))
    opti.subject_to(xs[:, 0] == ca.DM(hover_state(center, 0)))
    opti.subject_to(xs[:, n] == ca.DM(hover_state(center, 1)))
    opti.subject_to(xs[6:10, n // 2] == ca.DM(_half_turn(spec.axis)))
    opti.minimize(spec.w_time * total + cost / (2 * n + 1))
    opti.set_initial(xs, x0.T)
    opti.set_initial(us_n, (u0 / u_scale).T)
    opti.solver("ipopt", {"print_time": False},
                {"print_level": 0, "max_iter": 1000, "tol": 1e-8, "sb": "yes"})
    try:
        sol = opti.solve()
    except RuntimeError as exc:
        status = opti.stats().get("return_status", "unknown")
        raise FlipOptimizationError(f"flip optimisation failed ({status}): {exc}") from exc
    stats = opti.stats()
    x = np.asarray(sol.value(xs)).T
    u = np.asarray(sol.value(us_n)).reshape(NU, n).T * u_scale
    t_val = float(sol.value(tt)) if free else float(total)
    info = {"status": str(stats.get("return_status")),
            "iterations": int(stats.get("iter_count", 0))}
    return x, u, t_val, info


def optimize_flip(params: RobotParams, sets: ConstraintSets, center: np.ndarray,
                  spec: FlipSpec, dt: float) -> FlipSolution:
    """One full flip about spec.axis at the hover point `center` (3,) m, on the dt (s) grid."""
    center = np.asarray(center, dtype=float)
    n1 = spec.nodes
    x0, u0 = _guess(center, spec.axis, n1, spec.duration_guess)
    u0[:] = [params.weight, 0.0, 0.0]
    x1, u1, t_free, info1 = _stage(params, sets, spec, center, n1, x0, u0, True,
                                   spec.duration_guess, None)
    n2 = math.ceil(t_free / dt - 1e-9)
    t_fix = n2 * dt
    # warm start on the dt grid: interpolate the free-time solution
    s1 = np.linspace(0.0, 1.0, n1 + 1)
    s2 = np.linspace(0.0, 1.0, n2 + 1)
    x2g = np.stack([np.interp(s2, s1, x1[:, k]) for k in range(NX)], axis=1)
    x2g[:, 6:10] /= np.linalg.norm(x2g[:, 6:10], axis=1, keepdims=True)
    mid1 = 0.5 * (s1[:-1] + s1[1:])
    mid2 = 0.5 * (s2[:-1] + s2[1:])
    u2g = np.stack([np.interp(mid2, mid1, u1[:, k]) for k in range(NU)], axis=1)
    x2, u2, _, info2 = _stage(params, sets, spec, center, n2, x2g, u2g, False, t_fix, dt)
    stats = {"stage1": info1, "stage2": info2, "free_time": t_free, "nodes": n1, "steps": n2}
    return FlipSolution(x=x2, u=u2, dt=dt, duration=t_fix, free_time=t_free, stats=stats)
