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

External force (beyond the paper's filter, which estimates tau_ext only): the velocity
correction dv of every accepted update is integrated, a_ext += force_gain dv (m/s^2, world;
|a_ext| <= max_accel_ext), and the prediction adds a_ext to every point's acceleration. In
steady state the corrections per second equal the acceleration the model misses, so a_ext is
a first-order estimate of F_ext / m (lag 1/force_gain s) and the velocity carries no bias.
`Estimate.f_ext` = m a_ext (N). Reset with the state.

Sigma-point integrator (`SigmaPropagator`), one step of dt <= 2 ms, inputs held:
    omega' = omega + dt/2 (f(omega) + f(omega + dt f(omega)))   (Heun; torque part exact)
    q'     = q ⊗ exp(dt (omega + omega') / 2)                     (exact exponential)
    v'     = v + dt (F/m (bz(q) + bz(q')) / 2 - g e3 + a_ext - c/m (v + v') / 2)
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
forward to `now` with the logged inputs (mean only, pure-Python floats, cheap). In real time
the shell reads the mocap socket before the tick, not at it: `step(u, now, read_until)` stops
the filter at read_until - latency_s, so a pose that arrived between the last read and the
tick (a quarter of them, read after it) is still ahead of the filter, not stale.

Call order in a tick: `add_measurement` for each arrived pose, `estimate(now)`, the
controller, then `step(u, now)` with the command just sent.
"""

from __future__ import annotations

import math
import warnings
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from protocol import CONFIG_DIR, Section, load_toml
from robot_model import RobotParams, quat_mul1

DEFAULT_ESTIMATOR_TOML = CONFIG_DIR / "estimator.toml"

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
    ground_margin (m): ground support in the model. force_gain (1/s): bandwidth of the
    external-force estimate (0: none); max_accel_ext (m/s^2): its bound, as an acceleration.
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
    force_gain: float = 0.0
    max_accel_ext: float = 6.0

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
                      "measurement", "init", "gate", "health", "plausibility", "ground",
                      "external_force"])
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
    fe = sec.sub("external_force", default_empty=True)
    fe.unknown_keys(["gain_per_s", "max_accel_ms2"])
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
        force_gain=fe.float("gain_per_s", 0.0, lo=0.0, hi=100.0),
        max_accel_ext=fe.float("max_accel_ms2", 6.0, lo=0.0, lo_open=True, hi=20.0),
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
    tau_ext (3,) N m body; f_ext (3,) N world, the external-force estimate (zeros when the
    filter has none, force_gain 0); P_diag (15,) covariance diagonal of the lagged filter in
    error-state units; healthy: initialized, warmed up, fresh and not diverged; age_s: t
    minus the stamp of the last accepted pose (inf if none).
    """

    t: float
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    tau_ext: np.ndarray
    f_ext: np.ndarray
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


_ESTIMATE_FIELDS = ("t", "p", "v", "q", "omega", "tau_ext", "f_ext", "P_diag", "healthy",
                    "age_s")


def _estimate(*values: object) -> Estimate:
    """Estimate(*values) without the frozen dataclass's per-field setattr (~2-4 us a tick)."""
    est = object.__new__(Estimate)
    est.__dict__.update(zip(_ESTIMATE_FIELDS, values, strict=True))
    return est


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
_CONJ = np.array([1.0, -1.0, -1.0, -1.0])


def _left_matrix(a: np.ndarray) -> np.ndarray:
    """L(a) (4, 4) with a ⊗ b = L(a) b."""
    return (a @ LEFT).reshape(4, 4)


# workspace rows of SigmaPropagator (one (40, N) array; every block a contiguous row range)
_WS_ONE = 15          # constant 1
_WS_AW = 16           # |omega| (3)
_WS_PR1 = 19          # products at omega: omega_k |omega_k| (3), omega_{k+1} omega_{k+2} (3)
_WS_WM = 25           # Heun midpoint omega + dt f(omega) (3)
_WS_AWM = 28          # |midpoint| (3)
_WS_PR2 = 31          # products at the midpoint (6)
_WS_BZ = 37           # R(q_ref) (bz(dq) + bz(dq')) (3)
_WS_ROWS = 40


class SigmaPropagator:
    """Propagate error-state sigma points (15, N) over one step; preallocated buffers.

    `run(sig, q_ref, u, dt, supported)` reads sig (MRPs w.r.t. q_ref), writes the propagated
    points into `self.out` with MRPs w.r.t. the propagated central point (column 0), and
    returns that quaternion (4,). u = [F, tau_x, tau_y]. `supported`: ground holds the robot
    (translational acceleration zero).

    Implementation: NumPy's cost here is per call (~1 us), not per flop, so the step is a
    few whole-block operations on one workspace `ws` (40, N) whose rows hold the sigma
    points [p, e, v, omega, tau_ext], a row of ones and the nonlinear terms (|omega|, the
    drag and gyroscopic products at omega and at the Heun midpoint, the averaged thrust
    direction). Every linear combination of them (the midpoint, the rotation vector, and
    p', v', omega', tau_ext' of the output) is one matrix product with coefficient matrices
    that depend on dt, u and the external acceleration only (filled per call from 16
    scalars). Same equations as the module docstring; results agree with a term-by-term
    evaluation to round-off.
    """

    def __init__(self, robot: RobotParams, n_points: int = N_SIGMA) -> None:
        n = self.n = n_points
        ixx, iyy, izz = (float(v) for v in robot.inertia)
        inv_i = (1.0 / ixx, 1.0 / iyy, 1.0 / izz)
        c_rot = float(robot.drag_rotational)
        drag_i = tuple(c_rot * a for a in inv_i)
        # (omega x I omega)_k / I_k = gyro_k * (omega_{k+1} omega_{k+2})
        gyro_i = ((izz - iyy) / ixx, (ixx - izz) / iyy, (iyy - ixx) / izz)
        self.c_tra_m = float(robot.drag_translational) / float(robot.mass)
        self.inv_mass = 1.0 / float(robot.mass)
        self.g = float(robot.gravity)
        ws = self.ws = np.zeros((_WS_ROWS, n))
        ws[_WS_ONE] = 1.0
        self.out = np.zeros((N_ERR, n))
        self._sig = ws[0:N_ERR]
        self._e = ws[EE]
        self._aw = ws[_WS_AW:_WS_AW + 3]
        self._pr1 = ws[_WS_PR1:_WS_PR1 + 6]
        self._wm = ws[_WS_WM:_WS_WM + 3]
        self._awm = ws[_WS_AWM:_WS_AWM + 3]
        self._pr2 = ws[_WS_PR2:_WS_PR2 + 6]
        self._bz = ws[_WS_BZ:_WS_BZ + 3]
        self._w = ws[EW]
        self._blk_mid = ws[9:_WS_PR1 + 6]      # [omega, tau_ext, 1, |omega|, products]
        self._blk_rot = ws[9:_WS_PR2 + 6]      # ... and the midpoint's
        # factor pairs gathered from ws: the products' left (6) and right (6) factors
        self._idx1 = np.array([9, 10, 11, 10, 11, 9, 16, 17, 18, 11, 9, 10], dtype=np.intp)
        self._idx2 = np.array([25, 26, 27, 26, 27, 25, 28, 29, 30, 27, 25, 26], dtype=np.intp)
        self._fac = np.empty((12, n))
        self._fa, self._fb = self._fac[:6], self._fac[6:]
        # quaternions: [dq (4), dq' (4)], their products, the rotation half-vector, exp
        self._q8 = np.zeros((2, 4, n))
        self._dq, self._dq1 = self._q8[0], self._q8[1]
        self._q32 = np.empty((2, 4, 4, n))
        self._q32_a, self._q32_b = self._q8[:, :, None, :], self._q8[:, None, :, :]
        self._q32_f = self._q32.reshape(32, n)
        self._q16 = np.empty((4, 4, n))
        self._q16_f = self._q16.reshape(16, n)
        self._ex = np.empty((4, n))
        self._dq_b, self._ex_b = self._dq[:, None, :], self._ex[None, :, :]
        self._hv = np.empty((3, n))
        self._rel = np.empty((4, n))
        self._t3 = np.empty((3, n))
        self._r_a, self._r_b = np.empty(n), np.empty(n)
        self._r_h = np.empty(n)
        self._ones_n = np.ones(n)
        self._twos_n = np.full(n, 2.0)
        self._tiny_n = np.full(n, 1e-300)
        self._ones3 = np.ones(3)
        self._qq = np.empty((4, 4))
        self._qq_f = self._qq.reshape(16)
        self._rb2 = np.empty((3, 32))
        self._rb2_f = self._rb2.reshape(96)
        # coefficient matrices, views into one flat buffer; entries that change per call
        # are filled from 16 scalars k (see `_coefficients`) as flat[idx] = k @ basis
        sizes = (3 * 16, 3 * 28, N_ERR * _WS_ROWS)
        self._flat = np.zeros(sum(sizes))
        self._m_mid = self._flat[:sizes[0]].reshape(3, 16)        # cols: ws rows 9..24
        self._m_rot = self._flat[sizes[0]:sizes[0] + sizes[1]].reshape(3, 28)  # 9..36
        self._m_out = self._flat[sizes[0] + sizes[1]:].reshape(N_ERR, _WS_ROWS)
        entries: list[tuple[int, int, int, int, float]] = []   # (matrix, row, col, k, base)
        for i in range(3):
            self._m_mid[i, i] = 1.0
            self._m_out[i, i] = 1.0                 # p' = p + ...
            self._m_out[9 + i, 9 + i] = 1.0         # omega' = omega + ...
            self._m_out[12 + i, 12 + i] = 1.0       # tau_ext' = tau_ext
            # midpoint: omega + dt (I^-1 (tau_ext + tau_u) - drag - gyro)
            entries += [(0, i, 3 + i, 0, inv_i[i]), (0, i, 10 + i, 0, -drag_i[i]),
                        (0, i, 13 + i, 0, -gyro_i[i])]
            # half rotation vector dt/4 (omega + omega')
            #   = dt/2 omega + dt^2/4 drive + dt^2/8 (f(omega) + f(mid))
            entries += [(1, i, i, 0, 0.5), (1, i, 3 + i, 3, 0.25 * inv_i[i]),
                        (1, i, 10 + i, 3, -0.125 * drag_i[i]),
                        (1, i, 13 + i, 3, -0.125 * gyro_i[i]),
                        (1, i, 22 + i, 3, -0.125 * drag_i[i]),
                        (1, i, 25 + i, 3, -0.125 * gyro_i[i])]
            # omega' = omega + dt drive + dt/2 (f + f_mid)
            entries += [(2, 9 + i, 12 + i, 0, inv_i[i]),
                        (2, 9 + i, _WS_PR1 + i, 0, -0.5 * drag_i[i]),
                        (2, 9 + i, _WS_PR1 + 3 + i, 0, -0.5 * gyro_i[i]),
                        (2, 9 + i, _WS_PR2 + i, 0, -0.5 * drag_i[i]),
                        (2, 9 + i, _WS_PR2 + 3 + i, 0, -0.5 * gyro_i[i])]
            # v' = alpha v + k_F bz + gz e3;  p' = p + dt/2 (1 + alpha) v + dt/2 (k_F bz + gz e3)
            entries += [(2, 6 + i, 6 + i, 7, 1.0), (2, 6 + i, _WS_BZ + i, 8, 1.0),
                        (2, i, 6 + i, 6, 1.0), (2, i, _WS_BZ + i, 9, 1.0)]
        for j, k_dt, k_dt2 in ((0, 1, 4), (1, 2, 5)):   # the commanded torques (x, y)
            entries += [(0, j, 6, k_dt, inv_i[j]), (1, j, 6, k_dt2, 0.25 * inv_i[j]),
                        (2, 9 + j, _WS_ONE, k_dt, inv_i[j])]
        for i in range(3):   # gravity and the external-force acceleration (world)
            entries += [(2, 6 + i, _WS_ONE, 10 + i, 1.0), (2, i, _WS_ONE, 13 + i, 1.0)]
        offsets = (0, sizes[0], sizes[0] + sizes[1])
        cols = (16, 28, _WS_ROWS)
        self._idx = np.array([offsets[m] + r * cols[m] + c for m, r, c, _, _ in entries],
                             dtype=np.intp)
        basis = np.zeros((16, len(entries)))
        for j, (_, _, _, k, base) in enumerate(entries):
            basis[k, j] = base
        self._basis = basis
        # kron(q_ref, q_ref) @ RBZ2 = [R(q_ref) BZ, R(q_ref) BZ] (3, 32)
        rbz = RBZ.reshape(16, 3, 16)
        self._rbz2 = np.ascontiguousarray(np.concatenate((rbz, rbz), axis=2).reshape(16, 96))
        self._leftc = np.ascontiguousarray(_CONJ[:, None] * LEFT)  # L(conj(a)) = a @ leftc

    def _coefficients(self, u: np.ndarray | Sequence[float], dt: float,
                      supported: bool, acc: Sequence[float] | None) -> None:
        f, tx, ty = u.tolist() if isinstance(u, np.ndarray) else (float(v) for v in u)
        h = 0.5 * dt * self.c_tra_m
        beta = 1.0 / (1.0 + h)
        alpha = (1.0 - h) * beta
        dt2 = dt * dt
        if supported:
            k_f = gx = gy = gz = 0.0
        else:
            k_f = 0.5 * f * self.inv_mass * beta * dt
            bd = beta * dt
            ax, ay, az = (0.0, 0.0, 0.0) if acc is None else acc
            gx, gy, gz = bd * ax, bd * ay, bd * (az - self.g)
        hd = 0.5 * dt
        k = np.array((dt, dt * tx, dt * ty, dt2, dt2 * tx, dt2 * ty, hd * (1.0 + alpha), alpha,
                      k_f, hd * k_f, gx, gy, gz, hd * gx, hd * gy, hd * gz))
        self._flat[self._idx] = np.dot(k, self._basis)

    def run(self, sig: np.ndarray, q_ref: np.ndarray, u: np.ndarray, dt: float,
            supported: bool = False, acc: Sequence[float] | None = None) -> np.ndarray:
        np.copyto(self._sig, sig)
        qw, qx, qy, qz = self.propagate(q_ref, u, dt, supported, acc)
        return np.array([qw, qx, qy, qz])

    def propagate(self, q_ref: np.ndarray, u: np.ndarray | Sequence[float], dt: float,
                  supported: bool = False, acc: Sequence[float] | None = None
                  ) -> tuple[float, float, float, float]:
        """`run` on the points already in `ws[0:15]`; returns the new central quaternion.
        acc: a known external acceleration (3,) m/s^2, world (the external-force estimate
        over the mass), added to every point's; None for none."""
        self._coefficients(u, dt, supported, acc)
        ws = self.ws
        mul = np.multiply
        dot = np.dot
        # attitude of each point relative to q_ref: dq = quat(e) = [1 - |e|^2, 2 e] / (1 + |e|^2)
        e = self._e
        t3 = self._t3
        ra, rb = self._r_a, self._r_b
        dq = self._dq
        mul(e, e, t3)
        dot(self._ones3, t3, ra)
        np.add(ra, self._ones_n, ra)
        np.divide(self._twos_n, ra, rb)
        np.subtract(rb, self._ones_n, dq[0])
        mul(e, rb, dq[1:4])
        # rates, Heun: products at omega, the midpoint, products there
        np.abs(self._w, self._aw)
        ws.take(self._idx1, 0, self._fac, "clip")
        mul(self._fa, self._fb, self._pr1)
        dot(self._m_mid, self._blk_mid, self._wm)
        np.abs(self._wm, self._awm)
        ws.take(self._idx2, 0, self._fac, "clip")
        mul(self._fa, self._fb, self._pr2)
        # attitude: dq' = dq ⊗ exp(dt (omega + omega') / 2), exact exponential of the half
        # rotation vector hv = dt (omega + omega') / 4: [cos |hv|, hv sin |hv| / |hv|]
        hv = self._hv
        dot(self._m_rot, self._blk_rot, hv)
        mul(hv, hv, t3)
        dot(self._ones3, t3, ra)
        np.maximum(ra, self._tiny_n, out=ra)
        np.sqrt(ra, ra)
        ex = self._ex
        np.cos(ra, ex[0])
        np.sin(ra, rb)
        np.divide(rb, ra, rb)
        mul(hv, rb, ex[1:4])
        mul(self._dq_b, self._ex_b, self._q16)
        dot(QPROD, self._q16_f, self._dq1)
        # thrust direction averaged over the step, in the world: R(q_ref) (bz(dq) + bz(dq'))
        if supported:
            self._bz.fill(0.0)
        else:
            mul(self._q32_a, self._q32_b, self._q32)
            mul(q_ref[:, None], q_ref, self._qq)
            dot(self._qq_f, self._rbz2, self._rb2_f)
            dot(self._rb2, self._q32_f, self._bz)
        out = self.out
        dot(self._m_out, ws, out)
        # re-centre on the propagated central point: e' = mrp(dq'_0^-1 ⊗ dq')
        c0 = self._dq1[:, 0]
        rel = self._rel
        dot(dot(c0, self._leftc).reshape(4, 4), self._dq1, rel)
        np.copysign(self._ones_n, rel[0], rb)
        np.add(rb, rel[0], rb)
        np.divide(rel[1:4], rb, out[EE])
        qn = quat_mul1(q_ref.tolist(), c0.tolist())
        s = 1.0 / math.sqrt(qn[0] * qn[0] + qn[1] * qn[1] + qn[2] * qn[2] + qn[3] * qn[3])
        return qn[0] * s, qn[1] * s, qn[2] * s, qn[3] * s



# ----------------------------------------------------------------------------- scalar helpers
_CHOLESKY_LO: Callable[[np.ndarray], np.ndarray] | None
_INV: Callable[[np.ndarray], np.ndarray] | None
try:  # the gufuncs behind numpy.linalg.cholesky / inv, without ~8 us of Python wrapping
    from numpy.linalg import _umath_linalg

    _CHOLESKY_LO = _umath_linalg.cholesky_lo
    _INV = _umath_linalg.inv
except (ImportError, AttributeError):  # pragma: no cover - other NumPy layouts
    _CHOLESKY_LO = _INV = None

# the gufuncs fill a failed result with NaN and raise the FP "invalid" flag; `_cholesky`
# and `_inverse` then raise LinAlgError themselves, so that warning carries no information
for _name in ("cholesky_lo", "inv"):
    warnings.filterwarnings("ignore", message=f"invalid value encountered in {_name}",
                            category=RuntimeWarning)


def _inverse(a: np.ndarray) -> np.ndarray:
    """Inverse of a (n, n); LinAlgError when a is singular."""
    if _INV is not None:
        try:
            inv = _INV(a)
        except FloatingPointError:
            return np.linalg.inv(a)
        if inv[0, 0] == inv[0, 0]:
            return inv
    return np.linalg.inv(a)


def _cholesky(a: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of a (n, n); LinAlgError when a is not positive definite."""
    if _CHOLESKY_LO is not None:
        try:
            low = _CHOLESKY_LO(a)
        except FloatingPointError:   # np.seterr(invalid="raise") in force
            return np.linalg.cholesky(a)
        if low[-1, -1] == low[-1, -1]:   # not NaN
            return low
    return np.linalg.cholesky(a)


def _apply_mrp_f(q: Sequence[float], e: Sequence[float]) -> np.ndarray:
    """q ⊗ quat(e), normalized, from floats (4,)."""
    e0, e1, e2 = e
    n2 = e0 * e0 + e1 * e1 + e2 * e2
    d = 1.0 / (1.0 + n2)
    r = quat_mul1(q, ((1.0 - n2) * d, 2.0 * e0 * d, 2.0 * e1 * d, 2.0 * e2 * d))
    s = 1.0 / math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2] + r[3] * r[3])
    return np.array([r[0] * s, r[1] * s, r[2] * s, r[3] * s])


def _mrp_rel_f(q_ref: Sequence[float], q: Sequence[float]) -> tuple[float, float, float]:
    """mrp(q_ref^-1 ⊗ q) on the principal set, from floats."""
    w, x, y, z = quat_mul1((q_ref[0], -q_ref[1], -q_ref[2], -q_ref[3]), q)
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
        self._force_gain = float(cfg.force_gain)
        self._max_acc = float(cfg.max_accel_ext)
        ixx, iyy, izz = (float(i) for i in robot.inertia)
        self._mean_consts = (ixx, iyy, izz, float(robot.drag_rotational), izz - iyy,
                             ixx - izz, iyy - ixx, float(robot.mass), float(robot.gravity),
                             float(robot.drag_translational))
        # sigma-point offsets [0, L, -L] sqrt(n + lambda) (column 0 stays zero)
        self._offsets = np.zeros((N_ERR, N_SIGMA))
        self._off_plus = self._offsets[:, 1:N_ERR + 1]
        self._off_minus = self._offsets[:, N_ERR + 1:]
        self._sqrt_scale = np.full((N_ERR, N_ERR), math.sqrt(self._scale))
        # weighted covariance as one product: [D wc, diag(Q dt)] @ [D^T; I]
        self._dev_t = np.zeros((N_SIGMA + N_ERR, N_ERR))
        self._dev_t[N_SIGMA:] = np.eye(N_ERR)
        self._dev_t_top = self._dev_t[:N_SIGMA]
        self._dev_w = np.zeros((N_ERR, N_SIGMA + N_ERR))
        self._dev_w_left = self._dev_w[:, :N_SIGMA]
        self._dev_w_diag = self._dev_w.reshape(-1)[N_SIGMA::N_SIGMA + N_ERR + 1]
        # Joseph form as one product: [I - K H, K] (15, 21) and blockdiag(P, R) / 2 (21, 21)
        self._ak = np.zeros((N_ERR, N_ERR + 6))
        self._ak[:, 6:N_ERR] = np.eye(N_ERR)[:, 6:]
        self._ak_ikh = self._ak[:, :6]
        self._ak_k = self._ak[:, N_ERR:]
        self._eye_h = np.ascontiguousarray(np.eye(N_ERR)[:, :6])
        self._bd = np.zeros((N_ERR + 6, N_ERR + 6))
        self._bd[N_ERR:, N_ERR:] = 0.5 * self._r
        self._bd_p = self._bd[:N_ERR, :N_ERR]
        self._halves = np.full((N_ERR, N_ERR), 0.5)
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
        self.acc_ext = [0.0, 0.0, 0.0]  # external-force estimate / mass (m/s^2, world)
        self.t = -math.inf              # lagged filter time (s)
        self._queue: deque[_Meas] = deque()
        self._inputs: deque[tuple[float, tuple[float, float, float]]] = deque()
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
        self.acc_ext = [0.0, 0.0, 0.0]
        self.t = float(t)
        self.initialized = True
        self._last_update_t = float(t)
        self._updates_since_init = 0
        self._consecutive_gated = 0

    # ------------------------------------------------------------------ synchronous core
    def predict(self, dt: float, u: np.ndarray | Sequence[float]) -> None:
        """One prediction over dt (s) with input u = [F, tau_x, tau_y] held.

        Raises numpy.linalg.LinAlgError when P has lost positive definiteness.
        """
        # the same sigma points, mean and covariance as `sigma_points` and
        # `weighted_mean_cov`, with fewer NumPy calls
        prop = self._prop
        np.multiply(_cholesky(self.P), self._sqrt_scale, self._off_plus)
        np.negative(self._off_plus, self._off_minus)
        np.add(self._offsets, self.x[:, None], prop.ws[0:N_ERR])
        q_new = prop.propagate(self.q, u, dt, self._supported(u), self.acc_ext)
        out = prop.out
        mean = np.dot(out, self.wm)
        np.subtract(out.T, mean, self._dev_t_top)
        np.multiply(self._dev_t_top.T, self.wc, self._dev_w_left)
        np.multiply(self._qd, dt, self._dev_w_diag)
        cov = np.dot(self._dev_w, self._dev_t)
        self.q = _apply_mrp_f(q_new, mean[EE].tolist())
        mean[EE] = 0.0
        self.x = mean
        self.P = cov

    def innovation(self, p_meas: np.ndarray, q_meas: np.ndarray) -> np.ndarray:
        """z - H s^-: [p_meas - p, mrp(q^-1 ⊗ q_meas)] (6,)."""
        x0, x1, x2 = self.x[EP].tolist()
        m0, m1, m2 = np.asarray(p_meas, dtype=float).tolist()
        e0, e1, e2 = _mrp_rel_f(self.q.tolist(), np.asarray(q_meas, dtype=float).tolist())
        return np.array((m0 - x0, m1 - x1, m2 - x2, e0, e1, e2))

    def update(self, p_meas: np.ndarray, q_meas: np.ndarray, gate: bool = True) -> UpdateResult:
        """Linear update with one pose (m, unit quaternion); gated on the NIS when `gate`."""
        y = self.innovation(p_meas, q_meas)
        x_new, p_new, nis = self._joseph(y)
        self.last_nis = nis
        if gate and not nis <= self.cfg.nis_threshold:   # NaN is rejected too
            return UpdateResult(False, nis)
        self.q = _apply_mrp_f(self.q.tolist(), x_new[EE].tolist())
        x_new[EE] = 0.0
        if self._force_gain > 0.0:
            self._learn_force(x_new[EV] - self.x[EV])
        self.x = x_new
        self.P = p_new
        return UpdateResult(True, nis)

    def _learn_force(self, dv: np.ndarray) -> None:
        """Integrate the update's velocity correction dv (3,) m/s into the external
        acceleration: in steady state the corrections per second equal the acceleration
        the model misses, so acc' = force_gain (acc_true - acc), a first-order lag of
        1/force_gain s; the norm is bounded by max_accel_ext."""
        k = self._force_gain
        d0, d1, d2 = dv.tolist()
        a = self.acc_ext
        a0, a1, a2 = a[0] + k * d0, a[1] + k * d1, a[2] + k * d2
        n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        if n > self._max_acc:
            r = self._max_acc / n
            a0, a1, a2 = a0 * r, a1 * r, a2 * r
        self.acc_ext = [a0, a1, a2]

    def _joseph(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """`joseph_update(self.x, self.P, y, R)` with preallocated factors:
        P+ = [I - K H, K] blockdiag(P, R) [I - K H, K]^T, symmetrized; the halves of the
        symmetrization ride in the middle factor (exact: powers of two)."""
        p = self.P
        s_inv = _inverse(np.add(p[:6, :6], self._r))
        kt = np.dot(s_inv, p[:6])             # K^T = S^-1 H P (S symmetric)
        nis = float(np.dot(y, np.dot(s_inv, y)))
        k = kt.T
        np.subtract(self._eye_h, k, self._ak_ikh)
        np.copyto(self._ak_k, k)
        np.multiply(p, self._halves, self._bd_p)
        ak = self._ak
        half = np.dot(np.dot(ak, self._bd), ak.T)
        return self.x + np.dot(k, y), np.add(half, half.T), nis

    def _supported(self, u: np.ndarray | Sequence[float]) -> bool:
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
            px, py, pz = (float(v) for v in np.asarray(p, dtype=float).reshape(3))
            qw, qx, qy, qz = (float(v) for v in np.asarray(q, dtype=float).reshape(4))
            t_s = float(t_meas) - self.cfg.latency_s
        except (TypeError, ValueError):
            return self._reject("invalid")
        # scalar checks: NumPy reductions on 3- and 4-vectors cost more than the pose
        if not math.isfinite(px + py + pz + qw + qx + qy + qz + t_s):
            return self._reject("invalid")
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if abs(qn - 1.0) > self.cfg.quat_norm_tol:
            return self._reject("invalid")
        if max(abs(px), abs(py), abs(pz)) > self.cfg.max_abs_position:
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
        self._queue.append(_Meas(t_s, np.array((px, py, pz)),
                                 np.array((qw / qn, qx / qn, qy / qn, qz / qn))))
        self._last_stamp = t_s
        self.counters["queued"] += 1
        return None

    def step(self, u: np.ndarray, now: float, read_until: float | None = None) -> None:
        """1 kHz tick: log u (applied from `now` on), advance the filter to now - latency_s,
        or to read_until - latency_s when given (s, earlier than now: poses that arrived
        after read_until may still be unread, and the filter must not pass them).

        Poses due by then are applied in time order at their stamps; after the first update
        of a tick the filter stays at its stamp (one prediction per tick).
        """
        try:
            f, tx, ty = np.asarray(u, dtype=float).reshape(3).tolist()
            ua = (f, tx, ty)
            ok = math.isfinite(f + tx + ty)
        except (TypeError, ValueError):
            ok = False
        if not ok:   # a broken command must not stop the filter: hold the last one
            ua = self._inputs[-1][1] if self._inputs else (0.0, 0.0, 0.0)
        inputs = self._inputs
        if inputs and now <= inputs[-1][0]:
            inputs[-1] = (inputs[-1][0], ua)
        else:
            inputs.append((float(now), ua))
        self._last_now = float(now)
        horizon = now if read_until is None else min(now, read_until)
        target = horizon - self.cfg.latency_s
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
        """The lagged mean propagated to `now` with the logged inputs (mean only). The
        propagation covers at most max_coast_s (a bounded cost whatever `now` is): an estimate
        older than that is unhealthy and its mean is held there."""
        if not self.initialized:
            return Estimate(float(now), np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]),
                            np.zeros(3), np.zeros(3), np.zeros(3), self.P.diagonal().copy(),
                            False, math.inf)
        xl = self.x.tolist()
        s = xl[0:3] + self.q.tolist() + xl[6:12]
        te = xl[12:15]
        acc = self.acc_ext
        t = self.t
        horizon = min(now - t, self.cfg.max_coast_s)
        if horizon > 0.0:
            n = max(1, math.ceil(horizon / self.cfg.max_dt_s - 1e-9))
            dt = horizon / n
            supported = self._supported(self._inputs[-1][1]) if self._inputs else False
            for _ in range(n):
                u = self._avg_input(t, t + dt)
                s = self._mean_step(s, te, u, dt, supported, acc)
                t += dt
        age = float(now) - self._last_update_t
        m = self._mean_consts[7]
        a = np.array(s + te + [m * acc[0], m * acc[1], m * acc[2]])
        # a = [p, q, v, omega, tau_ext, f_ext]; the fields are views
        return _estimate(float(now), a[0:3], a[7:10], a[3:7], a[10:13], a[13:16], a[16:19],
                         self.P.diagonal().copy(), self._healthy(age), age)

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
        d = self.P.diagonal().tolist()
        total = sum(self.x.tolist()) + sum(d)   # NaN/inf anywhere propagates
        return (math.isfinite(total) and min(d) >= 0.0
                and max(d[0], d[1], d[2]) <= self._max_pos_var)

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

    def _avg_input(self, ta: float, tb: float) -> tuple[float, float, float]:
        """Time average over [ta, tb] of the logged input [F, tau_x, tau_y] (floats).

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
        a0 = a1 = a2 = 0.0
        t0 = ta
        j = i + 1
        while j < n and t0 < tb:
            t1 = min(inputs[j][0], tb)
            if i >= 0:
                w = t1 - t0
                ui = inputs[i][1]
                a0 += w * ui[0]
                a1 += w * ui[1]
                a2 += w * ui[2]
            t0 = t1
            i = j
            j += 1
        if t0 < tb and i >= 0:
            w = tb - t0
            ui = inputs[i][1]
            a0 += w * ui[0]
            a1 += w * ui[1]
            a2 += w * ui[2]
        span = tb - ta
        return a0 / span, a1 / span, a2 / span

    def _prune_inputs(self) -> None:
        inputs = self._inputs
        while len(inputs) > 1 and inputs[1][0] <= self.t:
            inputs.popleft()
        while len(inputs) > 4096:
            inputs.popleft()

    def _mean_step(self, s: list[float], te: Sequence[float], u: Sequence[float],
                   dt: float, supported: bool, acc: Sequence[float]) -> list[float]:
        """The sigma-point integrator for one state in floats: s = [p, q, v, omega] (13),
        te tau_ext (N m, body), acc the external acceleration (m/s^2, world)."""
        ixx, iyy, izz, c, gx, gy, gz, mass, grav, c_tra = self._mean_consts
        px, py, pz, qw, qx, qy, qz, vx, vy, vz, wx, wy, wz = s
        f, tx, ty = u
        dx, dy, dz = (tx + te[0]) / ixx, (ty + te[1]) / iyy, te[2] / izz
        ax = dx - (c * wx * abs(wx) + gx * wy * wz) / ixx
        ay = dy - (c * wy * abs(wy) + gy * wz * wx) / iyy
        az = dz - (c * wz * abs(wz) + gz * wx * wy) / izz
        px_, py_, pz_ = wx + dt * ax, wy + dt * ay, wz + dt * az
        ax += dx - (c * px_ * abs(px_) + gx * py_ * pz_) / ixx
        ay += dy - (c * py_ * abs(py_) + gy * pz_ * px_) / iyy
        az += dz - (c * pz_ * abs(pz_) + gz * px_ * py_) / izz
        h = 0.5 * dt
        w1x, w1y, w1z = wx + h * ax, wy + h * ay, wz + h * az
        rx, ry, rz = h * (wx + w1x), h * (wy + w1y), h * (wz + w1z)
        ang = math.sqrt(rx * rx + ry * ry + rz * rz)
        if ang > 1e-300:
            k = math.sin(0.5 * ang) / ang
            ew, ex, ey, ez = math.cos(0.5 * ang), k * rx, k * ry, k * rz
        else:
            ew, ex, ey, ez = 1.0, 0.0, 0.0, 0.0
        # q ⊗ exp, as quat_mul1
        nw = qw * ew - qx * ex - qy * ey - qz * ez
        nx = qw * ex + qx * ew + qy * ez - qz * ey
        ny = qw * ey - qx * ez + qy * ew + qz * ex
        nz = qw * ez + qx * ey - qy * ex + qz * ew
        qn = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        nw, nx, ny, nz = nw * qn, nx * qn, ny * qn, nz * qn
        if supported:
            a0 = a1 = a2 = 0.0
        else:
            b0 = (qx * qz + qw * qy) + (nx * nz + nw * ny)
            b1 = (qy * qz - qw * qx) + (ny * nz - nw * nx)
            b2 = 1.0 - (qx * qx + qy * qy) - (nx * nx + ny * ny)
            fm = f / mass
            a0, a1, a2 = fm * b0 + acc[0], fm * b1 + acc[1], fm * b2 - grav + acc[2]
        hc = h * c_tra / mass
        beta = 1.0 / (1.0 + hc)
        alpha = (1.0 - hc) * beta
        v1x, v1y, v1z = (alpha * vx + beta * dt * a0, alpha * vy + beta * dt * a1,
                         alpha * vz + beta * dt * a2)
        return [px + h * (vx + v1x), py + h * (vy + v1y), pz + h * (vz + v1z),
                nw, nx, ny, nz, v1x, v1y, v1z, w1x, w1y, w1z]
