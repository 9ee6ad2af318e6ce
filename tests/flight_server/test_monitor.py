"""Tube monitor: x' = [p, v, theta, omega_nn] against x'_mpc(t) +/- dx'."""

from __future__ import annotations

import numpy as np
import pytest

from flight_server.control import COMPONENTS, TubeConfig, TubeMonitor, tube_coordinates
from flight_server.control.monitor import exit_ticks
from robot_model import quat_exp, quat_mul, quat_normalize, tilt_angles

T = 51
DT = 0.02


def _upright_xp() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(T) * DT
    xp = np.zeros((T, 12))
    xp[:, 0] = 0.3 * t  # moving along x
    xp[:, 3] = 0.3
    xp[:, 6:9] = tilt_angles(np.array([1.0, 0.0, 0.0, 0.0]))  # [pi/2, pi/2, 0]
    dxp = np.array([0.01, 0.01, 0.01, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 2.0, 2.0, 2.0])
    return t, xp, dxp


def _monitor(exit_after: float = 0.02) -> TubeMonitor:
    t, xp, dxp = _upright_xp()
    return TubeMonitor(TubeConfig(exit_after_s=exit_after), t, xp, dxp)


Q0 = np.array([1.0, 0.0, 0.0, 0.0])


def test_inside_at_the_centre() -> None:
    mon = _monitor()
    for k in range(20):
        tt = 0.013 * k
        st = mon.update(tt, np.array([0.3 * tt, 0, 0]), np.array([0.3, 0, 0]), Q0, np.zeros(3),
                        now=tt)
        assert st.inside and not st.exit and st.violated == ()
        assert st.margin == pytest.approx(1.0, abs=1e-9)
    assert mon.excursions == 0 and mon.exits == 0


def test_centre_interpolates_and_clamps() -> None:
    mon = _monitor()
    np.testing.assert_allclose(mon.centre(0.5 * DT)[0], 0.3 * 0.5 * DT)
    np.testing.assert_allclose(mon.centre(-1.0)[0], 0.0)
    np.testing.assert_allclose(mon.centre(99.0)[0], 0.3 * (T - 1) * DT)


def test_exit_after_configured_time_once_per_excursion() -> None:
    mon = _monitor(exit_after=0.02)
    p_out = np.array([0.0, 0.02, 0.0])  # 2 cm off in y (half-width 1 cm)
    v = np.array([0.3, 0.0, 0.0])
    fired = []
    for k in range(40):  # 40 ms outside, 1 kHz
        st = mon.update(0.0, p_out, v, Q0, np.zeros(3), k * 0.001)
        assert not st.inside and st.violated == ("py",)
        assert st.margin == pytest.approx(-1.0)
        assert st.outside_s == pytest.approx(k * 0.001)
        fired.append(st.exit)
    now = 0.04
    # fires once, on the tick where 20 ms have passed
    assert sum(fired) == 1 and fired.index(True) == 20
    assert mon.excursions == 1 and mon.exits == 1
    st = mon.update(0.0, np.zeros(3), v, Q0, np.zeros(3), now)
    assert st.inside and st.outside_s == 0.0
    # a short excursion (10 ms) counts but does not exit
    for _ in range(10):
        now += 0.001
        st = mon.update(0.0, p_out, v, Q0, np.zeros(3), now)
        assert not st.exit
    now += 0.001
    mon.update(0.0, np.zeros(3), v, Q0, np.zeros(3), now)
    assert mon.excursions == 2 and mon.exits == 1
    mon.reset()
    assert mon.excursions == 0 and mon.exits == 0


def _fired_at(cfg: TubeConfig, offsets_m: list[float]) -> list[int]:
    """Ticks (1 kHz) at which a monitor with `cfg` exits for the y offsets given per tick."""
    t, xp, dxp = _upright_xp()
    mon = TubeMonitor(cfg, t, xp, dxp)
    v = np.array([0.3, 0.0, 0.0])
    return [k for k, y in enumerate(offsets_m)
            if mon.update(0.0, np.array([0.0, y, 0.0]), v, Q0, np.zeros(3), k * 0.001).exit]


def test_a_shallow_excursion_is_given_the_longer_dwell_and_a_deep_one_is_not() -> None:
    cfg = TubeConfig(exit_after_s=0.05, shallow_depth=1.5, shallow_exit_after_s=0.1)
    # 1.4 half-widths (y half-width 1 cm) for 200 ms: handed over after 100 ms, not 50
    assert _fired_at(cfg, [0.014] * 200) == [100]
    # 60 ms at 1.4, back inside: no hand-over (the single 50 ms dwell would have fired)
    shallow = [0.014] * 60 + [0.0] * 5
    assert _fired_at(cfg, shallow) == []
    assert _fired_at(TubeConfig(exit_after_s=0.05), shallow) == [50]
    # 2 half-widths from the start: handed over at 50 ms as before
    assert _fired_at(cfg, [0.02] * 200) == [50]
    # shallow for 70 ms, then deep: handed over on the tick it passes the depth
    assert _fired_at(cfg, [0.012] * 70 + [0.016] * 100) == [70]
    # deep for a moment early on: the excursion counts as deep from then
    assert _fired_at(cfg, [0.02] * 3 + [0.012] * 100) == [50]
    # the depth is per excursion: a deep excursion before does not shorten the next one
    assert _fired_at(cfg, [0.02] * 60 + [0.0] * 5 + [0.012] * 120) == [50, 165]


def test_a_shorter_shallow_dwell_or_no_depth_keeps_the_single_rule() -> None:
    for cfg in (TubeConfig(exit_after_s=0.05, shallow_depth=1.5, shallow_exit_after_s=0.02),
                TubeConfig(exit_after_s=0.05, shallow_exit_after_s=0.1)):
        assert _fired_at(cfg, [0.012] * 200) == [50]
        assert cfg.exit_due(0.05, 1.2) and not cfg.exit_due(0.049, 1.2)


def test_a_nan_state_counts_as_deep() -> None:
    cfg = TubeConfig(exit_after_s=0.05, shallow_depth=1.5, shallow_exit_after_s=0.1)
    assert cfg.exit_due(0.05, float("nan"))
    assert _fired_at(cfg, [float("nan")] * 80) == [50]


def test_shallow_depth_below_one_is_refused() -> None:
    with pytest.raises(ValueError, match="shallow_depth"):
        TubeConfig(shallow_depth=0.9)


@pytest.mark.parametrize("offsets", [[0.014] * 200, [0.012] * 70 + [0.016] * 100,
                                     [0.02] * 60 + [0.0] * 5 + [0.012] * 120,
                                     [0.012] * 60 + [0.0] * 3 + [0.018] * 60])
def test_the_offline_replay_fires_where_the_monitor_does(offsets: list[float]) -> None:
    cfg = TubeConfig(exit_after_s=0.05, shallow_depth=1.5, shallow_exit_after_s=0.1)
    worst = np.abs(np.array(offsets)) / 0.01   # the y half-width is 1 cm
    assert exit_ticks(worst, 0.001, cfg) == _fired_at(cfg, offsets)


def test_reports_each_violated_component() -> None:
    mon = _monitor(exit_after=0.0)
    q_tilt = quat_exp(np.array([0.3, 0.0, 0.0]))  # 0.3 rad roll: theta_y, theta_z move
    st = mon.update(0.0, np.array([0.0, 0.0, -0.05]), np.array([0.3, 0.5, 0.0]), q_tilt,
                    np.array([0.0, 0.0, 3.0]), now=0.0)
    assert st.exit  # zero dwell time: exits at once
    assert set(st.violated) == {"pz", "vy", "theta_y", "theta_z", "wz_nn"}
    assert all(c in COMPONENTS for c in st.violated)


def test_theta_is_yaw_free() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = quat_normalize(rng.normal(size=4))
        yaw = quat_exp(np.array([0.0, 0.0, rng.uniform(-3, 3)]))
        a = tube_coordinates(np.zeros(3), np.zeros(3), q, np.zeros(3))
        b = tube_coordinates(np.zeros(3), np.zeros(3), quat_mul(q, yaw), np.zeros(3))
        np.testing.assert_allclose(a, b, atol=1e-12)


def test_monitor_uses_the_same_coordinates_as_the_batched_map() -> None:
    rng = np.random.default_rng(4)
    t, _, dxp = _upright_xp()
    n = 30
    p = rng.normal(scale=0.1, size=(n, 3))
    v = rng.normal(size=(n, 3))
    q = quat_normalize(rng.normal(size=(n, 4)))
    w = rng.normal(size=(n, 3))
    xp_states = tube_coordinates(p, v, q, w)
    # a tube whose centre is exactly the states at the sample times: every check is inside
    xs = np.zeros((T, 12))
    xs[:n] = xp_states
    mon = TubeMonitor(TubeConfig(0.02), t, xs, dxp * 1e-6)
    for k in range(n):
        st = mon.update(float(t[k]), p[k], v[k], q[k], w[k], now=float(t[k]))
        assert st.inside, st.violated


def test_ignored_components_never_count_as_outside() -> None:
    t, xp, dxp = _upright_xp()
    mon = TubeMonitor(TubeConfig(exit_after_s=0.0, ignore=("wz_nn",)), t, xp, dxp)
    v = np.array([0.3, 0.0, 0.0])
    st = mon.update(0.0, np.zeros(3), v, Q0, np.array([0.0, 0.0, 50.0]), now=0.0)
    assert st.inside and not st.exit and mon.excursions == 0  # 25x its half-width in yaw rate
    st = mon.update(0.0, np.zeros(3), v, Q0, np.array([0.0, 5.0, 50.0]), now=0.001)
    assert st.exit and st.violated == ("wy_nn",)  # the other rates are still checked


def test_ignore_names_are_checked() -> None:
    with pytest.raises(ValueError, match="unknown components"):
        TubeConfig(ignore=("yaw_rate",))


def test_not_checked_while_the_reference_is_on_the_floor() -> None:
    t, xp, dxp = _upright_xp()
    xp[:, 2] = np.where(t < 0.3, 0.0, 0.1)  # resting until 0.3 s, then 10 cm up
    mon = TubeMonitor(TubeConfig(exit_after_s=0.0, min_height=0.01), t, xp, dxp)
    tilted = quat_exp(np.array([0.0, 0.5, 0.0]))
    far = np.array([0.0, 0.05, 0.0])
    st = mon.update(0.1, far, np.zeros(3), tilted, np.zeros(3), now=0.0)
    assert st.inside and not st.exit
    p = np.array([0.15, 0.05, 0.1])  # on the moving centre in x and z, 5 cm off in y
    st = mon.update(0.5, p, np.array([0.3, 0, 0]), Q0, np.zeros(3), now=0.1)
    assert st.exit and st.violated == ("py",)


def test_before_liftoff_only_height_and_climb_are_checked() -> None:
    """After the reference leaves the floor and until the robot first rises to min_height,
    a slide or a tilt on the floor is not an excursion; staying on the floor while the
    reference climbs is (pz); once up, every component is checked again, for good."""
    t, xp, dxp = _upright_xp()
    xp[:, 2] = np.where(t < 0.3, 0.0, 0.005 + 0.1 * (t - 0.3))   # climbs 10 cm/s from 0.3 s
    xp[:, 5] = np.where(t < 0.3, 0.0, 0.1)
    dxp[2] = 0.02
    mon = TubeMonitor(TubeConfig(exit_after_s=0.0, min_height=0.01, wait_liftoff=True), t, xp,
                      dxp)
    tilted = quat_exp(np.array([0.0, 0.5, 0.0]))
    slid = np.array([0.0, 0.05, 0.0])
    # the reference at 0.4 s is 1.5 cm up; the robot still on the floor, slid 5 cm and tilted
    st = mon.update(0.4, slid, np.zeros(3), tilted, np.array([3.0, 0, 0]), now=0.0)
    assert st.inside and st.violated == ()
    # the reference at 0.6 s is 3.5 cm up: the robot left on the floor is outside in height
    st = mon.update(0.6, slid, np.zeros(3), tilted, np.zeros(3), now=0.1)
    assert st.exit and st.violated == ("pz",)
    # once it has been up, the slide counts again, even back below min_height
    mon.reset()
    p_up = np.array([0.3 * 0.4, 0.0, 0.015])
    st = mon.update(0.4, p_up, np.array([0.3, 0, 0.1]), Q0, np.zeros(3), now=0.2)
    assert st.inside
    st = mon.update(0.41, np.array([0.123, 0.05, 0.005]), np.array([0.3, 0, 0.1]), Q0,
                    np.zeros(3), now=0.21)
    assert not st.inside and "py" in st.violated
    # reset forgets the liftoff
    mon.reset()
    st = mon.update(0.4, slid, np.zeros(3), Q0, np.zeros(3), now=0.3)
    assert st.inside


def test_without_min_height_or_the_switch_the_liftoff_rule_is_off() -> None:
    mon = _monitor(exit_after=0.0)
    st = mon.update(0.0, np.array([0.0, 0.05, -0.001]), np.zeros(3), Q0, np.zeros(3), now=0.0)
    assert st.exit and "py" in st.violated
    t, xp, dxp = _upright_xp()
    xp[:, 2] = 0.05
    mon = TubeMonitor(TubeConfig(exit_after_s=0.0, min_height=0.01), t, xp, dxp)
    st = mon.update(0.0, np.array([0.0, 0.05, 0.05]), np.array([0.3, 0, 0]), Q0, np.zeros(3),
                    now=0.0)
    assert st.exit and st.violated == ("py",)
    st = mon.update(0.1, np.array([0.03, 0.05, 0.0]), np.array([0.3, 0, 0]), Q0, np.zeros(3),
                    now=0.1)
    assert not st.inside and st.violated == ("py", "pz")
