"""UKF of the flight server: unscented transform against filterpy, the sigma-point integrator
against RK4, and closed-loop tracking of a simulated truth with asynchronous, jittered, noisy,
late Vicon poses (gaps, outliers, reordering, fast flips)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from flight_server.estimator import (
    EE,
    EP,
    ET,
    EV,
    EW,
    N_ERR,
    N_SIGMA,
    QPROD,
    RBZ,
    SigmaPropagator,
    Ukf,
    UkfConfig,
    joseph_update,
    load_ukf_config,
    merwe_weights,
    sigma_points,
    weighted_mean_cov,
)
from flight_server.estimator.sigma import _cholesky
from flight_server.estimator.tensors import _CONJ, _left_matrix
from protocol import ConfigError
from robot_model import (
    RobotParams,
    apply_mrp,
    load_robot_params,
    mrp_error,
    quat_conj,
    quat_exp,
    quat_log,
    quat_mul,
    quat_mul1,
    quat_normalize,
    rk4_step,
)

ROBOT = load_robot_params()
CFG = load_ukf_config()
# the filter's equations alone: no external-force estimate (tested on its own below)
CFG_NF = dataclasses.replace(CFG, force_gain=0.0)


def assert_cov_close(a: np.ndarray, b: np.ndarray, tol: float) -> None:
    """Covariances equal entry-wise relative to sqrt(P_ii P_jj) (scale-aware)."""
    d = np.sqrt(np.outer(np.diag(b), np.diag(b)))
    assert np.max(np.abs(a - b) / d) < tol


def angle_between(q1: np.ndarray, q2: np.ndarray) -> float:
    return float(np.linalg.norm(quat_log(quat_mul(quat_conj(q1), q2))))


# ----------------------------------------------------------------------------- filterpy
@pytest.mark.parametrize("alpha,beta,kappa", [(1.0, 2.0, 0.0), (0.3, 2.0, 1.0), (1e-3, 2.0, 0.0)])
def test_weights_and_sigma_points_match_filterpy(alpha: float, beta: float, kappa: float,
                                                 rng: np.random.Generator) -> None:
    n = N_ERR
    ref = MerweScaledSigmaPoints(n, alpha=alpha, beta=beta, kappa=kappa)
    lam, wm, wc = merwe_weights(n, alpha, beta, kappa)
    np.testing.assert_allclose(wm, ref.Wm, rtol=1e-12)
    np.testing.assert_allclose(wc, ref.Wc, rtol=1e-12)
    a = rng.normal(size=(n, n))
    p = a @ a.T + n * np.eye(n)
    x = rng.normal(size=n)
    out = np.empty((n, 2 * n + 1))
    sigma_points(x, p, n + lam, out)
    np.testing.assert_allclose(out.T, ref.sigma_points(x, p), rtol=1e-11, atol=1e-12)


def _additive_fx(x: np.ndarray, dt: float) -> np.ndarray:
    """A nonlinear, additive (no quaternion) model over columns or one vector."""
    y = np.array(x, dtype=float, copy=True)
    y[0:3] = x[0:3] + dt * x[6:9] + 0.1 * dt * np.sin(x[3:6])
    y[3:6] = x[3:6] + dt * x[9:12] * np.cos(x[0:3])
    y[6:9] = x[6:9] + dt * (np.tanh(x[12:15]) - 0.5 * x[6:9] * np.abs(x[6:9]))
    y[9:12] = x[9:12] + dt * (x[12:15] - x[9:12] ** 3)
    return y


def test_additive_ukf_agrees_with_filterpy(rng: np.random.Generator) -> None:
    """Predict (vectorized sigma points + weighted mean/cov + Q) and the Joseph-form linear
    update agree with filterpy's UKF on an additive model over many steps."""
    n, dt = N_ERR, 0.01
    alpha, beta, kappa = 0.5, 2.0, 0.0
    lam, wm, wc = merwe_weights(n, alpha, beta, kappa)
    q = np.diag(rng.uniform(1e-4, 1e-2, n))
    r = np.diag(rng.uniform(1e-3, 1e-2, 6))
    fp = UnscentedKalmanFilter(n, 6, dt, hx=lambda s: s[:6], fx=_additive_fx,
                               points=MerweScaledSigmaPoints(n, alpha, beta, kappa))
    x0 = rng.normal(size=n) * 0.3
    p0 = np.diag(rng.uniform(0.01, 0.1, n))
    fp.x, fp.P, fp.Q, fp.R = x0.copy(), p0.copy(), q, r
    x, p = x0.copy(), p0.copy()
    sig = np.empty((n, 2 * n + 1))
    truth = x0.copy()
    for _ in range(30):
        truth = _additive_fx(truth, dt)
        z = truth[:6] + rng.normal(size=6) * 0.05
        fp.predict()
        sigma_points(x, p, n + lam, sig)
        x, p = weighted_mean_cov(_additive_fx(sig, dt), wm, wc, q)
        np.testing.assert_allclose(x, fp.x, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(p, fp.P, rtol=1e-9, atol=1e-13)
        # filterpy's update reuses the predicted points (no Q); regenerate them from P-
        fp.sigmas_f = fp.points_fn.sigma_points(fp.x, fp.P)
        fp.update(z)
        x, p, nis = joseph_update(x, p, z - x[:6], r)
        np.testing.assert_allclose(x, fp.x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(p, fp.P, rtol=1e-8, atol=1e-13)
        assert nis == pytest.approx(float(fp.y @ fp.SI @ fp.y), rel=1e-9)


def _random_state_ukf(rng: np.random.Generator, cfg: UkfConfig = CFG) -> Ukf:
    f = Ukf(cfg, ROBOT)
    a = rng.normal(size=(N_ERR, N_ERR)) * 0.02
    p = a @ a.T + np.diag(cfg.p0_diag())
    f.set_state(0.0, np.array([0.1, -0.2, 0.3]), quat_normalize(rng.normal(size=4)),
                np.array([0.5, -0.3, 0.2]), np.array([12.0, -20.0, 3.0]),
                np.array([2e-6, -1e-6, 3e-7]), p)
    return f


def test_quaternion_ukf_agrees_with_filterpy_in_the_mrp_chart(rng: np.random.Generator) -> None:
    """The full filter equals filterpy's UKF run on the 15-dim error state whose fx is:
    sigma point -> quaternion w.r.t. the prior mean -> dynamics -> MRP w.r.t. the propagated
    central point; and the update equals filterpy's in the chart of the prediction."""
    dt = 0.001
    u = np.array([1.3 * ROBOT.weight, 3e-5, -2e-5])
    f = _random_state_ukf(rng, CFG_NF)
    prop = SigmaPropagator(ROBOT, 2)

    def make_fx(x_prior: np.ndarray, q_prior: np.ndarray) -> Callable[..., np.ndarray]:
        def fx(x: np.ndarray, dt_: float) -> np.ndarray:
            prop.run(np.stack((x_prior, x), axis=1), q_prior, u, dt_)
            return prop.out[:, 1].copy()
        return fx

    fp = UnscentedKalmanFilter(N_ERR, 6, dt, hx=lambda s: s[:6], fx=lambda x, dt: x,
                               points=MerweScaledSigmaPoints(N_ERR, CFG.alpha, CFG.beta,
                                                             CFG.kappa))
    fp.Q = np.diag(CFG.q_density() * dt)
    fp.R = CFG.r_matrix()
    fp.x, fp.P = f.x.copy(), f.P.copy()
    for k in range(5):
        q_prior = f.q.copy()
        x_prior = fp.x.copy()
        # central point propagated alone gives the chart's reference quaternion
        prop1 = SigmaPropagator(ROBOT, 1)
        q0 = prop1.run(x_prior[:, None], q_prior, u, dt)
        fp.predict(fx=make_fx(x_prior, q_prior))
        f.predict(dt, u)
        assert_cov_close(f.P, fp.P, 1e-10)
        np.testing.assert_allclose(np.delete(f.x, EE), np.delete(fp.x, EE), rtol=1e-10,
                                   atol=1e-14)
        assert angle_between(f.q, apply_mrp(q0, fp.x[EE])) < 1e-11
        # measurement near the prediction; the chart moves to the predicted quaternion
        p_m = f.x[:3] + rng.normal(size=3) * 2e-4
        q_m = quat_mul(f.q, quat_exp(rng.normal(size=3) * 5e-3))
        fp.x[EE] = 0.0
        fp.sigmas_f = fp.points_fn.sigma_points(fp.x, fp.P)
        fp.update(np.concatenate((p_m, mrp_error(q_m, f.q))))
        q_pred = f.q.copy()
        res = f.update(p_m, q_m)
        assert res.accepted, k
        assert_cov_close(f.P, fp.P, 1e-10)
        np.testing.assert_allclose(np.delete(f.x, EE), np.delete(fp.x, EE), rtol=1e-9,
                                   atol=1e-14)
        assert angle_between(f.q, apply_mrp(q_pred, fp.x[EE])) < 1e-11
        fp.x[EE] = 0.0


# ----------------------------------------------------------------------------- integrator
@pytest.mark.parametrize("omega", [(35.0, 0.0, 0.0), (20.0, 20.0, 5.0), (0.0, 0.0, 0.0)])
def test_sigma_integrator_against_fine_rk4(omega: tuple[float, float, float]) -> None:
    """One 1 ms step of the sigma-point integrator against RK4 at 10 us, in a 2000 deg/s flip
    at 1.6 m g with near-full torque: the bounds quoted in the module docstring."""
    dt = 1e-3
    x = np.zeros(13)
    x[3:6] = [1.0, 0.5, -0.2]
    x[6:10] = quat_normalize(np.array([math.cos(1.0), math.sin(1.0), 0.2, -0.1]))
    x[10:13] = omega
    u = np.array([1.6 * ROBOT.weight, 8e-5, -5e-5])
    te = np.array([2e-6, -1e-6, 1e-7])
    xt = x.copy()
    for _ in range(100):
        xt = rk4_step(xt, u, dt / 100, ROBOT, tau_ext=te)
    sig = np.concatenate((x[0:3], np.zeros(3), x[3:6], x[10:13], te))[:, None]
    prop = SigmaPropagator(ROBOT, 1)
    q1 = prop.run(sig, x[6:10], u, dt)
    out = prop.out[:, 0]
    assert np.max(np.abs(out[0:3] - xt[0:3])) < 1e-7
    assert np.max(np.abs(out[6:9] - xt[3:6])) < 5e-6
    assert angle_between(q1, xt[6:10]) < 1e-5
    assert np.max(np.abs(out[9:12] - xt[10:13])) < 2e-4
    assert np.allclose(out[EE], 0.0, atol=1e-15)   # the central point is the new reference


def test_ground_support_holds_a_resting_robot() -> None:
    f = Ukf(CFG, ROBOT)
    f.set_state(0.0, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3),
                np.zeros(3))
    for _ in range(100):
        f.predict(1e-3, np.zeros(3))
    assert abs(f.x[2]) < 1e-12 and abs(f.x[8]) < 1e-12
    f2 = Ukf(dataclasses.replace(CFG, ground_contact=False), ROBOT)
    f2.set_state(0.0, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3),
                 np.zeros(3))
    for _ in range(100):
        f2.predict(1e-3, np.zeros(3))
    c = ROBOT.drag_translational / ROBOT.mass    # free fall with linear drag
    assert f2.x[8] == pytest.approx(-ROBOT.gravity / c * (1.0 - math.exp(-0.1 * c)), rel=1e-3)


# ----------------------------------------------------------------------------- simulation
@dataclass
class SimLog:
    t: list[float] = field(default_factory=list)
    truth: list[np.ndarray] = field(default_factory=list)
    est: list[np.ndarray] = field(default_factory=list)
    est_q: list[np.ndarray] = field(default_factory=list)
    tau: list[np.ndarray] = field(default_factory=list)
    p_diag: list[np.ndarray] = field(default_factory=list)
    healthy: list[bool] = field(default_factory=list)
    reasons: list[str | None] = field(default_factory=list)
    lagged_p: list[np.ndarray] = field(default_factory=list)

    def arr(self, name: str) -> np.ndarray:
        return np.asarray(getattr(self, name))


def hover_controller(ref: Callable[[float], np.ndarray], robot: RobotParams
                     ) -> Callable[[np.ndarray, float], np.ndarray]:
    """A truth-state controller: position PD with feedforward -> desired body z -> attitude
    PD. The reference's velocity and acceleration come from central differences."""

    def ctrl(x: np.ndarray, t: float) -> np.ndarray:
        p, v, q, w = x[0:3], x[3:6], x[6:10], x[10:13]
        h = 1e-3
        r0, rp, rm = ref(t), ref(t + h), ref(t - h)
        v_ref = (rp - rm) / (2 * h)
        a_ref = (rp - 2 * r0 + rm) / (h * h)
        a_des = a_ref + 25.0 * (r0 - p) + 10.0 * (v_ref - v) + np.array([0, 0, robot.gravity])
        z_des = a_des / np.linalg.norm(a_des)
        axis = np.cross([0.0, 0.0, 1.0], z_des)
        s = np.linalg.norm(axis)
        ang = math.atan2(s, z_des[2])
        q_des = quat_exp(axis / s * ang) if s > 1e-12 else np.array([1.0, 0, 0, 0])
        err = 4.0 * mrp_error(q_des, q)       # rotation from q to q_des, body frame
        tau = np.asarray(robot.inertia) * (900.0 * err - 60.0 * w)
        r33 = 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2)
        thrust = robot.mass * float(np.linalg.norm(a_des)) * max(r33, 0.3)
        return np.array([thrust, tau[0], tau[1]])

    return ctrl


def simulate(cfg: UkfConfig, rng: np.random.Generator, duration: float, *,
             x0: np.ndarray, controller: Callable[[np.ndarray, float], np.ndarray],
             tau_ext: np.ndarray | None = None, f_ext: np.ndarray | None = None,
             gap: tuple[float, float] | None = None,
             outlier_at: float | None = None, outlier: np.ndarray | None = None,
             rate_hz: float = 400.0, latency: float = 0.003, sigma_p: float = 2e-4,
             sigma_att_deg: float = 0.3, init_truth: bool = False,
             filt: Ukf | None = None) -> tuple[Ukf, SimLog]:
    """Truth by RK4 at 0.25 ms; the filter ticks at 1 kHz; poses at ~rate_hz with +-20%
    jitter, Gaussian noise, `latency` +- 0.2 ms; the controller acts on the truth."""
    sub = 4
    dt_tick = 1e-3
    f = filt if filt is not None else Ukf(cfg, ROBOT)
    te = np.zeros(3) if tau_ext is None else np.asarray(tau_ext, dtype=float)
    x = x0.copy()
    if init_truth:
        f.set_state(0.0, x[0:3], x[6:10], x[3:6], x[10:13], np.zeros(3))
    next_meas = 0.0
    pending: list[tuple[float, np.ndarray, np.ndarray]] = []
    log = SimLog()
    n_ticks = round(duration / dt_tick)
    u = np.zeros(3)
    for k in range(n_ticks):
        now = k * dt_tick
        # deliver poses that have arrived by now
        while pending and pending[0][0] <= now:
            t_arr, pm, qm = pending.pop(0)
            log.reasons.append(f.add_measurement(pm, qm, t_arr))
        est = f.estimate(now)
        log.t.append(now)
        log.truth.append(x.copy())
        log.est.append(est.x)
        log.est_q.append(est.q)
        log.tau.append(est.tau_ext)
        log.p_diag.append(est.P_diag)
        log.healthy.append(est.healthy)
        log.lagged_p.append(f.x[0:3].copy())
        u = controller(x, now)
        f.step(u, now)
        # truth over [now, now + 1 ms], poses sampled on the substep grid
        for j in range(sub):
            ts = now + j * dt_tick / sub
            if ts >= next_meas - 1e-12:
                in_gap = gap is not None and gap[0] <= ts < gap[1]
                if not in_gap:
                    pm = x[0:3] + rng.normal(size=3) * sigma_p
                    if outlier_at is not None and outlier is not None and ts >= outlier_at:
                        pm = pm + outlier
                        outlier_at = None
                    dth = rng.normal(size=3) * math.radians(sigma_att_deg)
                    qm = quat_mul(x[6:10], quat_exp(dth))
                    t_arr = ts + latency + rng.uniform(-2e-4, 2e-4)
                    pending.append((t_arr, pm, qm))
                    pending.sort(key=lambda m: m[0])
                next_meas = ts + rng.uniform(0.8, 1.2) / rate_hz
            x = rk4_step(x, u, dt_tick / sub, ROBOT, tau_ext=te, f_ext=f_ext)
    return f, log


def circle(t: float) -> np.ndarray:
    """10 cm radius at 1 Hz (63 cm/s, 4 m/s^2) with a slow altitude wave."""
    w = 2.0 * math.pi * 1.0
    return np.array([0.1 * math.sin(w * t), 0.1 * (1.0 - math.cos(w * t)),
                     0.1 + 0.02 * math.sin(0.5 * w * t)])


def hover_x0(z: float = 0.1) -> np.ndarray:
    x = np.zeros(13)
    x[2] = z
    x[6] = 1.0
    return x


def rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(a * a, axis=-1))))


def test_tracks_a_moving_robot_with_jittered_late_poses(rng: np.random.Generator) -> None:
    """Circle at 1 Hz (63 cm/s, 4 m/s^2), 400 Hz jittered poses, 0.2 mm / 0.3 deg noise,
    3 ms latency: velocity and rate errors of the estimate handed to the controller."""
    f, log = simulate(CFG, rng, 2.5, x0=hover_x0(), controller=hover_controller(circle, ROBOT))
    t = log.arr("t")
    sel = t > 0.5
    truth, est = log.arr("truth")[sel], log.arr("est")[sel]
    e_p = rms(est[:, 0:3] - truth[:, 0:3])
    e_v = rms(est[:, 3:6] - truth[:, 3:6])
    e_w = rms(est[:, 10:13] - truth[:, 10:13])
    e_q = max(angle_between(a, b) for a, b in zip(est[:, 6:10], truth[:, 6:10], strict=True))
    speed = rms(truth[:, 3:6])
    rate = rms(truth[:, 10:13])
    print(f"\nrms errors: p {e_p * 1e3:.3f} mm, v {e_v * 100:.2f} cm/s (speed {speed:.2f} m/s),"
          f" omega {e_w:.3f} rad/s (rate {rate:.2f} rad/s), max att {math.degrees(e_q):.2f}"
          f" deg; counters {f.counters}")
    assert speed > 0.5 and rate > 0.5          # the trajectory does excite the filter
    assert e_p < 3e-4
    assert e_v < 0.02
    assert e_w < 0.5
    assert math.degrees(e_q) < 1.0
    assert all(log.healthy[600:])
    assert f.counters["gated"] <= 2 and f.counters["accepted"] > 900
    assert f.counters["stale"] == 0 and f.counters["reinit_gated"] == 0


def test_constant_external_torque_is_estimated(rng: np.random.Generator) -> None:
    tau = np.array([3e-6, -2e-6, 0.0])      # ~2.5% and 1.7% of the hover torque authority
    _, log = simulate(CFG, rng, 1.3, x0=hover_x0(),
                      controller=hover_controller(lambda t: np.array([0, 0, 0.1]), ROBOT),
                      tau_ext=tau, init_truth=True)
    t = log.arr("t")
    est = log.arr("tau")[t >= 1.0]
    print(f"\ntau_ext estimate after 1 s: {est.mean(axis=0)} (truth {tau})")
    for i in range(2):
        assert np.all(np.abs(est[:, i] - tau[i]) < 0.2 * abs(tau[i])), i
    assert np.all(np.abs(est[:, 2]) < 0.2 * 3e-6)


def test_gap_of_200ms_coasts_and_recovers(rng: np.random.Generator) -> None:
    f, log = simulate(CFG, rng, 1.6, x0=hover_x0(), controller=hover_controller(circle, ROBOT),
                      gap=(0.8, 1.0))
    t = log.arr("t")
    pd = log.arr("p_diag")
    in_gap = (t > 0.81) & (t < 1.0)
    pos_var = pd[in_gap, 0]
    assert np.all(np.diff(pos_var) > 0)                # covariance grows while coasting
    assert pos_var[-1] > 20 * pos_var[0]
    assert all(np.asarray(log.healthy)[in_gap])       # 200 ms < max_coast_s
    truth, est = log.arr("truth"), log.arr("est")
    err = np.linalg.norm(est[:, 0:3] - truth[:, 0:3], axis=1)
    print(f"\nposition error at the end of the gap {err[t < 1.0][-1] * 1e3:.2f} mm")
    after = t > 1.05
    assert np.max(err[after]) < 1e-3
    assert np.max(np.linalg.norm(est[after, 3:6] - truth[after, 3:6], axis=1)) < 0.1
    assert f.counters["gated"] == 0 and f.counters["coast_lost"] == 0
    assert f.counters["reinit_lost"] == 0


def test_long_gap_loses_and_reinitializes(rng: np.random.Generator) -> None:
    f, log = simulate(CFG, rng, 1.4, x0=hover_x0(),
                      controller=hover_controller(lambda t: np.array([0, 0, 0.1]), ROBOT),
                      gap=(0.5, 0.5 + CFG.max_coast_s + 0.1))
    t = log.arr("t")
    healthy = np.asarray(log.healthy)
    assert not np.any(healthy[(t > 0.5 + CFG.max_coast_s + 0.01) & (t < 0.9)])
    assert f.counters["coast_lost"] == 1 and f.counters["reinit_lost"] == 1
    assert healthy[-1]
    err = np.linalg.norm(log.arr("est")[-1, 0:3] - log.arr("truth")[-1, 0:3])
    assert err < 1e-3


def test_innovation_gate_rejects_a_5cm_outlier(rng: np.random.Generator) -> None:
    f, log = simulate(CFG, rng, 0.8, x0=hover_x0(), controller=hover_controller(circle, ROBOT),
                      outlier_at=0.5, outlier=np.array([0.05, 0.0, 0.0]))
    assert f.counters["gated"] == 1
    assert f.last_reason == "gated"
    t = log.arr("t")
    err = np.linalg.norm(log.arr("est")[:, 0:3] - log.arr("truth")[:, 0:3], axis=1)
    assert np.max(err[t > 0.3]) < 1e-3                 # the outlier never reached the state


def test_persistent_jump_reinitializes_after_consecutive_gates() -> None:
    f = Ukf(CFG, ROBOT)
    q = np.array([1.0, 0, 0, 0])
    p = np.array([0.0, 0.0, 0.0])
    t = 0.0
    for k in range(400):
        now = k * 1e-3
        if k % 3 == 0:
            t = now
            pk = p if now < 0.2 else p + np.array([0.2, 0, 0])   # the body is re-assigned
            assert f.add_measurement(pk + 1e-5 * (k % 7), q, t) is None
        f.step(np.zeros(3), now)
    assert f.counters["reinit_gated"] == 1
    assert f.counters["gated"] == CFG.max_consecutive_gated
    est = f.estimate(0.4)
    assert est.p[0] == pytest.approx(0.2, abs=1e-3)


def spin_controller(rate: float) -> Callable[[np.ndarray, float], np.ndarray]:
    """[F, tau_x, tau_y] holding a body-x rate (rad/s) against drag, the other axes damped,
    thrust off as in a flip."""

    def spin(x: np.ndarray, t: float) -> np.ndarray:
        w = x[10:13]
        tau = np.asarray(ROBOT.inertia) * (20.0 * (np.array([rate, 0.0, 0.0]) - w))
        tau += ROBOT.drag_rotational * w * np.abs(w)
        return np.array([0.0, tau[0], tau[1]])

    return spin


def test_fast_flip_is_tracked_through_180_degrees(rng: np.random.Generator) -> None:
    """2000 deg/s about body x (several full turns): no blow-up near 180 deg."""
    rate = math.radians(2000.0)
    x0 = hover_x0(1.5)                # falls ~1.2 m with the thrust off: stays above ground
    x0[10] = rate
    spin = spin_controller(rate)

    f, log = simulate(CFG, rng, 0.5, x0=x0, controller=spin, init_truth=True)
    truth, est_q = log.arr("truth"), log.arr("est_q")
    turns = (truth[-1, 10] * 0.5) / (2 * math.pi)
    assert turns > 2.5
    t = log.arr("t")
    sel = t > 0.05
    att = np.array([angle_between(a, b) for a, b in zip(est_q[sel], truth[sel, 6:10],
                                                        strict=True)])
    e_w = np.abs(log.arr("est")[sel, 10:13] - truth[sel, 10:13])
    # the attitude passes 180 deg several times
    tilt = np.array([2 * math.acos(min(1.0, abs(q[0]))) for q in truth[:, 6:10]])
    assert np.max(tilt) > math.radians(179.0)
    print(f"\nflip: max attitude error {math.degrees(att.max()):.2f} deg, max rate error "
          f"{e_w.max():.2f} rad/s")
    assert math.degrees(np.max(att)) < 1.5
    assert np.max(e_w) < 2.0
    assert f.counters["gated"] <= 1 and f.counters["reinit_gated"] == 0
    assert f.counters["diverged"] == 0 and all(log.healthy[30:])
    assert np.all(np.isfinite(log.arr("p_diag")))


# ----------------------------------------------------------------------------- API behaviour
def _started() -> Ukf:
    f = Ukf(CFG, ROBOT)
    f.step(np.zeros(3), 0.0)
    assert f.add_measurement(np.zeros(3), np.array([1.0, 0, 0, 0]), 0.0005) is None
    f.step(np.zeros(3), 0.004)
    assert f.initialized
    return f


def test_rejections_are_reasoned_and_counted() -> None:
    f = _started()                        # last tick at 0.004, filter time 0.001
    q = np.array([1.0, 0, 0, 0])
    assert f.add_measurement(np.array([1e-4, 0, 0]), q, 0.0042) is None
    assert f.add_measurement(np.array([2e-4, 0, 0]), q, 0.0042) == "duplicate"  # same stamp
    assert f.add_measurement(np.array([1e-4, 0, 0]), q, 0.0045) is None   # same pose, new time
    assert f.add_measurement(np.array([3e-4, 0, 0]), q, 0.0041) == "out_of_order"
    f.step(np.array([np.nan, 0.0, 0.0]), 0.005)        # a broken command holds the last one
    f.step(np.zeros(2), 0.006)
    assert f.initialized and np.all(np.isfinite(f.x))
    assert f.add_measurement(np.array([np.nan, 0, 0]), q, 0.005) == "invalid"
    assert f.add_measurement(np.zeros(3), np.array([1.0, 0.1, 0, 0]), 0.005) == "invalid"
    assert f.add_measurement(np.zeros(2), q, 0.005) == "invalid"
    assert f.add_measurement(np.zeros(3), q, math.inf) == "invalid"
    assert f.add_measurement(np.array([50.0, 0, 0]), q, 0.005) == "implausible"
    assert f.add_measurement(np.zeros(3), q, 0.004 + 0.5) == "future"
    assert f.counters["duplicate"] == 1 and f.counters["invalid"] == 4
    assert f.counters["out_of_order"] == 1 and f.counters["implausible"] == 1
    assert f.counters["future"] == 1 and f.counters["queued"] == 3
    assert f.last_reason == "future"


def test_stale_measurement_is_rejected() -> None:
    """A pose handed over after the filter has passed its stamp is stale: at once when the
    filter is already there, or at the tick when a re-initialization moved it."""
    f = _started()
    f.step(np.zeros(3), 0.010)            # filter time 0.007
    q = np.array([1.0, 0, 0, 0])
    assert f.add_measurement(np.array([1e-4, 0, 0]), q, 0.0102) is None
    assert f.add_measurement(np.array([2e-4, 0, 0]), q, 0.0099) == "out_of_order"
    f2 = _started()
    f2.step(np.zeros(3), 0.010)
    assert f2.add_measurement(np.array([1e-4, 0, 0]), q, 0.0095) == "stale"
    assert f2.counters["stale"] == 1


def test_read_horizon_keeps_poses_read_after_the_tick() -> None:
    """A pose that arrived before the tick but was read after it (the shell reads the socket
    before the tick) is stale when the filter ran to the tick time, and applied when the
    filter stopped at the read horizon."""
    q = np.array([1.0, 0, 0, 0])
    for read_until, outcome in ((None, "stale"), (0.0097, None)):
        f = _started()
        f.step(np.zeros(3), 0.010, read_until)   # the socket was found empty at 9.7 ms
        assert f.t == pytest.approx((0.010 if read_until is None else read_until) - 0.003)
        # arrived at 9.8 ms, after the read and before the tick, handed over after it
        assert f.add_measurement(np.array([1e-4, 0, 0]), q, 0.0098) == outcome
        if outcome is None:
            f.step(np.zeros(3), 0.011, 0.0108)
            assert f.counters["accepted"] >= 2 and f.counters["stale"] == 0
            assert f.t == pytest.approx(0.0098 - 0.003)   # stopped at the pose's stamp
    f = _started()
    f.step(np.zeros(3), 0.010, 0.012)        # a horizon past the tick time changes nothing
    assert f.t == pytest.approx(0.007)


def test_queue_is_bounded() -> None:
    f = _started()
    q = np.array([1.0, 0, 0, 0])
    reasons = [f.add_measurement(np.array([1e-5 * k, 0, 0]), q, 0.0041 + 1e-5 * k)
               for k in range(CFG.max_queue + 3)]
    assert reasons.count(None) == CFG.max_queue
    assert reasons[-1] == "queue_full"


def test_uninitialized_estimate_is_unhealthy_and_first_pose_initializes() -> None:
    f = Ukf(CFG, ROBOT)
    est = f.estimate(0.0)
    assert not est.healthy and math.isinf(est.age_s)
    f.step(np.zeros(3), 0.0)
    q = quat_exp(np.array([0.0, 0.0, 1.0]))
    assert f.add_measurement(np.array([0.1, 0.2, 0.0]), q, 0.0012) is None   # stamp -0.0018
    f.step(np.zeros(3), 0.001)           # filter target -0.002: not due yet
    assert not f.initialized
    f.step(np.zeros(3), 0.002)           # target -0.001: due
    assert f.initialized and f.counters["init"] == 1
    est = f.estimate(0.002)
    np.testing.assert_allclose(est.p, [0.1, 0.2, 0.0], atol=1e-9)
    assert angle_between(est.q, q) < 1e-9
    assert not est.healthy                   # still warming up
    assert est.age_s == pytest.approx(0.002 - (0.0012 - CFG.latency_s))
    f.reset()
    assert not f.initialized and not f.estimate(0.003).healthy


def test_an_estimate_far_ahead_is_unhealthy_and_bounded_in_work() -> None:
    """Asked for a time long after its last update (a stalled caller), the filter propagates at
    most max_coast_s (the work stays a few hundred mean steps) and reports unhealthy; within
    max_coast_s the answer is unchanged by the bound."""
    f = Ukf(CFG, ROBOT)
    for k in range(200):   # a robot at rest seen at 400 Hz
        if k % 5 in (0, 3):
            f.add_measurement(np.array([0.1, 0.2, 0.0]), quat_exp(np.zeros(3)), k * 1e-3)
        f.step(np.array([ROBOT.weight, 0.0, 0.0]), k * 1e-3)
    near = f.estimate(0.2)
    assert near.healthy
    calls = 0
    orig = f._mean_step

    def counted(*a: object) -> object:
        nonlocal calls
        calls += 1
        return orig(*a)   # type: ignore[arg-type]

    f._mean_step = counted  # type: ignore[method-assign]
    far = f.estimate(1e4)
    assert not far.healthy and far.age_s > 1e3
    assert calls <= math.ceil(CFG.max_coast_s / CFG.max_dt_s) + 1
    assert np.all(np.isfinite(far.p))
    np.testing.assert_array_equal(f.estimate(0.2).p, near.p)


def test_one_prediction_per_tick_and_the_filter_lags_by_the_latency() -> None:
    f = _started()
    calls = 0
    orig = f.predict

    def counting(dt: float, u: np.ndarray | Sequence[float]) -> None:
        nonlocal calls
        calls += 1
        orig(dt, u)

    f.predict = counting  # type: ignore[method-assign]
    q = np.array([1.0, 0, 0, 0])
    for k in range(5, 105):
        now = k * 1e-3
        if k % 2 == 0:
            assert f.add_measurement(np.array([1e-6 * k, 0, 0]), q, now - 3e-4) is None
        f.step(np.zeros(3), now)
        assert f.t <= now - CFG.latency_s + 1e-12
    assert calls == 100
    assert f.t > 0.104 - CFG.latency_s - 1.01e-3


def test_input_log_is_time_averaged() -> None:
    f = Ukf(CFG, ROBOT)
    f.step(np.array([1.0, 0.0, 0.0]), 0.000)
    f.step(np.array([3.0, 0.0, 0.0]), 0.001)
    f.step(np.array([5.0, 1.0, 0.0]), 0.002)
    np.testing.assert_allclose(f._avg_input(0.0005, 0.0015), [2.0, 0.0, 0.0])
    np.testing.assert_allclose(f._avg_input(0.0010, 0.0020), [3.0, 0.0, 0.0])
    np.testing.assert_allclose(f._avg_input(0.0015, 0.0035), [4.5, 0.75, 0.0])
    np.testing.assert_allclose(f._avg_input(-0.001, 0.001), [0.5, 0.0, 0.0])


def test_forward_prediction_compensates_the_latency(rng: np.random.Generator) -> None:
    """The estimate handed over at `now` is much closer to the truth at `now` than the lagged
    filter mean is (the robot moves ~1-2 mm in the 3-4 ms between them)."""
    _, log = simulate(CFG, rng, 1.2, x0=hover_x0(), controller=hover_controller(circle, ROBOT))
    t = log.arr("t")
    sel = t > 0.5
    truth = log.arr("truth")[sel, 0:3]
    err_now = rms(log.arr("est")[sel, 0:3] - truth)
    err_lagged = rms(log.arr("lagged_p")[sel] - truth)
    print(f"\nposition error: handed over {err_now * 1e3:.3f} mm, lagged mean "
          f"{err_lagged * 1e3:.3f} mm")
    assert err_lagged > 1e-3
    assert err_now < 0.25 * err_lagged


def test_config_loads_and_rejects_bad_values(tmp_path: Path) -> None:
    cfg = load_ukf_config()
    assert cfg.latency_s == pytest.approx(0.003) and cfg.nis_threshold > 12.59
    assert N_SIGMA == 31 and cfg.r_matrix().shape == (6, 6)
    from flight_server.estimator import DEFAULT_ESTIMATOR_TOML

    text = DEFAULT_ESTIMATOR_TOML.read_text()
    _refused(tmp_path, text.replace("latency_s = 0.003", "latency_s = -1.0"), "latency_s")
    _refused(tmp_path, text.replace("velocity = 0.02", "velocty = 0.02"), "velocty")


def _refused(tmp_path: Path, text: str, match: str) -> None:
    """The estimator config `text` is refused with an error naming `match`."""
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_ukf_config(bad)


# ----------------------------------------------------------------------------- fused step
class ReferencePropagator:
    """The sigma-point integrator written term by term (the implementation before the
    step was fused into whole-block operations), kept as the reference it must equal.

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
        qn = quat_mul1(a, b)
        s = 1.0 / math.sqrt(qn[0] * qn[0] + qn[1] * qn[1] + qn[2] * qn[2] + qn[3] * qn[3])
        return np.array([qn[0] * s, qn[1] * s, qn[2] * s, qn[3] * s])


class ReferenceUkf(Ukf):
    """The filter with its prediction and update composed from the public building blocks
    (sigma_points, the term-by-term propagator, weighted_mean_cov, joseph_update)."""

    def __init__(self, cfg: UkfConfig, robot: RobotParams) -> None:
        super().__init__(cfg, robot)
        self._ref_prop = ReferencePropagator(robot)
        self._ref_sig = np.empty((N_ERR, N_SIGMA))

    def predict(self, dt: float, u: np.ndarray) -> None:  # type: ignore[override]
        sig = sigma_points(self.x, self.P, self._scale, self._ref_sig)
        q_new = self._ref_prop.run(sig, self.q, np.asarray(u, dtype=float), dt,
                                   self._supported(u))
        mean, cov = weighted_mean_cov(self._ref_prop.out, self.wm, self.wc, self._qd * dt)
        self.q = apply_mrp(q_new, mean[EE])
        mean[EE] = 0.0
        self.x, self.P = mean, cov

    def _joseph(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        return joseph_update(self.x, self.P, y, self._r)


def _random_sigma(rng: np.random.Generator, n: int) -> np.ndarray:
    sig = np.zeros((N_ERR, n))
    sig[EP] = rng.normal(size=(3, 1)) * 0.1 + rng.normal(size=(3, n)) * 1e-3
    sig[EE] = rng.normal(size=(3, n)) * 0.05
    sig[EV] = rng.normal(size=(3, 1)) + rng.normal(size=(3, n)) * 0.5
    sig[EW] = rng.normal(size=(3, 1)) * 20.0 + rng.normal(size=(3, n)) * 10.0
    sig[ET] = rng.normal(size=(3, n)) * 5e-6
    sig[:, 0] = 0.5 * (sig[:, 0] + sig[:, -1])
    sig[EE, 0] = 0.0
    return sig


@pytest.mark.parametrize("n", [1, 2, N_SIGMA])
def test_fused_propagator_equals_the_term_by_term_integrator(rng: np.random.Generator,
                                                             n: int) -> None:
    """Random points (flip rates up to ~50 rad/s, 0..2 g thrust, dt up to 2 ms, on and off
    the ground): every block of the output equals the reference to round-off."""
    for trial in range(40):
        sig = _random_sigma(rng, n)
        q = quat_normalize(rng.normal(size=4))
        u = np.array([ROBOT.weight * rng.uniform(0.0, 2.0), rng.normal() * 5e-5,
                      rng.normal() * 5e-5])
        dt = float(rng.uniform(1e-5, 2e-3))
        supported = trial % 4 == 0
        ref, new = ReferencePropagator(ROBOT, n), SigmaPropagator(ROBOT, n)
        q_ref = ref.run(sig, q, u, dt, supported)
        q_new = new.run(sig, q, u, dt, supported)
        for block in (EP, EE, EV, EW, ET):
            scale = max(float(np.max(np.abs(ref.out[block]))), 1e-300)
            assert np.max(np.abs(new.out[block] - ref.out[block])) <= 1e-14 * scale
        assert np.max(np.abs(q_new - q_ref)) < 1e-15


def test_fast_update_equals_joseph_update(rng: np.random.Generator) -> None:
    f = _random_state_ukf(rng)
    for _ in range(5):
        y = np.concatenate((rng.normal(size=3) * 2e-4, rng.normal(size=3) * 1e-3))
        x1, p1, nis1 = f._joseph(y)
        x2, p2, nis2 = joseph_update(f.x, f.P, y, f._r)
        np.testing.assert_allclose(x1, x2, rtol=1e-12, atol=1e-18)
        assert_cov_close(p1, p2, 1e-12)
        assert nis1 == pytest.approx(nis2, rel=1e-11)
        assert np.array_equal(p1, p1.T)
        f.predict(1e-3, np.array([ROBOT.weight, 1e-5, 0.0]))


@pytest.mark.filterwarnings("ignore:invalid value encountered in cholesky_lo")
def test_prediction_failure_raises_linalg_error() -> None:
    f = Ukf(CFG, ROBOT)
    f.set_state(0.0, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3),
                np.zeros(3))
    f.P[0, 0] = -1.0
    with pytest.raises(np.linalg.LinAlgError):
        _cholesky(f.P)
    with pytest.raises(np.linalg.LinAlgError):
        f.predict(1e-3, np.zeros(3))
    low = _cholesky(CFG.p0_diag() * np.eye(N_ERR))
    np.testing.assert_allclose(low, np.diag(np.sqrt(CFG.p0_diag())), rtol=1e-15)


def test_flip_flight_equals_the_reference_filter() -> None:
    """The 2000 deg/s flip and a hover, flown through the filter and through the same filter
    built from the reference blocks: estimates equal within round-off growth."""
    rate = math.radians(2000.0)
    x0 = hover_x0(1.5)
    x0[10] = rate
    spin = spin_controller(rate)

    for x_start, ctrl, seconds in ((x0, spin, 0.4),
                                   (hover_x0(), hover_controller(circle, ROBOT), 0.4)):
        _, fast = simulate(CFG_NF, np.random.default_rng(7), seconds, x0=x_start,
                           controller=ctrl, init_truth=True)
        ref_f = ReferenceUkf(CFG_NF, ROBOT)
        _, ref = simulate(CFG_NF, np.random.default_rng(7), seconds, x0=x_start,
                          controller=ctrl, init_truth=True, filt=ref_f)
        a, b = fast.arr("est"), ref.arr("est")
        for sl in (slice(0, 3), slice(3, 6), slice(10, 13)):
            scale = float(np.max(np.abs(b[:, sl])))
            assert np.max(np.abs(a[:, sl] - b[:, sl])) < 1e-10 * scale
        assert max(angle_between(p, q) for p, q in zip(fast.arr("est_q"), ref.arr("est_q"),
                                                       strict=True)) < 1e-10
        np.testing.assert_allclose(fast.arr("p_diag"), ref.arr("p_diag"), rtol=1e-9)
        assert fast.reasons == ref.reasons


# ----------------------------------------------------------------------------- external force
def test_propagator_adds_the_external_acceleration_exactly(rng: np.random.Generator) -> None:
    """acc enters v' as beta dt acc and p' as dt/2 beta dt acc (the drag's implicit
    midpoint), on every point; acc = None is acc = 0; the attitude and rates do not see it."""
    n = 5
    sig = rng.normal(size=(N_ERR, n)) * 0.05
    q_ref = quat_normalize(rng.normal(size=4))
    u = np.array([1.2 * ROBOT.weight, 2e-5, -1e-5])
    dt = 1e-3
    acc = np.array([3.0, -2.0, 1.5])
    a, b, c = SigmaPropagator(ROBOT, n), SigmaPropagator(ROBOT, n), SigmaPropagator(ROBOT, n)
    qa = a.run(sig, q_ref, u, dt)
    qb = b.run(sig, q_ref, u, dt, acc=acc)
    qc = c.run(sig, q_ref, u, dt, acc=np.zeros(3))
    np.testing.assert_array_equal(a.out, c.out)
    h = 0.5 * dt * ROBOT.drag_translational / ROBOT.mass
    beta = 1.0 / (1.0 + h)
    dv = (b.out[EV] - a.out[EV]) - (beta * dt * acc)[:, None]
    dp = (b.out[EP] - a.out[EP]) - (0.5 * dt * beta * dt * acc)[:, None]
    assert np.max(np.abs(dv)) < 1e-15 and np.max(np.abs(dp)) < 1e-17
    for sl in (EE, EW, ET):
        np.testing.assert_array_equal(b.out[sl], a.out[sl])
    np.testing.assert_array_equal(qa, qb)
    np.testing.assert_array_equal(qa, qc)


def test_mean_step_matches_the_propagator_with_an_external_acceleration(
        rng: np.random.Generator) -> None:
    f = _random_state_ukf(rng)
    acc = [2.0, -1.0, 0.5]
    u = (1.1 * ROBOT.weight, 3e-5, -2e-5)
    dt = 1e-3
    xl = f.x.tolist()
    s = xl[0:3] + f.q.tolist() + xl[6:12]
    out = f._mean_step(s, xl[12:15], u, dt, False, acc)
    prop = SigmaPropagator(ROBOT, 1)
    q1 = prop.run(f.x[:, None], f.q, np.array(u), dt, acc=acc)
    np.testing.assert_allclose(out[0:3], prop.out[EP, 0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(out[7:10], prop.out[EV, 0], rtol=0, atol=1e-13)
    assert angle_between(np.array(out[3:7]), q1) < 1e-12


def _force_flight(cfg: UkfConfig, f_ext: np.ndarray, seconds: float) -> tuple[Ukf, SimLog]:
    """Hover under a steady external force (the truth controller's PD absorbs it)."""
    x0 = hover_x0()
    target = lambda t: x0[0:3]  # noqa: E731
    return simulate(cfg, np.random.default_rng(3), seconds, x0=x0,
                    controller=hover_controller(target, ROBOT), f_ext=f_ext, init_truth=True)


def test_a_steady_external_force_is_learnt_and_the_velocity_is_unbiased() -> None:
    """A 2 mN push (27 % of the weight, a 1.1 m/s wind's drag) in x and 0.5 mN down: with the
    force estimate the filter's f_ext converges to it within 1/force_gain-ish and its
    velocity carries no bias; without it (force_gain 0) the velocity lags by ~cm/s and f_ext
    stays zero."""
    f_true = np.array([2.0e-3, 0.0, -0.5e-3])
    cfg = dataclasses.replace(CFG, force_gain=6.0)
    filt, log = _force_flight(cfg, f_true, 3.0)
    est = filt.estimate(3.0)
    np.testing.assert_allclose(est.f_ext, f_true, atol=0.15e-3)
    truth, e = log.arr("truth"), log.arr("est")
    late = slice(2000, None)
    bias_with = np.abs(np.mean(e[late, 3:6] - truth[late, 3:6], axis=0))
    filt0, log0 = _force_flight(CFG_NF, f_true, 3.0)
    assert np.all(filt0.estimate(3.0).f_ext == 0.0)
    e0, t0 = log0.arr("est"), log0.arr("truth")
    bias_without = np.abs(np.mean(e0[late, 3:6] - t0[late, 3:6], axis=0))
    assert bias_without[0] > 5.0 * bias_with[0]
    assert bias_with[0] < 2e-3


def test_the_force_estimate_is_bounded_and_reset() -> None:
    cfg = dataclasses.replace(CFG, force_gain=6.0, max_accel_ext=1.0)
    filt, _ = _force_flight(cfg, np.array([4.0e-3, 0.0, 0.0]), 2.0)
    acc = np.linalg.norm(filt.estimate(2.0).f_ext) / ROBOT.mass
    assert acc == pytest.approx(1.0, rel=1e-9)
    filt.set_state(2.0, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3),
                   np.zeros(3))
    assert np.all(filt.estimate(2.0).f_ext == 0.0)


def test_external_force_config_keys(tmp_path: Path) -> None:
    from flight_server.estimator import DEFAULT_ESTIMATOR_TOML

    text = DEFAULT_ESTIMATOR_TOML.read_text()
    assert "gain_per_s = 6.0" in text
    _refused(tmp_path, text.replace("gain_per_s = 6.0", "gain_per_s = -1.0"), "gain_per_s")
    _refused(tmp_path, text.replace("gain_per_s = 6.0", "gain_per_s = 6.0\nrate = 1"), "rate")
    # without the table the filter has no force estimate (older configs)
    start = text.index("\n[ukf.external_force]\n")
    bad = tmp_path / "estimator.toml"
    bad.write_text(text[:start])
    assert load_ukf_config(bad).force_gain == 0.0


def _hovering(cls: type[Ukf] = Ukf) -> Ukf:
    """A filter that has seen a robot hovering at rest 20 cm up at 400 Hz for 0.2 s, told
    the weight acts (last tick at 0.199 s)."""
    f = cls(CFG_NF, ROBOT)
    for k in range(200):
        if k % 5 in (0, 3):
            f.add_measurement(np.array([0.1, 0.2, 0.2]), quat_exp(np.zeros(3)), k * 1e-3)
        f.step(np.array([ROBOT.weight, 0.0, 0.0]), k * 1e-3)
    assert f.estimate(0.199).healthy
    return f


def test_estimate_ahead_carries_the_pending_wrenches() -> None:
    """The mean at now + ahead meets the wrenches sent and not yet acting from their times
    on: 20 % more thrust from 4 ms on adds 0.2 g x 6 ms of climb rate by 10 ms ahead, a roll
    torque tau / Ixx x 6 ms of rate; a wrench already in the log (at or before now) is not
    taken again, and the input log is left as it was."""
    f = _hovering()
    now, ahead = 0.199, 0.010
    log_before = list(f._inputs)
    w = ROBOT.weight
    tau = 2e-7   # N m
    pending = [(now - 0.001, np.array([3.0 * w, 0.0, 0.0])),    # acting already: ignored
               (now + 0.004, np.array([1.2 * w, tau, 0.0]))]
    plain = f.estimate(now + ahead)
    pred = f.estimate_ahead(now, ahead, pending)
    assert list(f._inputs) == log_before
    assert pred.t == pytest.approx(now + ahead) and pred.healthy
    dv = float(pred.v[2] - plain.v[2])
    assert dv == pytest.approx(0.2 * ROBOT.gravity * 0.006, rel=0.02)
    dw = float(pred.omega[0] - plain.omega[0])
    assert dw == pytest.approx(tau / float(ROBOT.inertia[0]) * 0.006, rel=0.02)
    np.testing.assert_array_equal(f.estimate_ahead(now, ahead, []).v, plain.v)


def test_estimate_ahead_compiled_matches_the_reference() -> None:
    from flight_server.estimator import CompiledUkf

    pending = [(0.203, np.array([1.1 * ROBOT.weight, 1e-7, -5e-8])),
               (0.206, np.array([0.9 * ROBOT.weight, -1e-7, 5e-8]))]
    ref = _hovering().estimate_ahead(0.199, 0.0135, pending)
    comp = _hovering(CompiledUkf).estimate_ahead(0.199, 0.0135, pending)
    for a, b in ((ref.p, comp.p), (ref.v, comp.v), (ref.q, comp.q), (ref.omega, comp.omega)):
        np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-12)
