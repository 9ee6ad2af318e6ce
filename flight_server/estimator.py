"""Unscented Kalman filter of the paper (Methods: Unscented Kalman Filter), at 1 kHz.

State s = [p, q, v, omega, tau_ext] (16): position (m, world), attitude quaternion [w,x,y,z]
(body-to-world), velocity (m/s, world), body rate (rad/s, body), external torque (N m, body).
Error state X = [p, e, v, omega, tau_ext] (15), e the MRP of the attitude relative to a
reference quaternion (robot_model.attitude conventions: q = q_ref ⊗ quat(e)).

One prediction: 31 Merwe sigma points from the Cholesky factor of (n + lambda) P around
[p, 0, v, omega, tau_ext], each converted to a quaternion w.r.t. the prior mean, propagated
through the dynamics with tau_ext (robot_model.dynamics, eq. 1-4 with tau_ext added to the
torque), re-expressed as MRPs w.r.t. the propagated central sigma point, weighted mean and
covariance plus Q = diag(density) dt. One update: z = [p_meas, mrp(q_pred^-1 ⊗ q_meas)],
H = [I6 0], gain, NIS gate, Joseph form, state converted back with q_pred as reference.

Sigma-point integrator (`SigmaPropagator`), one step of dt <= 2 ms, inputs held:
    omega' = omega + dt/2 (f(omega) + f(omega + dt f(omega)))   (Heun; torque part exact)
    q'     = q ⊗ exp(dt (omega + omega') / 2)                     (exact exponential)
    v'     = v + dt (F/m (bz(q) + bz(q')) / 2 - g e3 - c/m (v + v') / 2)
    p'     = p + dt (v + v') / 2
Every part is second order; the thrust direction is averaged over the step. Against RK4 at
10 us, one 1 ms step in a 2000 deg/s flip at 1.6 m g with near-full torque errs by ~4e-8 m,
~3e-6 m/s, ~5e-6 rad and ~1e-4 rad/s (tests hold these bounds): 25-1500 times below the
per-step process noise (sqrt(Q dt): 3e-6 m, 4.5e-3 m/s, 1.3e-4 rad, 0.07 rad/s), at about
half the cost of RK4's four derivative evaluations over 31 points.

Asynchrony. The filter runs lagged by `latency_s`: `step(u, now)` logs u (applied from `now`
on) and advances the filter to `now - latency_s`; each queued pose (stamped arrival -
latency_s) is applied when the filter time reaches its stamp: predict exactly to the stamp
(inputs averaged over the interval from the log), update, and stop there for this tick, so a
tick costs one prediction and at most one update. `estimate(now)` propagates the lagged mean
forward to `now` with the logged inputs (mean only, pure-Python floats, cheap).

Call order in a tick: `add_measurement` for each arrived pose, `estimate(now)`, the
controller, then `step(u, now)` with the command just sent.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from robot_model.configio import Section, load_toml
from robot_model.params import RobotParams

DEFAULT_ESTIMATOR_TOML = Path(__file__).resolve().parent.parent / "configs" / "estimator.toml"

N_ERR = 15
N_SIGMA = 2 * N_ERR + 1
# error-state slices
EP = slice(0, 3)
EE = slice(3, 6)
EV = slice(6, 9)
EW = slice(9, 12)
ET = slice(12, 15)

COUNTER_KEYS = (
    "queued", "accepted", "gated", "stale", "duplicate", "out_of_order", "invalid",
    "implausible", "future", "queue_full", "init", "reinit_gated", "reinit_lost",
    "diverged", "coast_lost", "inflated",
)


# ----------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class UkfConfig:
    """Tuning of the filter (configs/estimator.toml).

    alpha, beta, kappa: Merwe sigma-point parameters. latency_s: mocap latency (s).
    max_dt_s: longest prediction step (s). q_*: continuous process-noise densities per
    second: position m^2, attitude MRP^2, velocity (m/s)^2, angular velocity (rad/s)^2,
    tau_ext (N m)^2. r_position_std (m), r_attitude_std (rad): measurement noise.
    init_*: initial standard deviations (m, rad, m/s, rad/s, N m). nis_threshold: gate on the
    6-dof NIS. inflate_after: after that many gated poses in a row, the attitude, velocity
    rate and tau_ext variances are widened by inflate_*_std (rad, m/s, rad/s, N m) and the
    pose retried,
    so a sudden unmodelled motion (a tether snag, a 1000 deg/s tumble) is followed instead
    of gated. max_consecutive_gated: re-initialize after that many. max_coast_s (s),
    warmup_updates, max_position_std (m): health. max_abs_position (m), quat_norm_tol,
    max_future_s (s), max_queue: plausibility. ground_contact, ground_z (m),
    ground_margin (m): ground support in the model.
    """

    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0
    latency_s: float = 0.003
    max_dt_s: float = 0.002
    q_position: float = 1.0e-8
    q_attitude: float = 1.0e-6
    q_velocity: float = 0.02
    q_angular_velocity: float = 5.0
    q_tau_ext: float = 2.0e-12
    r_position_std: float = 2.0e-4
    r_attitude_std: float = 5.2e-3
    init_position_std: float = 1.0e-3
    init_attitude_std: float = 0.02
    init_velocity_std: float = 0.5
    init_angular_velocity_std: float = 5.0
    init_tau_ext_std: float = 5.0e-6
    nis_threshold: float = 22.46
    max_consecutive_gated: int = 20
    inflate_after: int = 2
    inflate_attitude_std: float = 0.05
    inflate_velocity_std: float = 0.3
    inflate_angular_velocity_std: float = 15.0
    inflate_tau_ext_std: float = 1.0e-5
    max_coast_s: float = 0.3
    warmup_updates: int = 10
    max_position_std: float = 0.5
    max_abs_position: float = 10.0
    quat_norm_tol: float = 1.0e-3
    max_future_s: float = 0.1
    max_queue: int = 32
    ground_contact: bool = True
    ground_z: float = 0.0
    ground_margin: float = 0.005

    def q_density(self) -> np.ndarray:
        """Diagonal of the continuous process noise (15,)."""
        return np.repeat([self.q_position, self.q_attitude, self.q_velocity,
                          self.q_angular_velocity, self.q_tau_ext], 3)

    def r_matrix(self) -> np.ndarray:
        """R_ukf (6, 6): position (m^2) and MRP (attitude std / 4)^2."""
        return np.diag(np.repeat([self.r_position_std**2,
                                  (self.r_attitude_std / 4.0) ** 2], 3))

    def p0_diag(self) -> np.ndarray:
        """Initial covariance diagonal (15,)."""
        return np.repeat([self.init_position_std, self.init_attitude_std / 4.0,
                          self.init_velocity_std, self.init_angular_velocity_std,
                          self.init_tau_ext_std], 3) ** 2


def ukf_config_from_table(sec: Section) -> UkfConfig:
    """Build UkfConfig from the `[ukf]` table, validating every key."""
    sec.unknown_keys(["alpha", "beta", "kappa", "latency_s", "max_dt_s", "process_noise",
                      "measurement", "init", "gate", "health", "plausibility", "ground"])
    qn = sec.sub("process_noise")
    qn.unknown_keys(["position", "attitude", "velocity", "angular_velocity", "tau_ext"])
    me = sec.sub("measurement")
    me.unknown_keys(["position_std_m", "attitude_std_rad"])
    ini = sec.sub("init")
    ini.unknown_keys(["position_std_m", "attitude_std_rad", "velocity_std_ms",
                      "angular_velocity_std_rads", "tau_ext_std_nm"])
    ga = sec.sub("gate")
    ga.unknown_keys(["nis_threshold", "max_consecutive_gated", "inflate_after",
                     "inflate_attitude_std_rad", "inflate_velocity_std_ms",
                     "inflate_angular_velocity_std_rads", "inflate_tau_ext_std_nm"])
    he = sec.sub("health")
    he.unknown_keys(["max_coast_s", "warmup_updates", "max_position_std_m"])
    pl = sec.sub("plausibility")
    pl.unknown_keys(["max_abs_position_m", "quat_norm_tol", "max_future_s", "max_queue"])
    gr = sec.sub("ground")
    gr.unknown_keys(["contact", "z", "margin"])
    return UkfConfig(
        alpha=sec.float("alpha", lo=0.0, lo_open=True, hi=1.0),
        beta=sec.float("beta", lo=0.0),
        kappa=sec.float("kappa", lo=-float(N_ERR) + 1e-9),
        latency_s=sec.float("latency_s", lo=0.0, hi=0.1),
        max_dt_s=sec.float("max_dt_s", lo=1e-5, hi=0.01),
        q_position=_pos(qn, "position"),
        q_attitude=_pos(qn, "attitude"),
        q_velocity=_pos(qn, "velocity"),
        q_angular_velocity=_pos(qn, "angular_velocity"),
        q_tau_ext=_pos(qn, "tau_ext"),
        r_position_std=_pos(me, "position_std_m"),
        r_attitude_std=_pos(me, "attitude_std_rad"),
        init_position_std=_pos(ini, "position_std_m"),
        init_attitude_std=ini.float("attitude_std_rad", lo=0.0, lo_open=True, hi=math.pi),
        init_velocity_std=_pos(ini, "velocity_std_ms"),
        init_angular_velocity_std=_pos(ini, "angular_velocity_std_rads"),
        init_tau_ext_std=_pos(ini, "tau_ext_std_nm"),
        nis_threshold=_pos(ga, "nis_threshold"),
        max_consecutive_gated=ga.int("max_consecutive_gated", lo=1),
        inflate_after=ga.int("inflate_after", 2, lo=1),
        inflate_attitude_std=ga.float("inflate_attitude_std_rad", 0.05, lo=0.0),
        inflate_velocity_std=ga.float("inflate_velocity_std_ms", 0.3, lo=0.0),
        inflate_angular_velocity_std=ga.float("inflate_angular_velocity_std_rads", 15.0,
                                              lo=0.0),
        inflate_tau_ext_std=ga.float("inflate_tau_ext_std_nm", 1.0e-5, lo=0.0),
        max_coast_s=_pos(he, "max_coast_s"),
        warmup_updates=he.int("warmup_updates", lo=0),
        max_position_std=_pos(he, "max_position_std_m"),
        max_abs_position=_pos(pl, "max_abs_position_m"),
        quat_norm_tol=pl.float("quat_norm_tol", lo=0.0, lo_open=True, hi=0.5),
        max_future_s=pl.float("max_future_s", lo=0.0),
        max_queue=pl.int("max_queue", lo=1),
        ground_contact=gr.bool("contact"),
        ground_z=gr.float("z"),
        ground_margin=gr.float("margin", lo=0.0),
    )


def _pos(sec: Section, key: str) -> float:
    return sec.float(key, lo=0.0, lo_open=True)


def load_ukf_config(path: str | Path = DEFAULT_ESTIMATOR_TOML) -> UkfConfig:
    """Load `[ukf]` from a TOML file (default configs/estimator.toml)."""
    return ukf_config_from_table(Section(load_toml(path), str(path)).sub("ukf"))


# ----------------------------------------------------------------------------- outputs
@dataclass(frozen=True, eq=False)
class Estimate:
    """The state handed to the controller, propagated to time t (s).

    p (3,) m world; v (3,) m/s world; q (4,) [w,x,y,z] body-to-world; omega (3,) rad/s body;
    tau_ext (3,) N m body; P_diag (15,) covariance diagonal of the lagged filter in error-state
    units; healthy: initialized, warmed up, fresh and not diverged; age_s: t minus the stamp
    of the last accepted pose (inf if none).
    """

    t: float
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    tau_ext: np.ndarray
    P_diag: np.ndarray
    healthy: bool
    age_s: float

    @property
    def cov_trace(self) -> float:
        """Trace of the error-state covariance (mixed units; for health monitoring)."""
        return float(np.sum(self.P_diag))

    @property
    def x(self) -> np.ndarray:
        """State in the robot_model layout [p, v, q, omega] (13,)."""
        return np.concatenate((self.p, self.v, self.q, self.omega))


@dataclass(frozen=True)
class UkfHealth:
    """Filter health: t_filter (s, lagged filter time), age_s (s since the last accepted
    pose stamp), cov_trace, position_std (m), consecutive_gated, initialized, healthy."""

    t_filter: float
    age_s: float
    cov_trace: float
    position_std: float
    consecutive_gated: int
    initialized: bool
    healthy: bool


class UpdateResult(NamedTuple):
    """Outcome of one measurement update: accepted, and the NIS of its innovation."""

    accepted: bool
    nis: float


class _Meas(NamedTuple):
    t: float
    p: np.ndarray
    q: np.ndarray


# ----------------------------------------------------------------------------- unscented core
def merwe_weights(n: int, alpha: float, beta: float,
                  kappa: float) -> tuple[float, np.ndarray, np.ndarray]:
    """(lambda, Wm (2n+1,), Wc (2n+1,)) of Merwe's scaled sigma points."""
    lam = alpha * alpha * (n + kappa) - n
    wm = np.full(2 * n + 1, 0.5 / (n + lam))
    wc = wm.copy()
    wm[0] = lam / (n + lam)
    wc[0] = lam / (n + lam) + 1.0 - alpha * alpha + beta
    return lam, wm, wc


def sigma_points(x: np.ndarray, p: np.ndarray, scale: float, out: np.ndarray) -> np.ndarray:
    """Sigma points as columns: out (n, 2n+1) = [x, x + L_l, x - L_l], L = chol(scale P).

    Raises numpy.linalg.LinAlgError when P is not positive definite.
    """
    n = x.shape[0]
    low = np.linalg.cholesky(p * scale)
    out[:, 0] = x
    np.add(x[:, None], low, out=out[:, 1:n + 1])
    np.subtract(x[:, None], low, out=out[:, n + 1:])
    return out


def weighted_mean_cov(sig: np.ndarray, wm: np.ndarray, wc: np.ndarray,
                      noise: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (n,) and covariance (n, n) of columns sig (n, 2n+1), plus noise.

    noise: (n, n), or (n,) for a diagonal.
    """
    mean = sig @ wm
    d = sig - mean[:, None]
    cov = (d * wc) @ d.T
    if noise.ndim == 1:
        cov.ravel()[:: cov.shape[0] + 1] += noise
    else:
        cov += noise
    return mean, cov


def joseph_update(x: np.ndarray, p: np.ndarray, y: np.ndarray,
                  r: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Kalman update with H = [I_m 0] (m = len(y)) in Joseph form.

    x (n,) mean, p (n, n), y (m,) innovation z - H x, r (m, m). Returns (x+, P+, NIS)
    with K = P H^T S^-1, S = H P H^T + R, P+ = (I - K H) P (I - K H)^T + K R K^T.
    """
    m = y.shape[0]
    n = p.shape[0]
    s = p[:m, :m] + r
    rhs = np.empty((m, n + 1))
    rhs[:, :n] = p[:m, :]
    rhs[:, n] = y
    sol = np.linalg.solve(s, rhs)
    kt = sol[:, :n]              # K^T = S^-1 H P (S symmetric)
    k = kt.T
    nis = float(y @ sol[:, n])
    ikh = np.eye(n)
    ikh[:, :m] -= k
    p_new = ikh @ p @ ikh.T
    p_new += k @ r @ kt
    p_new = 0.5 * (p_new + p_new.T)
    return x + k @ y, p_new, nis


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


def _left_matrix(a: np.ndarray) -> np.ndarray:
    """L(a) (4, 4) with a ⊗ b = L(a) b."""
    return (a @ LEFT).reshape(4, 4)


class SigmaPropagator:
    """Propagate error-state sigma points (15, N) over one step; preallocated buffers.

    `run(sig, q_ref, u, dt, supported)` reads sig (MRPs w.r.t. q_ref), writes the propagated
    points into `self.out` with MRPs w.r.t. the propagated central point (column 0), and
    returns that quaternion (4,). u = [F, tau_x, tau_y]. `supported`: ground holds the robot
    (translational acceleration zero).
    """

    def __init__(self, robot: RobotParams, n_points: int = N_SIGMA) -> None:
        self.n = n_points
        ixx, iyy, izz = (float(v) for v in robot.inertia)
        inv_i = np.array([1.0 / ixx, 1.0 / iyy, 1.0 / izz])
        self.inv_inertia = inv_i[:, None]
        self.drag_i = (robot.drag_rotational * inv_i)[:, None]
        # (omega x I omega)_k / I_k = gyro_k * (omega_{k+1} omega_{k+2})
        self.gyro_i = (np.array([izz - iyy, ixx - izz, iyy - ixx]) * inv_i)[:, None]
        self.c_tra_m = robot.drag_translational / robot.mass
        self.inv_mass = 1.0 / robot.mass
        self.g = robot.gravity
        self.out = np.empty((N_ERR, n_points))
        self._dq = np.empty((4, n_points))
        self._ex = np.empty((4, n_points))
        self._tau = np.zeros((3, 1))
        self._pair = [1, 2, 0, 2, 0, 1]

    def run(self, sig: np.ndarray, q_ref: np.ndarray, u: np.ndarray, dt: float,
            supported: bool = False) -> np.ndarray:
        n = self.n
        out = self.out
        e = sig[EE]
        v = sig[EV]
        w = sig[EW]
        # attitude of each point relative to q_ref: dq = quat(e)
        n2 = (e * e).sum(0)
        inv = 1.0 / (1.0 + n2)
        dq = self._dq
        np.multiply(1.0 - n2, inv, out=dq[0])
        np.multiply(e, inv + inv, out=dq[1:])
        # rate: omega' = omega + dt I^-1 (tau - omega x I omega - c omega |omega| + tau_ext)
        tau = self._tau
        tau[0, 0] = u[1]
        tau[1, 0] = u[2]
        # Heun: the constant torque part is exact, the omega-dependent part trapezoidal
        drive = (sig[ET] + tau) * self.inv_inertia
        acc = drive - self.drag_i * (w * np.abs(w))
        ww = w[self._pair]
        acc -= self.gyro_i * (ww[:3] * ww[3:])
        w1 = out[EW]
        np.multiply(acc, dt, out=w1)
        w1 += w
        acc += drive
        acc -= self.drag_i * (w1 * np.abs(w1))
        ww = w1[self._pair]
        acc -= self.gyro_i * (ww[:3] * ww[3:])
        np.multiply(acc, 0.5 * dt, out=w1)
        w1 += w
        # attitude: dq' = dq ⊗ exp(dt (omega + omega') / 2), exact exponential
        rv = (w + w1) * (0.5 * dt)
        ang = np.sqrt((rv * rv).sum(0))
        np.maximum(ang, 1e-300, out=ang)
        half = 0.5 * ang
        ex = self._ex
        np.cos(half, out=ex[0])
        np.multiply(rv, np.sin(half) / ang, out=ex[1:])
        dq1 = QPROD @ (dq[:, None, :] * ex[None, :, :]).reshape(16, n)
        # translation: thrust direction averaged over the step (world frame), drag implicit
        # (trapezoid): v' = a v + b dt (F/m bz_avg - g e3), p' = p + dt (v + v') / 2
        h = 0.5 * dt * self.c_tra_m
        beta = 1.0 / (1.0 + h)
        v1 = out[EV]
        if supported:
            np.multiply(v, (1.0 - h) * beta, out=v1)
        else:
            quad = (dq[:, None, :] * dq[None, :, :]).reshape(16, n)
            quad += (dq1[:, None, :] * dq1[None, :, :]).reshape(16, n)
            qq = (q_ref[:, None] * q_ref[None, :]).reshape(16)
            rb = (qq @ RBZ).reshape(3, 16)
            rb *= 0.5 * float(u[0]) * self.inv_mass * beta * dt
            np.matmul(rb, quad, out=v1)
            v1[2] -= self.g * beta * dt
            v1 += ((1.0 - h) * beta) * v
        np.add(v, v1, out=out[EP])
        out[EP] *= 0.5 * dt
        out[EP] += sig[EP]
        out[ET] = sig[ET]
        # re-centre on the propagated central point: e' = mrp(dq1_0^-1 ⊗ dq1)
        c0 = dq1[:, 0] * _CONJ
        rel = _left_matrix(c0) @ dq1
        r0 = rel[0]
        k = np.copysign(1.0 / (1.0 + np.abs(r0)), r0)
        np.multiply(rel[1:], k, out=out[EE])
        a = q_ref.tolist()
        b = dq1[:, 0].tolist()
        qn = _qmul(a, b)
        s = 1.0 / math.sqrt(qn[0] * qn[0] + qn[1] * qn[1] + qn[2] * qn[2] + qn[3] * qn[3])
        return np.array([qn[0] * s, qn[1] * s, qn[2] * s, qn[3] * s])


_CONJ = np.array([1.0, -1.0, -1.0, -1.0])


# ----------------------------------------------------------------------------- scalar helpers
def _qmul(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _apply_mrp_f(q: Sequence[float], e: Sequence[float]) -> np.ndarray:
    """q ⊗ quat(e), normalized, from floats (4,)."""
    e0, e1, e2 = e
    n2 = e0 * e0 + e1 * e1 + e2 * e2
    d = 1.0 / (1.0 + n2)
    r = _qmul(q, ((1.0 - n2) * d, 2.0 * e0 * d, 2.0 * e1 * d, 2.0 * e2 * d))
    s = 1.0 / math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2] + r[3] * r[3])
    return np.array([r[0] * s, r[1] * s, r[2] * s, r[3] * s])


def _mrp_rel_f(q_ref: Sequence[float], q: Sequence[float]) -> tuple[float, float, float]:
    """mrp(q_ref^-1 ⊗ q) on the principal set, from floats."""
    w, x, y, z = _qmul((q_ref[0], -q_ref[1], -q_ref[2], -q_ref[3]), q)
    d = 1.0 + w if w >= 0.0 else -(1.0 - w)
    return x / d, y / d, z / d


# ----------------------------------------------------------------------------- the filter
class Ukf:
    """The flight server's UKF: asynchronous poses, 1 kHz steps, lagged by latency_s.

    Public attributes: `initialized`, `counters` (outcome -> count, keys COUNTER_KEYS).
    Time is an argument everywhere (s, the server's monotonic clock).
    """

    def __init__(self, cfg: UkfConfig, robot: RobotParams) -> None:
        self.cfg = cfg
        self.robot = robot
        self._lam, self.wm, self.wc = merwe_weights(N_ERR, cfg.alpha, cfg.beta, cfg.kappa)
        self._scale = N_ERR + self._lam
        self._qd = cfg.q_density()
        self._r = cfg.r_matrix()
        self._p0 = np.diag(cfg.p0_diag())
        self._max_pos_var = cfg.max_position_std**2
        self._prop = SigmaPropagator(robot)
        self._sig = np.empty((N_ERR, N_SIGMA))
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_KEYS, 0)
        self.last_reason: str | None = None
        self.last_nis = math.nan
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the state, the queue and the input log (counters are kept)."""
        self.initialized = False
        self.x = np.zeros(N_ERR)        # error-state mean; x[EE] is always 0 between steps
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self.P = self._p0.copy()
        self.t = -math.inf              # lagged filter time (s)
        self._queue: deque[_Meas] = deque()
        self._inputs: deque[tuple[float, np.ndarray]] = deque()
        self._last_stamp = -math.inf    # newest stamp queued (s)
        self._last_update_t = -math.inf  # stamp of the last accepted pose (s)
        self._updates_since_init = 0
        self._consecutive_gated = 0
        self._last_now = -math.inf

    def set_state(self, t: float, p: np.ndarray, q: np.ndarray, v: np.ndarray,
                  omega: np.ndarray, tau_ext: np.ndarray, P: np.ndarray | None = None) -> None:
        """Initialize at time t (s) from a full state and covariance (15, 15) (default P0)."""
        self.x = np.concatenate((p, np.zeros(3), v, omega, tau_ext)).astype(float)
        self.q = np.asarray(q, dtype=float) / float(np.linalg.norm(q))
        self.P = self._p0.copy() if P is None else np.array(P, dtype=float)
        self.t = float(t)
        self.initialized = True
        self._last_update_t = float(t)
        self._updates_since_init = 0
        self._consecutive_gated = 0

    # ------------------------------------------------------------------ synchronous core
    def predict(self, dt: float, u: np.ndarray) -> None:
        """One prediction over dt (s) with input u = [F, tau_x, tau_y] held.

        Raises numpy.linalg.LinAlgError when P has lost positive definiteness.
        """
        sig = sigma_points(self.x, self.P, self._scale, self._sig)
        q_new = self._prop.run(sig, self.q, u, dt, self._supported(u))
        mean, cov = weighted_mean_cov(self._prop.out, self.wm, self.wc, self._qd * dt)
        self.q = _apply_mrp_f(q_new.tolist(), mean[EE].tolist())
        mean[EE] = 0.0
        self.x = mean
        self.P = cov

    def innovation(self, p_meas: np.ndarray, q_meas: np.ndarray) -> np.ndarray:
        """z - H s^-: [p_meas - p, mrp(q^-1 ⊗ q_meas)] (6,)."""
        y = np.empty(6)
        np.subtract(p_meas, self.x[EP], out=y[:3])
        y[3:] = _mrp_rel_f(self.q.tolist(), np.asarray(q_meas, dtype=float).tolist())
        return y

    def update(self, p_meas: np.ndarray, q_meas: np.ndarray, gate: bool = True) -> UpdateResult:
        """Linear update with one pose (m, unit quaternion); gated on the NIS when `gate`."""
        y = self.innovation(p_meas, q_meas)
        x_new, p_new, nis = joseph_update(self.x, self.P, y, self._r)
        self.last_nis = nis
        if gate and not nis <= self.cfg.nis_threshold:   # NaN is rejected too
            return UpdateResult(False, nis)
        self.q = _apply_mrp_f(self.q.tolist(), x_new[EE].tolist())
        x_new[EE] = 0.0
        self.x = x_new
        self.P = p_new
        return UpdateResult(True, nis)

    def _supported(self, u: np.ndarray) -> bool:
        cfg = self.cfg
        if not cfg.ground_contact or self.x[2] > cfg.ground_z + cfg.ground_margin:
            return False
        qx, qy = float(self.q[1]), float(self.q[2])
        bz2 = 1.0 - 2.0 * (qx * qx + qy * qy)
        return float(u[0]) * bz2 < self.robot.mass * self.robot.gravity

    # ------------------------------------------------------------------ asynchronous API
    def add_measurement(self, p: np.ndarray, q: np.ndarray, t_meas: float) -> str | None:
        """Queue a pose: p (3,) m, q (4,) unit quaternion, t_meas its arrival time (s).

        The pose is applied at t_meas - latency_s. Returns None when queued, else the reason
        it was rejected now ("invalid", "implausible", "duplicate", "out_of_order", "stale",
        "future", "queue_full"); the reason is also counted in `counters`.
        """
        try:
            pa = np.array(p, dtype=float).reshape(3)
            qa = np.array(q, dtype=float).reshape(4)
            t_s = float(t_meas) - self.cfg.latency_s
        except (TypeError, ValueError):
            return self._reject("invalid")
        if not (np.all(np.isfinite(pa)) and np.all(np.isfinite(qa)) and math.isfinite(t_s)):
            return self._reject("invalid")
        qn = math.sqrt(float(qa @ qa))
        if abs(qn - 1.0) > self.cfg.quat_norm_tol:
            return self._reject("invalid")
        if float(np.max(np.abs(pa))) > self.cfg.max_abs_position:
            return self._reject("implausible")
        # frame-level duplicates are caught by flight_server.mocap; here a duplicate is a
        # second pose for the same instant (identical poses at new instants are legitimate:
        # a robot at rest in a noise-free feed)
        if t_s == self._last_stamp:
            return self._reject("duplicate")
        if t_s < self._last_stamp:
            return self._reject("out_of_order")
        if self.initialized and t_s <= self.t:
            return self._reject("stale")
        if t_s > self._last_now + self.cfg.max_future_s and math.isfinite(self._last_now):
            return self._reject("future")
        if len(self._queue) >= self.cfg.max_queue:
            return self._reject("queue_full")
        self._queue.append(_Meas(t_s, pa, qa / qn))
        self._last_stamp = t_s
        self.counters["queued"] += 1
        return None

    def step(self, u: np.ndarray, now: float) -> None:
        """1 kHz tick: log u (applied from `now` on), advance the filter to now - latency_s.

        Poses due by then are applied in time order at their stamps; after the first update
        of a tick the filter stays at its stamp (one prediction per tick).
        """
        try:
            ua = np.array(u, dtype=float).reshape(3)
            ok = math.isfinite(float(ua.sum()))
        except (TypeError, ValueError):
            ok = False
        if not ok:   # a broken command must not stop the filter: hold the last one
            ua = self._inputs[-1][1] if self._inputs else np.zeros(3)
        inputs = self._inputs
        if inputs and now <= inputs[-1][0]:
            inputs[-1] = (inputs[-1][0], ua)
        else:
            inputs.append((float(now), ua))
        self._last_now = float(now)
        target = now - self.cfg.latency_s
        updated = False
        queue = self._queue
        while queue and queue[0].t <= target:
            m = queue.popleft()
            if not self.initialized:
                self._init_from(m)
                continue
            if m.t <= self.t:
                self._reject("stale")
                continue
            if not self._advance(m.t):
                self._init_from(m)
                continue
            self._apply(m)
            updated = True
        if self.initialized and not updated and target > self.t:
            self._advance(target)
        if self.initialized and self.t - self._last_update_t > self.cfg.max_coast_s:
            self.counters["coast_lost"] += 1
            self.initialized = False
        self._prune_inputs()

    def estimate(self, now: float) -> Estimate:
        """The lagged mean propagated to `now` with the logged inputs (mean only)."""
        if not self.initialized:
            return Estimate(float(now), np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]),
                            np.zeros(3), np.zeros(3), np.diag(self.P).copy(), False, math.inf)
        xl = self.x.tolist()
        s = xl[0:3] + self.q.tolist() + xl[6:12]
        te = (xl[12], xl[13], xl[14])
        t = self.t
        horizon = now - t
        if horizon > 0.0:
            n = max(1, math.ceil(horizon / self.cfg.max_dt_s - 1e-9))
            dt = horizon / n
            supported = self._supported(self._inputs[-1][1]) if self._inputs else False
            for _ in range(n):
                u = self._avg_input(t, t + dt)
                s = self._mean_step(s, te, u, dt, supported)
                t += dt
        age = float(now) - self._last_update_t
        return Estimate(float(now), np.array(s[0:3]), np.array(s[7:10]), np.array(s[3:7]),
                        np.array(s[10:13]), np.array(te), np.diag(self.P).copy(),
                        self._healthy(age), age)

    def health(self, now: float) -> UkfHealth:
        """Health figures at `now` (s)."""
        age = float(now) - self._last_update_t
        return UkfHealth(self.t, age, float(np.trace(self.P)),
                         math.sqrt(max(float(np.max(np.diag(self.P)[EP])), 0.0)),
                         self._consecutive_gated, self.initialized, self._healthy(age))

    # ------------------------------------------------------------------ internals
    def _healthy(self, age: float) -> bool:
        return (self.initialized and age <= self.cfg.max_coast_s
                and self._updates_since_init >= self.cfg.warmup_updates)

    def _reject(self, reason: str) -> str:
        self.counters[reason] += 1
        self.last_reason = reason
        return reason

    def _init_from(self, m: _Meas) -> None:
        self.counters["init" if self.counters["init"] == 0 else "reinit_lost"] += 1
        self.set_state(m.t, m.p, m.q, np.zeros(3), np.zeros(3), np.zeros(3))
        self.counters["accepted"] += 1

    def _apply(self, m: _Meas) -> None:
        res = self.update(m.p, m.q)
        if res.accepted:
            self.counters["accepted"] += 1
            self._last_update_t = m.t
            self._updates_since_init += 1
            self._consecutive_gated = 0
        else:
            self._reject("gated")
            self._consecutive_gated += 1
            if self._consecutive_gated >= self.cfg.inflate_after:
                self._inflate()
                res = self.update(m.p, m.q)
                if res.accepted:
                    self.counters["inflated"] += 1
                    self.counters["accepted"] += 1
                    self._last_update_t = m.t
                    self._updates_since_init += 1
                    self._consecutive_gated = 0
            if 0 < self._consecutive_gated >= self.cfg.max_consecutive_gated:
                self.counters["reinit_gated"] += 1
                self.set_state(m.t, m.p, m.q, np.zeros(3), np.zeros(3), np.zeros(3))
        if not self._sane():
            self.counters["diverged"] += 1
            self.set_state(m.t, m.p, m.q, np.zeros(3), np.zeros(3), np.zeros(3))

    def _inflate(self) -> None:
        """Widen the attitude, velocity, rate and tau_ext variances (the model lost the motion)."""
        cfg = self.cfg
        d = np.zeros(N_ERR)
        d[EE] = (cfg.inflate_attitude_std / 4.0) ** 2  # MRP ~ angle / 4
        d[EV] = cfg.inflate_velocity_std**2
        d[EW] = cfg.inflate_angular_velocity_std**2
        d[ET] = cfg.inflate_tau_ext_std**2
        self.P[np.diag_indices(N_ERR)] += d

    def _sane(self) -> bool:
        """Finite mean and covariance, non-negative variances, position std in bounds."""
        d = self.P.ravel()[:: N_ERR + 1]
        total = float(self.x.sum()) + float(d.sum())   # NaN/inf anywhere propagates
        return (math.isfinite(total) and float(d.min()) >= 0.0
                and max(float(d[0]), float(d[1]), float(d[2])) <= self._max_pos_var)

    def _advance(self, t_to: float) -> bool:
        """Predict from self.t to t_to in equal steps <= max_dt_s; False if it failed."""
        span = t_to - self.t
        if span <= 1e-9:
            return True
        if span > self.cfg.max_coast_s + self.cfg.max_dt_s:
            # a gap this long is lost anyway: do not spend ticks integrating it
            self.counters["coast_lost"] += 1
            self.initialized = False
            return False
        n = max(1, math.ceil(span / self.cfg.max_dt_s - 1e-9))
        dt = span / n
        try:
            for _ in range(n):
                self.predict(dt, self._avg_input(self.t, self.t + dt))
                self.t += dt
        except np.linalg.LinAlgError:
            self.counters["diverged"] += 1
            self.initialized = False
            return False
        self.t = t_to
        if not self._sane():
            self.counters["diverged"] += 1
            self.initialized = False
            return False
        return True

    def _avg_input(self, ta: float, tb: float) -> np.ndarray:
        """Time average over [ta, tb] of the logged input (3,).

        Entry i holds from its time to the next entry's; before the first entry u = 0.
        """
        inputs = self._inputs
        n = len(inputs)
        i = n - 1
        while i >= 0 and inputs[i][0] > ta:
            i -= 1
        # entry i (or none, i = -1) is active at ta
        if i >= 0 and (i == n - 1 or inputs[i + 1][0] >= tb):
            return inputs[i][1]
        acc = np.zeros(3)
        t0 = ta
        j = i + 1
        while j < n and t0 < tb:
            t1 = min(inputs[j][0], tb)
            if i >= 0:
                acc += (t1 - t0) * inputs[i][1]
            t0 = t1
            i = j
            j += 1
        if t0 < tb and i >= 0:
            acc += (tb - t0) * inputs[i][1]
        return acc / (tb - ta)

    def _prune_inputs(self) -> None:
        inputs = self._inputs
        while len(inputs) > 1 and inputs[1][0] <= self.t:
            inputs.popleft()
        while len(inputs) > 4096:
            inputs.popleft()

    def _mean_step(self, s: list[float], te: tuple[float, float, float], u: np.ndarray,
                   dt: float, supported: bool) -> list[float]:
        """The sigma-point integrator for one state in floats: s = [p, q, v, omega] (13)."""
        r = self.robot
        ixx, iyy, izz = r.inertia
        c = r.drag_rotational
        px, py, pz, qw, qx, qy, qz, vx, vy, vz, wx, wy, wz = s
        f, tx, ty = float(u[0]), float(u[1]), float(u[2])
        dx, dy, dz = (tx + te[0]) / ixx, (ty + te[1]) / iyy, te[2] / izz
        ax = dx - (c * wx * abs(wx) + (izz - iyy) * wy * wz) / ixx
        ay = dy - (c * wy * abs(wy) + (ixx - izz) * wz * wx) / iyy
        az = dz - (c * wz * abs(wz) + (iyy - ixx) * wx * wy) / izz
        px_, py_, pz_ = wx + dt * ax, wy + dt * ay, wz + dt * az
        ax += dx - (c * px_ * abs(px_) + (izz - iyy) * py_ * pz_) / ixx
        ay += dy - (c * py_ * abs(py_) + (ixx - izz) * pz_ * px_) / iyy
        az += dz - (c * pz_ * abs(pz_) + (iyy - ixx) * px_ * py_) / izz
        w1x, w1y, w1z = wx + 0.5 * dt * ax, wy + 0.5 * dt * ay, wz + 0.5 * dt * az
        rx, ry, rz = 0.5 * dt * (wx + w1x), 0.5 * dt * (wy + w1y), 0.5 * dt * (wz + w1z)
        ang = math.sqrt(rx * rx + ry * ry + rz * rz)
        if ang > 1e-300:
            k = math.sin(0.5 * ang) / ang
            ex = (math.cos(0.5 * ang), k * rx, k * ry, k * rz)
        else:
            ex = (1.0, 0.0, 0.0, 0.0)
        nw, nx, ny, nz = _qmul((qw, qx, qy, qz), ex)
        qn = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        nw, nx, ny, nz = nw * qn, nx * qn, ny * qn, nz * qn
        if supported:
            a0 = a1 = a2 = 0.0
        else:
            b0 = (qx * qz + qw * qy) + (nx * nz + nw * ny)
            b1 = (qy * qz - qw * qx) + (ny * nz - nw * nx)
            b2 = 1.0 - (qx * qx + qy * qy) - (nx * nx + ny * ny)
            fm = f / r.mass
            a0, a1, a2 = fm * b0, fm * b1, fm * b2 - r.gravity
        hc = 0.5 * dt * r.drag_translational / r.mass
        beta = 1.0 / (1.0 + hc)
        alpha = (1.0 - hc) * beta
        v1x, v1y, v1z = (alpha * vx + beta * dt * a0, alpha * vy + beta * dt * a1,
                         alpha * vz + beta * dt * a2)
        h = 0.5 * dt
        return [px + h * (vx + v1x), py + h * (vy + v1y), pz + h * (vz + v1z),
                nw, nx, ny, nz, v1x, v1y, v1z, w1x, w1y, w1z]
