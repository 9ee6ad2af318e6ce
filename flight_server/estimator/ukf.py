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
The sigma points are propagated by flight_server.estimator.propagator.

External force (beyond the paper's filter, which estimates tau_ext only): the velocity
correction dv of every accepted update is integrated, a_ext += force_gain dv (m/s^2, world;
|a_ext| <= max_accel_ext), and the prediction adds a_ext to every point's acceleration. In
steady state the corrections per second equal the acceleration the model misses, so a_ext is
a first-order estimate of F_ext / m (lag 1/force_gain s) and the velocity carries no bias.
`Estimate.f_ext` = m a_ext (N). Reset with the state.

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
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from flight_server.estimator.config import EE, EP, ET, EV, EW, N_ERR, N_SIGMA, UkfConfig
from flight_server.estimator.propagator import SigmaPropagator
from flight_server.estimator.sigma import _cholesky, _inverse, merwe_weights
from flight_server.estimator.tensors import _apply_mrp_f, _mrp_rel_f
from robot_model import RobotParams

COUNTER_KEYS = (
    "queued", "accepted", "gated", "stale", "duplicate", "out_of_order", "invalid",
    "implausible", "future", "queue_full", "init", "reinit_gated", "reinit_lost",
    "diverged", "coast_lost", "inflated",
)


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

    def estimate_ahead(self, now: float, ahead: float,
                       pending: Iterable[tuple[float, np.ndarray]]) -> Estimate:
        """The mean at now + ahead (s): `estimate` carried on under the logged inputs and then
        `pending`, the wrenches already sent and not yet acting ((time from which it acts,
        wrench (3,)) in time order; those at or before `now` are ignored, the log has them).
        The input log is left as it was."""
        inputs = self._inputs
        n0 = len(inputs)
        last = inputs[-1][0] if inputs else -math.inf
        for t, w in pending:
            if t > now and t > last:
                f, tx, ty = w.tolist()
                inputs.append((float(t), (f, tx, ty)))
                last = t
        try:
            return self.estimate(now + ahead)
        finally:
            while len(inputs) > n0:
                inputs.pop()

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
