"""Geometric controller in closed loop with robot_model.dynamics (RK4, 1 ms, true state),
the polytope projection, the rate divider and the configuration file."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from flight_server.control import (
    GeometricConfig,
    GeometricController,
    RateDivider,
    ReferenceTrack,
    hover_reference,
    load_controller_config,
    project_to_polytope,
)
from protocol import REPO, ConfigError, ReferenceArtifact
from robot_model import (
    RobotParams,
    body_deviation_angle,
    input_polytope,
    load_actuators,
    quat_conj,
    quat_exp,
    quat_log,
    quat_mul,
    quat_normalize,
    quat_to_rotmat,
    rk4_step,
)

ROBOT = RobotParams()
BANK, _ = load_actuators()
CFG = load_controller_config()
DT = 1e-3
HOVER_P = np.array([0.0, 0.0, 0.1])


@dataclass
class Est:
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    omega: np.ndarray


def est(x: np.ndarray) -> Est:
    return Est(x[0:3], x[3:6], x[6:10], x[10:13])


def controller() -> GeometricController:
    return GeometricController(CFG.geometric, ROBOT, BANK.f_max)


def state(p=HOVER_P, v=(0, 0, 0), q=(1, 0, 0, 0), w=(0, 0, 0)) -> np.ndarray:
    return np.concatenate((p, v, q, w)).astype(float)


def fly(ctl: GeometricController, x: np.ndarray, ref: ReferenceTrack, seconds: float,
        tau_ext: np.ndarray | None = None, delay_ticks: int = 0,
        ground: bool = False) -> np.ndarray:
    """Closed loop; returns the states (N + 1, 13). With `ground`, z = 0 is a floor that
    stops the robot (inelastic, no sliding), enough for references that rest on it."""
    xs = [x]
    pipe: deque[np.ndarray] = deque([np.array([ROBOT.weight, 0, 0])] * delay_ticks)
    for k in range(round(seconds / DT)):
        xr, ur, _ = ref.sample(k * DT)
        pipe.append(ctl.track(est(x), xr, ur, DT))
        x = rk4_step(x, pipe.popleft(), DT, ROBOT, tau_ext=tau_ext)
        if ground and x[2] < 0.0:
            x[2] = 0.0
            x[3:6] = 0.0
        xs.append(x)
    return np.array(xs)


def hover_track(seconds: float = 10.0) -> ReferenceTrack:
    return ReferenceTrack(hover_reference(HOVER_P, seconds, ROBOT), ROBOT)


def test_hover_equilibrium_is_exact() -> None:
    xs = fly(controller(), state(), hover_track(), 1.0)
    assert np.max(np.abs(xs[:, 0:3] - HOVER_P)) < 1e-9


def test_hover_holds_within_a_millimetre_after_a_perturbation() -> None:
    x0 = state(p=HOVER_P + np.array([0.002, -0.002, 0.001]), v=(0.05, 0.0, -0.03),
               q=quat_exp(np.array([0.05, -0.05, 0.3])), w=(1.0, -1.0, 2.0))
    xs = fly(controller(), x0, hover_track(), 3.0)
    err = np.linalg.norm(xs[:, 0:3] - HOVER_P, axis=1)
    assert np.max(err[1500:]) < 1e-3
    assert err[-1] < 2e-4


def test_integral_rejects_a_constant_torque_disturbance() -> None:
    # 5% of the torque authority at hover, not compensated by the allocation here
    tau = np.array([0.05 * 4 * ROBOT.arm_x * ROBOT.weight / 4, 0.0, 0.0])
    xs = fly(controller(), state(), hover_track(), 6.0, tau_ext=tau)
    err = np.linalg.norm(xs[:, 0:3] - HOVER_P, axis=1)
    assert np.max(err) > 2e-3  # it does push the robot away ...
    assert np.max(err[5000:]) < 1e-3  # ... and the integral brings it back


def test_hover_tolerates_actuation_delay() -> None:
    x0 = state(p=HOVER_P + np.array([0.01, 0.0, 0.0]))
    xs = fly(controller(), x0, hover_track(), 3.0, delay_ticks=8)
    err = np.linalg.norm(xs[:, 0:3] - HOVER_P, axis=1)
    assert np.max(err[2000:]) < 1e-3 and np.max(np.abs(xs[:, 10:12])) < 5.0


@pytest.mark.parametrize("axis", [0, 2])
def test_step_response(axis: int) -> None:
    step = 0.05
    target = HOVER_P.copy()
    target[axis] += step
    ref = ReferenceTrack(hover_reference(target, 3.0, ROBOT), ROBOT)
    xs = fly(controller(), state(), ref, 3.0)
    y = xs[:, axis] - HOVER_P[axis]
    overshoot = (np.max(y) - step) / step
    assert overshoot < 0.1
    t_settle = DT * np.max(np.flatnonzero(np.abs(y - step) > 0.05 * step))
    assert t_settle < 1.0
    t_rise = DT * np.argmax(y > 0.9 * step)
    assert 0.15 < t_rise < 0.5
    other = [i for i in range(3) if i != axis]
    assert np.max(np.abs(xs[:, other] - HOVER_P[other])) < 0.1 * step


def saccade_reference(dist: float = 0.3, T: float = 0.47, pre: float = 0.3,
                      post: float = 0.7) -> ReferenceArtifact:
    """A flat-output saccade along x (septic step, peak 1.4 m/s), with body rates and
    torques from differential flatness (finite differences of the attitude)."""
    dt = 1e-3
    t = np.arange(round((pre + T + post) / dt) + 1) * dt
    tau = np.clip((t - pre) / T, 0, 1)
    s = 35 * tau**4 - 84 * tau**5 + 70 * tau**6 - 20 * tau**7
    ds = (140 * tau**3 - 420 * tau**4 + 420 * tau**5 - 140 * tau**6) / T
    dds = (420 * tau**2 - 1680 * tau**3 + 2100 * tau**4 - 840 * tau**5) / T**2
    n = t.size
    x = np.zeros((n, 13))
    x[:, 0], x[:, 2], x[:, 3] = dist * s, 0.1, dist * ds
    acc = np.zeros((n, 3))
    acc[:, 0] = dist * dds
    g = np.array([0.0, 0.0, ROBOT.gravity])
    f = ROBOT.mass * (acc + g) + ROBOT.drag_translational * x[:, 3:6]
    fn = np.linalg.norm(f, axis=1)
    b3 = f / fn[:, None]
    ax = np.cross([0.0, 0.0, 1.0], b3)
    sn = np.linalg.norm(ax, axis=1)
    rv = ax / np.maximum(sn, 1e-12)[:, None] * np.arctan2(sn, b3[:, 2])[:, None]
    q = quat_exp(rv)
    x[:, 6:10] = q
    w = quat_log(quat_mul(quat_conj(q[:-1]), q[1:])) / dt
    w = np.vstack((w[:1], 0.5 * (w[1:] + w[:-1]), w[-1:]))
    x[:, 10:13] = w
    al = np.gradient(w, dt, axis=0)
    ix, iy, iz = ROBOT.inertia
    c = ROBOT.drag_rotational
    u = np.zeros((n, 3))
    u[:, 0] = fn
    u[:, 1] = ix * al[:, 0] + (iz - iy) * w[:, 1] * w[:, 2] + c * w[:, 0] * np.abs(w[:, 0])
    u[:, 2] = iy * al[:, 1] + (ix - iz) * w[:, 2] * w[:, 0] + c * w[:, 1] * np.abs(w[:, 1])
    return ReferenceArtifact("saccade_test", dt, t, x, u, ((pre, pre + T + 0.3),))


@pytest.mark.parametrize("yaw", [0.0, 2.0])
def test_tracks_a_smooth_saccade_with_feedforward(yaw: float) -> None:
    art = saccade_reference()
    ref = ReferenceTrack(art, ROBOT)
    x0 = art.x[0].copy()
    x0[6:10] = quat_exp(np.array([0.0, 0.0, yaw]))  # yaw floats: the body need not match it
    xs = fly(controller(), x0, ref, art.duration)
    seg = (art.t >= art.segments[0][0]) & (art.t <= art.segments[0][1])
    e = xs[seg, 0:3] - art.x[seg, 0:3]
    assert np.max(np.abs(art.x[:, 3])) > 1.3  # the maneuver is fast
    rms_lat = math.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))
    rms_alt = math.sqrt(np.mean(e[:, 2] ** 2))
    assert rms_lat < 5e-4 and rms_alt < 5e-4


def _recover(x: np.ndarray, seconds: float = 0.6) -> tuple[np.ndarray, float | None]:
    ctl = controller()
    t_rec = None
    for k in range(round(seconds / DT)):
        u = ctl.recover(est(x), DT)
        x = rk4_step(x, u, DT, ROBOT)
        if t_rec is None and ctl.is_recovered(est(x)):
            t_rec = (k + 1) * DT
    return x, t_rec


def test_recovers_from_1000_dps_tumbles() -> None:
    rng = np.random.default_rng(7)
    for _ in range(6):
        q = quat_normalize(rng.normal(size=4))
        w = rng.normal(size=3)
        w *= math.radians(1000.0) / np.linalg.norm(w)
        x, t_rec = _recover(state(p=(0, 0, 0.5), q=q, w=w))
        assert t_rec is not None and t_rec < 0.4
        assert math.degrees(float(body_deviation_angle(x[6:10]))) < 2.0
        assert np.linalg.norm(x[10:12]) < 0.2
        assert x[2] > 0.35  # lost less than 15 cm of height


@pytest.mark.parametrize("w", [(0.0, 0.0, 0.0), (17.45, 0.0, 0.0), (0.0, 0.0, 17.45)])
def test_recovers_from_inverted(w: tuple[float, float, float]) -> None:
    x, t_rec = _recover(state(p=(0, 0, 0.5), q=(0, 1, 0, 0), w=w))
    assert t_rec is not None and t_rec < 0.4
    assert math.degrees(float(body_deviation_angle(x[6:10]))) < 2.0


def test_output_stays_in_the_polytope() -> None:
    rng = np.random.default_rng(3)
    ctl = controller()
    g, h = input_polytope(ROBOT.arm_x, ROBOT.arm_y, ctl.f_lim)
    xr, ur, _ = hover_track().sample(0.0)
    for _ in range(300):
        x = state(p=rng.normal(scale=0.3, size=3), v=rng.normal(size=3),
                  q=quat_normalize(rng.normal(size=4)), w=rng.normal(scale=20, size=3))
        for u in (ctl.recover(est(x), DT), ctl.track(est(x), xr, ur, DT)):
            assert np.all(g @ u <= h + 1e-15)
            assert u[0] >= 0.0


def test_projection_keeps_the_torque_direction() -> None:
    fm = BANK.f_max
    g, h = input_polytope(ROBOT.arm_x, ROBOT.arm_y, fm)
    inside = np.array([ROBOT.weight, 1e-5, -1e-5])
    u = inside.copy()
    assert not project_to_polytope(u, ROBOT.arm_x, ROBOT.arm_y, fm)
    np.testing.assert_array_equal(u, inside)
    big = np.array([0.0, 1e-3, 5e-4])  # far beyond any module
    u = big.copy()
    assert project_to_polytope(u, ROBOT.arm_x, ROBOT.arm_y, fm)
    assert np.all(g @ u <= h + 1e-15)
    assert u[1] / u[2] == pytest.approx(2.0)
    assert u[0] > 0.0  # the thrust was raised to produce the torque
    u = np.array([1.0, 2e-5, 0.0])  # too much thrust: thrust clipped, torque kept
    assert project_to_polytope(u, ROBOT.arm_x, ROBOT.arm_y, fm)
    assert u[1] == 2e-5 and np.all(g @ u <= h + 1e-15)


NO_ROT_DRAG = RobotParams(drag_rotational=0.0)


def test_yaw_does_not_change_the_world_torque() -> None:
    """The body's yaw floats; turning it about body z must give the same physical action
    (up to the per-axis quadratic drag of the model, which is not rotation invariant and is
    switched off here)."""
    rng = np.random.default_rng(4)
    art = saccade_reference()
    ref = ReferenceTrack(art, ROBOT)
    xr, ur, _ = ref.sample(0.45)
    checked = 0
    for _ in range(20):
        q = quat_exp(rng.normal(scale=0.4, size=3))
        w = rng.normal(scale=2, size=3)
        w[2] = 0.0  # gyroscopic terms depend on the yaw rate, keep it out
        x1 = state(p=xr[0:3] + rng.normal(scale=0.01, size=3), q=q, w=w)
        a = float(rng.uniform(-3, 3))
        rz = quat_exp(np.array([0.0, 0.0, a]))
        x2 = x1.copy()
        x2[6:10] = quat_mul(q, rz)
        x2[10:13] = quat_to_rotmat(rz).T @ w
        for mode in ("recover", "track"):
            c1, c2 = (GeometricController(CFG.geometric, NO_ROT_DRAG, BANK.f_max)
                      for _ in range(2))
            if mode == "recover":
                u1, u2 = c1.recover(est(x1), DT), c2.recover(est(x2), DT)
            else:
                u1, u2 = c1.track(est(x1), xr, ur, DT), c2.track(est(x2), xr, ur, DT)
            if c1.saturated or c2.saturated:
                continue  # the actuator polytope itself is not yaw-symmetric
            checked += 1
            assert u1[0] == pytest.approx(u2[0], rel=1e-9)
            t1 = quat_to_rotmat(x1[6:10]) @ np.array([u1[1], u1[2], 0.0])
            t2 = quat_to_rotmat(x2[6:10]) @ np.array([u2[1], u2[2], 0.0])
            np.testing.assert_allclose(t1, t2, atol=1e-14)
    assert checked >= 20


@pytest.mark.parametrize("rate", [1000, 500, 330, 200, 100, 50])
def test_rate_divider_exact_and_drift_free(rate: int) -> None:
    rd = RateDivider(rate)
    fired = [rd.tick() for _ in range(10_000)]
    assert fired[0]
    assert sum(fired) == rate * 10
    assert rd.updates == rate * 10 and rd.ticks == 10_000
    gaps = np.diff(np.flatnonzero(fired))
    assert set(gaps) <= {1000 // rate, -(-1000 // rate)}
    # every 1000-tick window has exactly `rate` updates (no drift, no bunching)
    assert all(sum(fired[k:k + 1000]) == rate for k in range(0, 9001, 250))
    rd.reset()
    assert rd.tick() and rd.updates == 1


def test_rate_divider_rejects_bad_rates() -> None:
    with pytest.raises(ConfigError):
        RateDivider(0)
    with pytest.raises(ConfigError):
        RateDivider(2000)
    with pytest.raises(ConfigError):
        RateDivider(330.0)  # type: ignore[arg-type]


def test_config_file_loads_and_rejects_bad_values(tmp_path: Path) -> None:
    cfg = load_controller_config()
    assert cfg.feedback_rate_hz == 1000 and cfg.torque_priority
    assert isinstance(cfg.geometric, GeometricConfig)
    text = (REPO / "configs" / "controller.toml").read_text()
    bad = tmp_path / "c.toml"
    bad.write_text(text.replace("k_rate = 70.0", "k_rate = -1.0"))
    with pytest.raises(ConfigError, match="k_rate"):
        load_controller_config(bad)
    bad.write_text(text.replace("[tube]", "[tube]\nexit_after = 1.0"))
    with pytest.raises(ConfigError, match="exit_after"):
        load_controller_config(bad)
    tube = cfg.tube
    assert tube.shallow_exit_after_s > tube.exit_after_s and tube.shallow_depth > 1.0
    assert tube.exit_due(tube.exit_after_s, tube.shallow_depth + 0.1)
    assert not tube.exit_due(tube.exit_after_s, tube.shallow_depth)
    bad.write_text(text.replace("shallow_depth = 2.0", "shallow_depth = 0.5"))
    with pytest.raises(ConfigError, match="shallow_depth"):
        load_controller_config(bad)
    bad.write_text(text.replace("ki_xy = 90.0", "ki_xy = 900.0"))
    with pytest.raises(ConfigError, match="unstable"):
        load_controller_config(bad)


def test_bandwidth_scale_scales_every_loop_and_keeps_its_shape(tmp_path: Path) -> None:
    """[geometric] bandwidth_scale s: rate gains by s, kp by s^2, ki by s^3, so every loop's
    poles move by s (a pole at -w of s^3 + kv s^2 + kp s + ki goes to -s w)."""
    g = load_controller_config().geometric
    text = (REPO / "configs" / "controller.toml").read_text()
    f = tmp_path / "c.toml"
    f.write_text(text.replace("[geometric]\n", "[geometric]\nbandwidth_scale = 0.6\n"))
    h = load_controller_config(f).geometric
    assert h.k_att == pytest.approx(0.6 * g.k_att) and h.k_rate == pytest.approx(0.6 * g.k_rate)
    assert h.kv_xy == pytest.approx(0.6 * g.kv_xy) and h.kp_z == pytest.approx(0.36 * g.kp_z)
    assert h.ki_xy == pytest.approx(0.216 * g.ki_xy)
    assert (h.i_max, h.a_fb_max, h.rate_fb_max, h.k_vz) == (g.i_max, g.a_fb_max,
                                                            g.rate_fb_max, g.k_vz)
    poles = np.sort_complex(np.roots([1.0, g.kv_xy, g.kp_xy, g.ki_xy]))
    assert np.allclose(np.sort_complex(np.roots([1.0, h.kv_xy, h.kp_xy, h.ki_xy])), 0.6 * poles)
    f.write_text(text.replace("[geometric]\n", "[geometric]\nbandwidth_scale = 0.1\n"))
    with pytest.raises(ConfigError, match="bandwidth_scale"):
        load_controller_config(f)


LIBRARY = sorted((REPO / "references").glob("*.npz"))


@pytest.mark.slow
@pytest.mark.parametrize("path", LIBRARY, ids=lambda p: p.stem)
def test_baseline_flies_the_shipped_references(path: Path) -> None:
    """The prior controller alone, true state: the library trajectories within 1 cm RMS
    over their maneuver segments, ending upright where they end."""
    from protocol import load_reference

    art = load_reference(path)
    ref = ReferenceTrack(art, ROBOT)
    xs = fly(controller(), art.x[0].copy(), ref, art.duration, ground=True)
    t = np.arange(xs.shape[0]) * DT
    seg = np.zeros(t.size, dtype=bool)
    for a, b in art.segments:
        seg |= (t >= a) & (t <= b)
    want = np.array([ref.sample(float(tk))[0][0:3] for tk in t[seg]])
    rms = math.sqrt(np.mean(np.sum((xs[seg, 0:3] - want) ** 2, axis=1)))
    assert rms < 0.01
    assert math.degrees(float(body_deviation_angle(xs[-1, 6:10]))) < 5.0
    assert np.linalg.norm(xs[-1, 0:3] - art.x[-1, 0:3]) < 0.01
