"""Ancillary nonlinear MPC of the expert RTMPC (Methods, "Nonlinear ancillary MPC").

    min  ||e_N||_P^2 + sum_{i<N} ||e_i||_Q^2 + ||u_i - u_ref,t+i||_R^2
    s.t. x_{i+1} = F(x_i, u_i) (RK4),  x_0 = x0 (a parameter),  G u_i <= h  (U_mpc)

Multiple shooting over N nodes of `step` s. e = [p - p_ref, v - v_ref, mrp(q_ref^-1 ⊗ q),
omega - omega_ref] (12). U_mpc is the actuator polytope of robot_model.limits as rtmpc.sets
builds it (calibrated f_max per module). The inputs are decision variables scaled by
[m g, m g l_x, m g l_y]; x0 enters as a parameter through an equality constraint, so the
sensitivity du0/dx0 follows from the KKT system (rtmpc.sensitivity). Solved by ipopt, warm
started from the previous solution (primal and duals) shifted by the elapsed time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol import CONFIG_DIR, ConfigError, ReferenceArtifact, Section, load_toml
from robot_model import NU, NX, RobotParams, quat_mul1
from rtmpc.problem import casadi_rk4, default_sets

NE = 12  # error coordinates [p, v, mrp, omega]
SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
INEQ_ROWS_PER_NODE = 8  # rows of U_mpc (G u <= h) per node: a lower and an upper bound per module


DEFAULT_CONFIG = CONFIG_DIR / "rtmpc.toml"


@dataclass(frozen=True)
class NmpcConfig:
    """Ancillary NMPC settings. step in s; weights on e and on the scaled input; see the TOML."""

    horizon: int = 20
    step: float = 0.025
    substeps: int = 1
    q_position: tuple[float, float, float] = (1e4, 1e4, 1e4)
    q_velocity: tuple[float, float, float] = (100.0, 100.0, 100.0)
    q_attitude: tuple[float, float, float] = (400.0, 400.0, 1.0)
    q_rate: tuple[float, float, float] = (0.1, 0.1, 0.01)
    r_input: tuple[float, float, float] = (10.0, 10.0, 10.0)
    terminal_scale: float = 1.0
    tol: float = 1e-8
    max_iter: int = 200
    mu_init_warm: float = 1e-4
    active_tol: float = 1e-6

    @property
    def q_diag(self) -> np.ndarray:
        return np.concatenate((self.q_position, self.q_velocity, self.q_attitude, self.q_rate))


def _f3(sec: Section, key: str, default: tuple[float, float, float],
        lo: float = 0.0) -> tuple[float, float, float]:
    v = sec.floats(key, 3, list(default), lo=lo)
    return (v[0], v[1], v[2])


def nmpc_config_from_table(sec: Section) -> NmpcConfig:
    """Build NmpcConfig from an [nmpc] table; errors name the key and value."""
    d = NmpcConfig()
    sec.unknown_keys(list(NmpcConfig.__dataclass_fields__))
    cfg = NmpcConfig(
        horizon=sec.int("horizon", d.horizon, lo=2, hi=400),
        step=sec.float("step", d.step, lo=1e-4, hi=1.0),
        substeps=sec.int("substeps", d.substeps, lo=1, hi=50),
        q_position=_f3(sec, "q_position", d.q_position),
        q_velocity=_f3(sec, "q_velocity", d.q_velocity),
        q_attitude=_f3(sec, "q_attitude", d.q_attitude),
        q_rate=_f3(sec, "q_rate", d.q_rate),
        r_input=_f3(sec, "r_input", d.r_input, lo=1e-9),
        terminal_scale=sec.float("terminal_scale", d.terminal_scale, lo=0.0),
        tol=sec.float("tol", d.tol, lo=1e-14, hi=1e-2),
        max_iter=sec.int("max_iter", d.max_iter, lo=1, hi=10000),
        mu_init_warm=sec.float("mu_init_warm", d.mu_init_warm, lo=1e-12, hi=1.0),
        active_tol=sec.float("active_tol", d.active_tol, lo=0.0, lo_open=True),
    )
    if min(cfg.r_input) <= 0:
        raise ConfigError(f"{sec.where}.r_input: must be > 0, got {cfg.r_input}")
    return cfg


def load_nmpc_config(path: str | Path = DEFAULT_CONFIG) -> NmpcConfig:
    """The [nmpc] section of configs/rtmpc.toml."""
    return nmpc_config_from_table(Section(load_toml(path), str(path)).sub("nmpc"))


def default_input_set(params: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """U_mpc of rtmpc.sets (configs/rtmpc.toml [sets] + calibration) as (G (8, 3), h (8,))."""
    u = default_sets(params).u_mpc
    return u.G, u.h


def input_scale(params: RobotParams) -> np.ndarray:
    """Scale of the input decision variables: [m g (N), m g l_x, m g l_y (N m)]."""
    w = params.weight
    return np.array([w, w * params.arm_x, w * params.arm_y])


@dataclass(frozen=True)
class NmpcStats:
    """ipopt statistics of one solve: iterations, wall time (s, ipopt's own), return status."""

    iterations: int
    time: float
    status: str
    success: bool
    warm: bool


@dataclass(frozen=True)
class NmpcSolution:
    """One solve at time t (s). u0 (3,), X (N+1, 13), U (N, 3) in SI units.

    w: primal vector, lam_g: constraint multipliers (ipopt sign: L = f + lam_g' g),
    p: the parameter vector [x0, X_ref, U_ref scaled]; these three feed the sensitivity.
    """

    t: float
    u0: np.ndarray
    X: np.ndarray
    U: np.ndarray
    stats: NmpcStats
    w: np.ndarray
    lam_g: np.ndarray
    p: np.ndarray
    cost: float

    @property
    def multipliers(self) -> np.ndarray:
        return self.lam_g


# ---------------------------------------------------------------- symbolic helpers (CasADi)

def _mrp_error(ca: Any, q: Any, q_ref: Any) -> Any:
    """mrp(q_ref^-1 ⊗ q) as robot_model.attitude.mrp_error (for q_ref aligned with q)."""
    qc = ca.vertcat(q_ref[0], -q_ref[1], -q_ref[2], -q_ref[3])
    qe = ca.vertcat(*quat_mul1(qc, q))
    return qe[1:4] / (1.0 + qe[0])


def state_error(ca: Any, x: Any, x_ref: Any) -> Any:
    """e (12) = [p, v differences, MRP attitude error, omega difference]."""
    return ca.vertcat(x[0:6] - x_ref[0:6], _mrp_error(ca, x[6:10], x_ref[6:10]),
                      x[10:13] - x_ref[10:13])


def terminal_weight(params: RobotParams, cfg: NmpcConfig) -> np.ndarray:
    """P (12, 12): discrete LQR cost-to-go at hover in e coordinates, yaw rows = stage weights.

    Yaw (MRP z, omega_z) is uncontrollable (no yaw torque), so the Riccati equation is solved
    on the other ten error coordinates.
    """
    import casadi as ca  # casadi: loaded only when an NMPC is built
    from scipy.linalg import solve_discrete_are  # scipy: likewise

    F = casadi_rk4(params, cfg.step, cfg.substeps)
    du = input_scale(params)
    e = ca.SX.sym("e", NE)
    v = ca.SX.sym("v", NU)
    n2 = ca.sumsqr(e[6:9])
    q = ca.vertcat((1 - n2) / (1 + n2), 2 * e[6:9] / (1 + n2))
    x = ca.vertcat(e[0:6], q, e[9:12])
    u = du * (ca.DM([1.0, 0.0, 0.0]) + v)
    xn = F(x, u)
    en = ca.vertcat(xn[0:6], xn[7:10] / (1 + xn[6]), xn[10:13])
    jac = ca.Function("lin", [e, v], [ca.jacobian(en, e), ca.jacobian(en, v)])
    a, b = (np.asarray(m) for m in jac(np.zeros(NE), np.zeros(NU)))
    keep = [0, 1, 2, 3, 4, 5, 6, 7, 9, 10]
    qd = cfg.q_diag
    pr = solve_discrete_are(a[np.ix_(keep, keep)], b[keep], np.diag(qd[keep]),
                            np.diag(cfg.r_input))
    p = np.diag(qd.astype(float))
    p[np.ix_(keep, keep)] = 0.5 * (pr + pr.T)
    return cfg.terminal_scale * p


@dataclass(frozen=True)
class NlpProblem:
    """The NLP in CasADi symbols, for the solver and for the sensitivity.

    w (nw) = [vec(X) (13 (N+1)), vec(Us) (3 N)]; p = [x0 (13), vec(X_ref), vec(Us_ref)];
    g = [X_0 - x0, X_{i+1} - F(X_i, U_i) (i < N), Gs Us_i (i < N)]; the first n_eq rows are
    equalities, the rest Gs Us <= hs. Us = u / u_scale.
    """

    w: Any
    x0: Any
    pref: Any
    f: Any
    g: Any
    n_eq: int
    lbg: np.ndarray
    ubg: np.ndarray
    horizon: int
    u_scale: np.ndarray
    G: np.ndarray
    h: np.ndarray

    @property
    def nw(self) -> int:
        return int(self.w.numel())

    @property
    def u0_index(self) -> np.ndarray:
        """Indices of the scaled u_0 in w."""
        off = NX * (self.horizon + 1)
        return np.arange(off, off + NU)

    def ineq_rows(self, node: int) -> np.ndarray:
        """Rows of g holding the input constraints of node `node`."""
        base = self.n_eq + INEQ_ROWS_PER_NODE * node
        return np.arange(base, base + INEQ_ROWS_PER_NODE)


def build_problem(params: RobotParams, cfg: NmpcConfig,
                  u_set: tuple[np.ndarray, np.ndarray] | None = None) -> NlpProblem:
    """Assemble the multiple-shooting NLP; u_set = (G, h) of U_mpc (default: rtmpc.sets)."""
    import casadi as ca  # casadi: loaded only when an NMPC is built

    n = cfg.horizon
    F = casadi_rk4(params, cfg.step, cfg.substeps)
    us = input_scale(params)
    G, h = u_set if u_set is not None else default_input_set(params)
    G, h = np.asarray(G, dtype=float), np.asarray(h, dtype=float)
    rows = INEQ_ROWS_PER_NODE
    if G.shape != (rows, NU) or h.shape != (rows,) or np.any(h[:4] <= 0):
        raise ValueError(f"U_mpc must be 8 module rows G (8, 3), h (8,) with f_max > 0, got "
                         f"{G.shape}, {h.shape}")
    # rows scaled to O(1): divide each module row by that module's f_max
    row = np.concatenate((h[:4], h[:4]))
    Gs = G * us[None, :] / row[:, None]
    hs = h / row
    X = ca.SX.sym("X", NX, n + 1)
    Us = ca.SX.sym("U", NU, n)
    x0 = ca.SX.sym("x0", NX)
    Xr = ca.SX.sym("Xr", NX, n + 1)
    Ur = ca.SX.sym("Ur", NU, n)
    Q = ca.DM(np.diag(cfg.q_diag))
    R = ca.DM(np.diag(cfg.r_input))
    P = ca.DM(terminal_weight(params, cfg))
    usd = ca.DM(us)
    f = 0
    geq = [X[:, 0] - x0]
    gin = []
    for i in range(n):
        e = state_error(ca, X[:, i], Xr[:, i])
        du = Us[:, i] - Ur[:, i]
        f = f + ca.bilin(Q, e, e) + ca.bilin(R, du, du)
        geq.append(X[:, i + 1] - F(X[:, i], usd * Us[:, i]))
        gin.append(ca.mtimes(ca.DM(Gs), Us[:, i]))
    e_n = state_error(ca, X[:, n], Xr[:, n])
    f = f + ca.bilin(P, e_n, e_n)
    g = ca.vertcat(*geq, *gin)
    n_eq = NX * (n + 1)
    lbg = np.concatenate((np.zeros(n_eq), np.full(INEQ_ROWS_PER_NODE * n, -np.inf)))
    # tightened by 10 tol (1e-7 of f_max): ipopt meets g <= ubg only to its tolerance, and the
    # applied input must lie in U_mpc itself
    ubg = np.concatenate((np.zeros(n_eq), np.tile(hs - 10.0 * cfg.tol, n)))
    return NlpProblem(w=ca.vertcat(ca.vec(X), ca.vec(Us)), x0=x0,
                      pref=ca.vertcat(ca.vec(Xr), ca.vec(Ur)), f=f, g=g, n_eq=n_eq,
                      lbg=lbg, ubg=ubg, horizon=n, u_scale=us, G=G, h=h)


# ---------------------------------------------------------------- reference windows

def reference_window(ref: ReferenceArtifact, t: float, horizon: int,
                     step: float) -> tuple[np.ndarray, np.ndarray]:
    """X_ref (N+1, 13) at t + i step and U_ref (N, 3) at t + i step, i < N.

    Linear interpolation in time (quaternions renormalised, consecutive samples sign-aligned);
    beyond the end the last sample is held.
    """
    tt = t + step * np.arange(horizon + 1)
    s = np.clip(tt / ref.dt, 0.0, ref.t.size - 1)
    k = np.minimum(np.floor(s).astype(int), ref.t.size - 2)
    a = (s - k)[:, None]
    x0, x1 = ref.x[k], ref.x[k + 1]
    q1 = np.where(np.sum(x0[:, 6:10] * x1[:, 6:10], axis=1, keepdims=True) < 0,
                  -x1[:, 6:10], x1[:, 6:10])
    x = (1 - a) * x0 + a * x1
    x[:, 6:10] = (1 - a) * x0[:, 6:10] + a * q1
    x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
    u = (1 - a) * ref.u[k] + a * ref.u[k + 1]
    return x, u[:horizon]


def hover_point_reference(params: RobotParams, duration: float, dt: float = 0.005,
                    p: tuple[float, float, float] = (0.0, 0.0, 0.1),
                    name: str = "hover_point") -> ReferenceArtifact:
    """A constant hover reference at p (m): x = [p, 0, identity, 0], u = [m g, 0, 0]."""
    n = round(duration / dt) + 1
    x = np.zeros((n, NX))
    x[:, 0:3] = p
    x[:, 6] = 1.0
    u = np.tile([params.weight, 0.0, 0.0], (n, 1))
    return ReferenceArtifact(name=name, dt=dt, t=dt * np.arange(n), x=x, u=u,
                             segments=((0.0, dt * (n - 1)),), plane="xyz")


# ---------------------------------------------------------------- the controller

def _interp_rows(a: np.ndarray, s: float) -> np.ndarray:
    """Rows of a (n, k) evaluated at fractional positions i + s, the last row held."""
    n = a.shape[0]
    pos = np.clip(np.arange(n) + s, 0.0, n - 1)
    k = np.minimum(np.floor(pos).astype(int), max(n - 2, 0))
    f = (pos - k)[:, None]
    if n == 1:
        return a.copy()
    return (1 - f) * a[k] + f * a[k + 1]


class Nmpc:
    """The ancillary NMPC. `solve(x0, t, ref)` returns the optimal plan from state x0 at time t.

    Successive calls warm start from the previous solution shifted by the elapsed time
    (primal and duals; ipopt warm_start_init_point with a small mu_init); the first call, a call
    after `reset()` or a call far from the previous one starts cold from the reference.
    """

    def __init__(self, cfg: NmpcConfig, params: RobotParams,
                 u_set: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        import casadi as ca  # casadi: loaded only when an NMPC is built

        self.cfg = cfg
        self.params = params
        self.problem = build_problem(params, cfg, u_set)
        pb = self.problem
        nlp = {"x": pb.w, "p": ca.vertcat(pb.x0, pb.pref), "f": pb.f, "g": pb.g}
        base: dict[str, Any] = {"print_time": False, "record_time": True,
                                "ipopt.print_level": 0, "ipopt.sb": "yes",
                                "ipopt.tol": cfg.tol, "ipopt.max_iter": cfg.max_iter}
        self._cold = ca.nlpsol("nmpc_cold", "ipopt", nlp, base)
        warm = dict(base)
        warm.update({"ipopt.warm_start_init_point": "yes",
                     "ipopt.mu_init": cfg.mu_init_warm,
                     "ipopt.warm_start_bound_push": 1e-9,
                     "ipopt.warm_start_slack_bound_push": 1e-9,
                     "ipopt.warm_start_mult_bound_push": 1e-9})
        self._warm = ca.nlpsol("nmpc_warm", "ipopt", nlp, warm)
        self._prev: NmpcSolution | None = None

    @property
    def horizon(self) -> int:
        return self.cfg.horizon

    def reset(self) -> None:
        """Forget the warm start."""
        self._prev = None

    def warm_from(self, sol: NmpcSolution | None) -> None:
        """Warm start the next solve from `sol` (a solution of this problem; None: cold)."""
        self._prev = sol

    def _unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.cfg.horizon
        X = w[: NX * (n + 1)].reshape(n + 1, NX)
        Us = w[NX * (n + 1):].reshape(n, NU)
        return X, Us * self.problem.u_scale

    def _pack(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        return np.concatenate((X.ravel(), (U / self.problem.u_scale).ravel()))

    def solve(self, x0: np.ndarray, t: float, ref: ReferenceArtifact) -> NmpcSolution:
        """Solve from state x0 (13,) at time t (s) along reference `ref`."""
        cfg, pb = self.cfg, self.problem
        n = cfg.horizon
        x0 = np.asarray(x0, dtype=float).copy()
        prev = self._prev
        warm = prev is not None and 0.0 <= t - prev.t <= cfg.step
        if warm:
            assert prev is not None
            s = (t - prev.t) / cfg.step
            X = _interp_rows(prev.X, s)
            U = _interp_rows(prev.U, s)
            lam_eq = _interp_rows(prev.lam_g[: pb.n_eq].reshape(n + 1, NX), s)
            lam_in = _interp_rows(prev.lam_g[pb.n_eq:].reshape(n, INEQ_ROWS_PER_NODE), s)
            if float(np.dot(X[0, 6:10], x0[6:10])) < 0.0:  # same attitude, other sign
                X[:, 6:10] *= -1.0
                lam_eq[:, 6:10] *= -1.0
            lam_g = np.concatenate((lam_eq.ravel(), np.maximum(lam_in, 0.0).ravel()))
            X[0] = x0
        Xr, Ur = reference_window(ref, t, n, cfg.step)
        if not warm:
            X = Xr.copy()
            if float(np.dot(X[0, 6:10], x0[6:10])) < 0.0:
                X[:, 6:10] *= -1.0
            X[0] = x0
            U = Ur.copy()
            lam_g = np.zeros(pb.g.numel())
        # align the reference quaternions with the guess node by node (q and -q are one
        # attitude; the MRP error is small only for the aligned sign)
        flip = np.sum(Xr[:, 6:10] * X[:, 6:10], axis=1) < 0.0
        Xr[flip, 6:10] *= -1.0
        p = np.concatenate((x0, Xr.ravel(), (Ur / pb.u_scale).ravel()))
        solver = self._warm if warm else self._cold
        args: dict[str, Any] = {"x0": self._pack(X, U), "p": p, "lbg": pb.lbg, "ubg": pb.ubg}
        if warm:
            args["lam_g0"] = lam_g
        res = solver(**args)
        st = solver.stats()
        w = np.asarray(res["x"]).ravel()
        Xs, Us = self._unpack(w)
        status = str(st.get("return_status", "unknown"))
        stats = NmpcStats(iterations=int(st.get("iter_count", -1)),
                          time=float(st.get("t_wall_total", math.nan)),
                          status=status, success=status in SUCCESS, warm=warm)
        sol = NmpcSolution(t=float(t), u0=Us[0].copy(), X=Xs, U=Us, stats=stats, w=w,
                           lam_g=np.asarray(res["lam_g"]).ravel(), p=p,
                           cost=float(res["f"]))
        self._prev = sol if stats.success else None
        return sol


def lateral_move_reference(params: RobotParams, distance: float = 0.3, move: float = 0.53,
                           hold: float = 0.5, height: float = 0.1, dt: float = 0.005,
                           name: str = "lateral_move") -> ReferenceArtifact:
    """A saccade-like xz-plane reference for tests and benchmarks (not the library's generator).

    Hover at (0, 0, height) for `hold` s, move `distance` m along x in `move` s on a septic
    smoothstep (zero velocity, acceleration and jerk at both ends; peak speed
    35/16 distance/move), hover for `hold` s. x_ref, u_ref from differential flatness: thrust
    vector m (a + g e_z) + c v, pitch from its direction, tau_y = Iyy theta'' + drag.
    """
    n = round((2 * hold + move) / dt) + 1
    t = dt * np.arange(n)
    tau = np.clip((t - hold) / move, 0.0, 1.0)
    s = tau**4 * (35 - 84 * tau + 70 * tau**2 - 20 * tau**3)
    sd = 140 * tau**3 * (1 - tau) ** 3 / move
    sdd = 420 * tau**2 * (1 - tau) ** 2 * (1 - 2 * tau) / move**2
    m, c = params.mass, params.drag_translational
    px, vx, ax = distance * s, distance * sd, distance * sdd
    tx = m * ax + c * vx
    tz = np.full(n, m * params.gravity)
    theta = np.arctan2(tx, tz)
    wy = np.gradient(theta, dt)
    wyd = np.gradient(wy, dt)
    x = np.zeros((n, NX))
    x[:, 0] = px
    x[:, 2] = height
    x[:, 3] = vx
    x[:, 6] = np.cos(theta / 2)
    x[:, 8] = np.sin(theta / 2)
    x[:, 11] = wy
    u = np.zeros((n, NU))
    u[:, 0] = np.hypot(tx, tz)
    u[:, 2] = params.inertia[1] * wyd + params.drag_rotational * wy * np.abs(wy)
    return ReferenceArtifact(name=name, dt=dt, t=t, x=x, u=u,
                             segments=((hold, hold + move),), plane="xz")
