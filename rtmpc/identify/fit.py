"""The rig's parameters from its own flights: equation error on the pose record.

Model (the controller's, robot_model.dynamics, with what a rig adds to it):

    m (a + g e3) + c_tra v          = R e3 sum_i k_i f_i(t - D) + F_ext(t)        (world)
    I w_dot + w x I w + c_rot w|w|  = tau(k_i f_i(t - D)) + tau_ext(t)           (body x, y)

m = mass_scale m0, I = inertia_scale I0 (configs/robot.toml), k_i = 1 + mapping_error_i,
f_i the calibrated lift of the latched amplitude (configs/actuators.toml) through the
actuator's second-order Butterworth low-pass at cutoff_hz, D the loop's total delay from a
cycle's start to the pose's place on the frame line (actuator delay + mocap latency).
F_ext(t) and tau_ext(t) are piecewise linear in time (knots every KNOT_S), beside an extra
linear drag (tether, inflow lift loss), a rate damping (flapping counter-torque) and torques
that follow the attitude (the tether's bend and off-centre pull): they are solved in closed
form for every trial of the other parameters (variable projection). Positions and attitudes
are low-passed (zero-phase, SMOOTH_HZ) before differentiating, and every regressor gets the
same filter, so the equations still hold after filtering while the noise is cut.

Two steps, repeated twice:
1. the translational equations by scipy.optimize.least_squares: the collective thrust gain
   (thrust over the weighed mass), cutoff_hz and D; intervals from its Jacobian, the residual
   variance and the filter's correlation time;
2. the rotational equations, linear in theta_i = k_i / inertia_scale, by instrumental
   variables: the controller cancels the disturbance torques it sees, so the commanded
   torques are correlated with what is left of them and ordinary least squares would shrink
   theta (inertia too large). The instruments are the same regressors built from the
   reference's feed-forward wrench (references/NAME.npz, allocated to unit forces), which the
   disturbances do not move. The collective of step 1 then sets the common scale of theta:
   k_i and inertia_scale. Their intervals come from the IV covariance, by sampling.

What one flight cannot tell apart (the report says so):
- mass and the mean calibration error: thrust over mass is what moves the robot; only the
  translational drag (c_tra known) involves the mass alone, and the tether's drag adds to it;
- mocap latency and actuator delay: two pure delays in series act as one;
- arm length and inertia: only arm / inertia sets the angular response (arms are taken as
  configured);
- amplifier gain error and calibration error: both scale a module's lift;
- the calibration's diagonal mode (errors +, -, +, -): equal lifts along it make no wrench,
  so only the roll-pitch cross-coupling and the diagonal doublets see it; it is the least
  certain part of the fit (docs/results/identify.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol import ReferenceArtifact
from robot_model import ActuatorBank, RobotParams, quat_to_rotmat, unit_force_matrix
from rtmpc.identify.data import FlightData, Run

SMOOTH_HZ = 8.0
"""Hz: zero-phase low-pass of poses and regressors before differentiating. The derivative
noise grows as SMOOTH_HZ^2.5 (0.25 mm, 0.36 deg at 400 Hz: ~0.06 m/s^2, ~1.4 rad/s^2 at
8 Hz); the thrust steps and doublets carry most of their energy below it."""
KNOT_S = 1.0
"""s: knot spacing of the piecewise-linear external force and torque."""
EDGE_S = 0.3
"""s: left out at both ends of an airborne stretch (filter transients)."""
FINE_DT = 1.0e-4
"""s: grid on which the actuator filter is run."""
NAMES = ("mass_scale", "mapping_error_1", "mapping_error_2", "mapping_error_3",
         "mapping_error_4", "inertia_scale", "cutoff_hz", "total_delay_ms")
START = np.array([1.0, 100.0, 6.0])
"""Translational start: the configured thrust, the paper's ~100 Hz actuators (force within
3 ms), the configured actuation delay plus Vicon latency (ms)."""
LOWER = np.array([0.5, 20.0, 0.0])
UPPER = np.array([2.0, 1000.0, 30.0])
SCALE = np.array([0.02, 20.0, 1.0])
ROLL = np.array([-1.0, 1.0, 1.0, -1.0])   # tau_x = l_x sum ROLL_i f_i
PITCH = np.array([-1.0, -1.0, 1.0, 1.0])  # tau_y = l_y sum PITCH_i f_i
SAMPLES = 4000
"""Draws of the IV estimate for the intervals of k_i and inertia_scale."""


@dataclass
class _Prepared:
    """One airborne stretch: filtered kinematics on its rows, nuisance bases, fine grids."""

    t_all: np.ndarray        # (N_all,) s
    rows: slice              # the rows used (edges cut)
    acc_g: np.ndarray        # (N, 3) a + g e3, m/s^2
    v: np.ndarray            # (N, 3) m/s
    r3: np.ndarray           # (N_all, 3) body z in world
    y_rot: np.ndarray        # (N, 2) I0 w_dot + (w x I0 w), N m, body x, y
    basis_t: list[np.ndarray]  # per world axis: F_ext(t) knots, velocity (extra drag)
    basis_r: list[np.ndarray]  # per body axis: tau_ext(t) knots, rate, tilt, c_rot w|w|
    b: np.ndarray
    a: np.ndarray
    tf: np.ndarray           # (Nf,) s, fine grid
    lift: np.ndarray         # (Nf, 4) N, calibrated lift of the latched amplitudes
    lift_ref: np.ndarray | None  # (Nf, 4) N, the reference's unit forces (instrument)


@dataclass(frozen=True)
class Fit:
    """The fitted parameters, their 95 % intervals and what the fit left over.

    values / ci95: by NAMES (mass_scale is held: interval 0). f_ext: (3,) N, mean fitted
    external force (world). rms: residual RMS of the translational (m/s^2) and rotational
    (rad/s^2) equations. n_rows: pose rows used. message: the optimizer's.
    """

    values: dict[str, float]
    ci95: dict[str, float]
    f_ext: np.ndarray
    rms: dict[str, float]
    n_rows: int
    message: str


def _lowpass(period: float) -> tuple[np.ndarray, np.ndarray]:
    from scipy.signal import butter  # scipy: only the offline fit needs it

    b, a = butter(4, SMOOTH_HZ, fs=1.0 / period)
    return b, a


def _filt(b: np.ndarray, a: np.ndarray, x: np.ndarray) -> np.ndarray:
    from scipy.signal import filtfilt  # scipy: likewise

    return np.asarray(filtfilt(b, a, x, axis=0))


def _hat_basis(t: np.ndarray) -> np.ndarray:
    """(N, nb) piecewise-linear hat functions on knots every KNOT_S over t."""
    n_k = max(2, math.ceil((t[-1] - t[0]) / KNOT_S) + 1)
    knots = np.linspace(t[0], t[-1], n_k)
    eye = np.eye(n_k)
    return np.stack([np.interp(t, knots, eye[j]) for j in range(n_k)], axis=1)


def _orth(m: np.ndarray) -> np.ndarray:
    return np.asarray(np.linalg.qr(m)[0])


def _minus(q: np.ndarray, x: np.ndarray) -> np.ndarray:
    """x with its projection on the orthonormal columns q removed."""
    return x - q @ (q.T @ x)


def _body_rates(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 3) rad/s: omega = 2 conj(q) (x) q_dot, vector part (body frame)."""
    qd = np.gradient(q, t, axis=0)
    w, x, y, z = q.T
    return np.stack([2.0 * (w * qd[:, 1] - x * qd[:, 0] - y * qd[:, 3] + z * qd[:, 2]),
                     2.0 * (w * qd[:, 2] + x * qd[:, 3] - y * qd[:, 0] - z * qd[:, 1]),
                     2.0 * (w * qd[:, 3] - x * qd[:, 2] + y * qd[:, 1] - z * qd[:, 0])],
                    axis=1)


def _reference_forces(fd: FlightData, ref: ReferenceArtifact | None, tf: np.ndarray,
                      robot: RobotParams) -> np.ndarray | None:
    """(Nf, 4) N: the reference's feed-forward wrench as unit forces at server times tf."""
    if ref is None or not math.isfinite(fd.t_start):
        return None
    tau = np.clip(tf - fd.t_start, ref.t[0], ref.t[-1])
    u = np.stack([np.interp(tau, ref.t, ref.u[:, j]) for j in range(3)], axis=1)
    return u @ unit_force_matrix(robot.arm_x, robot.arm_y).T


def _prepare(fd: FlightData, run: Run, robot: RobotParams, bank: ActuatorBank,
             ref: ReferenceArtifact | None) -> _Prepared | None:
    b, a = _lowpass(fd.period)
    t = run.t
    edge = round(EDGE_S / fd.period)
    if t.size < 2 * edge + 50:
        return None
    p = _filt(b, a, run.p)
    q = _filt(b, a, run.q)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    v = np.gradient(p, t, axis=0)
    acc = np.gradient(v, t, axis=0)
    om = _body_rates(q, t)
    wdot = np.gradient(om, t, axis=0)
    i0 = np.asarray(robot.inertia, dtype=float)
    rows = slice(edge, t.size - edge)
    y_rot = (wdot * i0 + np.cross(om, om * i0))[rows, 0:2]
    hats = _hat_basis(t[rows])
    zb = quat_to_rotmat(q)[rows, 2, 0:2]  # world z in the body frame: the tether's bend
    drag = (om * np.abs(om))[rows]
    basis_t = [_orth(np.c_[hats, v[rows, j]]) for j in range(3)]
    basis_r = [_orth(np.c_[hats, om[rows, j], zb, drag[:, j]]) for j in range(2)]
    # fine grid of the latched calibrated lifts over this stretch (and 80 ms before it)
    tf = np.arange(t[0] - 0.08, t[-1] + FINE_DT, FINE_DT)
    k = np.searchsorted(fd.t_cycle, tf, side="right") - 1
    amps = np.where(k[:, None] >= 0, fd.amps[np.clip(k, 0, None)], 0.0)
    lift = np.stack([bank.maps[i].force(amps[:, i]) for i in range(4)], axis=1)
    return _Prepared(t, rows, acc[rows] + np.array([0.0, 0.0, robot.gravity]), v[rows],
                     quat_to_rotmat(run.q)[:, :, 2], y_rot, basis_t, basis_r, b, a, tf, lift,
                     _reference_forces(fd, ref, tf, robot))


def _actuated(prep: _Prepared, lift: np.ndarray, cutoff: float, delay: float) -> np.ndarray:
    """(4, N_all) N: lifts through the Butterworth at cutoff (Hz), delayed by delay (s)."""
    from scipy.signal import butter, lfilter, lfilter_zi  # scipy: offline fit only

    bb, ab = butter(2, min(cutoff, 0.45 / FINE_DT), fs=1.0 / FINE_DT)
    zi = lfilter_zi(bb, ab)
    f = np.stack([lfilter(bb, ab, lift[:, i], zi=zi * lift[0, i])[0] for i in range(4)],
                 axis=1)
    return np.stack([np.interp(prep.t_all - delay, prep.tf, f[:, i]) for i in range(4)])


def _world(prep: _Prepared, fi: np.ndarray) -> np.ndarray:
    """(4, N, 3) N: each module's lift along body z, low-passed like the poses."""
    n = len(prep.t_all)
    fw = (fi[:, :, None] * prep.r3[None, :, :]).transpose(1, 0, 2).reshape(n, 12)
    return _filt(prep.b, prep.a, fw).reshape(n, 4, 3).transpose(1, 0, 2)[:, prep.rows]


def _torques(prep: _Prepared, fi: np.ndarray, robot: RobotParams) -> np.ndarray:
    """(4, N, 2) N m: each module's roll and pitch torque, low-passed like the poses."""
    n = len(prep.t_all)
    tb = np.stack([robot.arm_x * ROLL[:, None] * fi, robot.arm_y * PITCH[:, None] * fi],
                  axis=2).transpose(1, 0, 2).reshape(n, 8)
    return _filt(prep.b, prep.a, tb).reshape(n, 4, 2).transpose(1, 0, 2)[:, prep.rows]


class _Translation:
    """Projected translational residuals (m/s^2) for z = [collective, cutoff_hz, delay_ms]."""

    def __init__(self, preps: list[_Prepared], robot: RobotParams, mass: float) -> None:
        self.preps = preps
        self.robot = robot
        self.mass = mass
        self.share = np.ones(4)  # k_i over the collective (from the rotation)
        self.weights = np.ones(3)
        self._cache: dict[tuple[float, float], list[np.ndarray]] = {}

    def regressors(self, cutoff: float, delay: float) -> list[np.ndarray]:
        key = (round(cutoff, 9), round(delay, 12))
        hit = self._cache.get(key)
        if hit is None:
            hit = [_world(p, _actuated(p, p.lift, cutoff, delay)) for p in self.preps]
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[key] = hit
        return hit

    def parts(self, z: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per stretch: (residual (N, 3) m/s^2, the fitted F_ext(t) / m and drag part)."""
        out = []
        k = z[0] * self.share
        for prep, fw in zip(self.preps, self.regressors(z[1], z[2] * 1e-3), strict=True):
            r = prep.acc_g + (self.robot.drag_translational * prep.v
                              - np.einsum("i,inj->nj", k, fw)) / self.mass
            fit = np.stack([r[:, j] - _minus(q, r[:, j]) for j, q in enumerate(prep.basis_t)],
                           axis=1)
            out.append((r - fit, fit))
        return out

    def __call__(self, z: np.ndarray) -> np.ndarray:
        return np.concatenate([(r / self.weights).ravel() for r, _ in self.parts(z)])


def _rotation_iv(preps: list[_Prepared], robot: RobotParams, cutoff: float, delay: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(theta (4,), its covariance (4, 4), residual (M, 2) rad/s^2, weight) by instrumental
    variables, or by least squares where no reference is known."""
    ys, xs, zs = [], [], []
    for prep in preps:
        tb = _torques(prep, _actuated(prep, prep.lift, cutoff, delay), robot)
        tz = (_torques(prep, _actuated(prep, prep.lift_ref, cutoff, delay), robot)
              if prep.lift_ref is not None else tb)
        for j, q in enumerate(prep.basis_r):
            ys.append(_minus(q, prep.y_rot[:, j]))
            xs.append(_minus(q, tb[:, :, j].T))
            zs.append(_minus(q, tz[:, :, j].T))
    y, x, z = np.concatenate(ys), np.concatenate(xs), np.concatenate(zs)
    zx = z.T @ x
    theta = np.linalg.solve(zx, z.T @ y)
    r = y - x @ theta
    s2 = float(r @ r) / max(r.size - 4, 1)
    zx_inv = np.linalg.inv(zx)
    fs = 1.0 / float(np.mean(np.diff(preps[0].t_all)))
    cov = zx_inv @ (z.T @ z) @ zx_inv.T * s2 * fs / (2.0 * SMOOTH_HZ)
    i0 = np.asarray(robot.inertia, dtype=float)[0:2]
    res = np.stack([np.concatenate(ys[j::2]) - np.concatenate(xs[j::2]) @ theta
                    for j in range(2)], axis=1) / i0
    return theta, cov, res, math.sqrt(s2)


def fit(flights: list[FlightData], robot: RobotParams, bank: ActuatorBank,
        references: dict[str, ReferenceArtifact] | None = None,
        mass_scale: float = 1.0) -> Fit:
    """Fit NAMES to the flights (see the module docstring).

    references: the library references by name, for the instruments (a flight of a
    trajectory not among them is fitted by plain least squares). mass_scale: the weighed mass
    over the configured one. The flight cannot separate the mass from the collective thrust
    (module docstring), so it is held; its interval is 0.
    """
    from scipy.optimize import least_squares  # scipy: only the offline fit needs it

    refs = references or {}
    preps = [p for fd in flights for run in fd.runs
             if (p := _prepare(fd, run, robot, bank, refs.get(fd.trajectory or ""))) is not None]
    if not preps:
        raise ValueError("no airborne stretch long enough to fit")
    tr = _Translation(preps, robot, mass_scale * robot.mass)
    z = START.copy()
    # the delay's cost has local minima a DAC cycle apart: start from the best of a grid
    grid = np.arange(1.0, 14.0, 0.5)
    costs = [float(np.sum(tr(np.r_[z[0:2], d]) ** 2)) for d in grid]
    z[2] = float(grid[int(np.argmin(costs))])
    res: Any = None
    theta = np.ones(4)
    cov_theta = np.eye(4)
    for _ in range(2):
        res = least_squares(tr, z, bounds=(LOWER, UPPER), x_scale=SCALE, method="trf",
                            diff_step=1e-4, max_nfev=100)
        z = res.x
        rt = np.concatenate([r for r, _ in tr.parts(z)])
        tr.weights = np.std(rt, axis=0)
        res = least_squares(tr, z, bounds=(LOWER, UPPER), x_scale=SCALE, method="trf",
                            diff_step=1e-4, max_nfev=100)
        z = res.x
        theta, cov_theta, rr, _ = _rotation_iv(preps, robot, z[1], z[2] * 1e-3)
        tr.share = theta / float(np.mean(theta))
    # common scale: the collective thrust of the translation, k_i = z0 * share_i
    k = z[0] * theta / float(np.mean(theta))
    inertia = float(z[0] / np.mean(theta))
    ci_t = _intervals(res, flights)
    rng = np.random.default_rng(0)
    th = rng.multivariate_normal(theta, cov_theta, size=SAMPLES)
    c0 = z[0] + ci_t[0] / 1.96 * rng.standard_normal(SAMPLES)
    ks = c0[:, None] * th / th.mean(axis=1, keepdims=True)
    ins = c0 / th.mean(axis=1)
    half = lambda a: float(np.percentile(a, 97.5) - np.percentile(a, 2.5)) / 2.0  # noqa: E731
    parts = tr.parts(z)
    rt = np.concatenate([r for r, _ in parts])
    fit_t = np.concatenate([f for _, f in parts])
    m = mass_scale * robot.mass
    values = (mass_scale, *(float(v) - 1.0 for v in k), inertia, float(z[1]), float(z[2]))
    ci = (0.0, *(half(ks[:, i]) for i in range(4)), half(ins), float(ci_t[1]),
          float(ci_t[2]))
    rms = {"accel_ms2": float(np.sqrt(np.mean(rt ** 2))),
           "angular_accel_rads2": float(np.sqrt(np.mean(rr ** 2)))}
    f_ext = m * fit_t.mean(axis=0)  # F_ext(t) and the extra drag, averaged over the flight
    return Fit(dict(zip(NAMES, values, strict=True)), dict(zip(NAMES, ci, strict=True)),
               f_ext, rms, sum(p.acc_g.shape[0] for p in preps),
               str(res.message))


def _intervals(res: Any, flights: list[FlightData]) -> np.ndarray:
    """95 % half-widths from the Jacobian: residual variance, and the low-pass's correlation
    (about fs / (2 SMOOTH_HZ) neighbouring rows carry one independent sample)."""
    jac = np.asarray(res.jac)
    r = np.asarray(res.fun)
    dof = max(r.size - jac.shape[1], 1)
    s2 = float(r @ r) / dof
    fs = 1.0 / float(np.mean([f.period for f in flights]))
    cov = np.linalg.pinv(jac.T @ jac) * s2 * fs / (2.0 * SMOOTH_HZ)
    return np.asarray(1.96 * np.sqrt(np.clip(np.diag(cov), 0.0, None)))
