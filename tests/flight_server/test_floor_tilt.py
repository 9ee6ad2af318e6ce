"""The policy's tilt limit near the floor (flight_server.control.floor_tilt)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from flight_server.control import FloorTiltConfig, FloorTiltLimit, load_controller_config
from protocol import REPO, ConfigError

INERTIA = (4.38e-8, 4.38e-8, 8.76e-8)
CFG = FloorTiltConfig(max_tilt_deg=30.0, lookahead_s=0.03, delay_s=0.015, height_m=0.02)


def _q(tilt_deg: float, heading_deg: float = 0.0) -> np.ndarray:
    """Attitude tilted by tilt_deg about the world axis at heading_deg in the floor plane."""
    h, a = math.radians(heading_deg), 0.5 * math.radians(tilt_deg)
    return np.array([math.cos(a), math.sin(a) * math.cos(h), math.sin(a) * math.sin(h), 0.0])


def _leaning(tilt_deg: float, rate_dps: float, heading_deg: float = 0.0,
             cfg: FloorTiltConfig = CFG) -> FloorTiltLimit:
    """A limit that has seen two poses 2 ms apart, leaning at rate_dps about heading_deg;
    the newest at t = 0."""
    lim = FloorTiltLimit(cfg, INERTIA)
    lim.observe(-0.002, _q(tilt_deg - 0.002 * rate_dps, heading_deg))
    lim.observe(0.0, _q(tilt_deg, heading_deg))
    return lim


def test_the_tilt_axis_and_rate_of_a_lean() -> None:
    # tilted about world x (body x too: no yaw): the tilt grows by rotation about +x
    lim = _leaning(20.0, 500.0)
    abx, aby = lim._ab
    assert abx == pytest.approx(1.0) and aby == pytest.approx(0.0, abs=1e-12)
    assert lim._rate == pytest.approx(math.radians(500.0), rel=1e-9)
    assert lim._theta == pytest.approx(math.radians(20.0), rel=1e-12)


def test_a_torque_that_leans_further_is_held_to_the_barrier() -> None:
    lim = _leaning(20.0, 500.0, heading_deg=30.0)
    u = np.array([8e-3, 40e-6, 25e-6])
    before = u.copy()
    assert lim.limit(0.001, 0.0, u)
    abx, aby = lim._ab
    # the bound: tilt now (extrapolated 1 ms), run on for delay + lookahead, plus the torque's
    theta = math.radians(20.0) + math.radians(500.0) * 0.001
    margin = math.radians(30.0) - theta - math.radians(500.0) * (0.015 + 0.03)
    tau_max = 2.0 * (abx * abx * INERTIA[0] + aby * aby * INERTIA[1]) * margin / 0.03 ** 2
    assert u[1] * abx + u[2] * aby == pytest.approx(tau_max, rel=1e-9)
    assert tau_max < 0.0          # leaning this fast, the limit brakes
    # the thrust and the torque across the tilt axis are the policy's
    assert u[0] == before[0]
    assert u[1] * -aby + u[2] * abx == pytest.approx(before[1] * -aby + before[2] * abx)
    assert lim.engaged == 1


def test_what_the_limit_leaves_alone() -> None:
    # a torque that already lowers the tilt fast enough
    lim = _leaning(29.0, 300.0)
    u = np.array([8e-3, -80e-6, 3e-6])
    assert not lim.limit(0.001, 0.0, u) and u.tolist() == [8e-3, -80e-6, 3e-6]
    # upright and at rest, any torque
    lim = _leaning(0.0, 0.0)
    u = np.array([8e-3, 30e-6, -30e-6])
    assert not lim.limit(0.001, 0.0, u)
    # a small lean, slow: the bound is far above the policy's torque
    lim = _leaning(10.0, 20.0)
    u = np.array([8e-3, 5e-6, 0.0])
    assert not lim.limit(0.001, 0.0, u)
    # off the floor nothing is limited, however it leans
    lim = _leaning(40.0, 800.0)
    u = np.array([8e-3, 40e-6, 0.0])
    assert not lim.limit(0.001, 0.02, u) and u[1] == 40e-6
    # no pose for longer than the gap: no limit (nothing to judge the tilt by)
    assert not lim.limit(0.2, 0.0, u)
    assert not FloorTiltLimit(CFG, INERTIA).limit(0.0, 0.0, u)
    assert lim.engaged == 0


def test_a_lean_braked_by_the_limit_stops_below_the_cap() -> None:
    """A rigid body on the floor (no restoring torque) driven by a policy that pushes the lean
    on at 60 uN m, through a 15 ms command delay, mocap every 2.5 ms: stopped within a few
    degrees of the cap; without the limit it would tip past 60 deg."""
    lim = FloorTiltLimit(CFG, INERTIA)
    dt, delay, i_x, push = 1e-4, 0.015, INERTIA[0], 60e-6
    theta, rate = math.radians(5.0), 0.0
    free, free_rate = theta, 0.0
    pending: list[tuple[float, float]] = []   # (time it acts from, torque)
    acting, peak, t, next_pose = 0.0, 0.0, 0.0, 0.0
    while t < 0.4:
        if t >= next_pose:
            lim.observe(t, _q(math.degrees(theta)))
            next_pose += 0.0025
        u = np.array([8e-3, push, 0.0])
        lim.limit(t, 0.0, u)
        pending.append((t + delay, float(u[1])))
        while pending and pending[0][0] <= t:
            acting = pending.pop(0)[1]
        rate += acting / i_x * dt
        theta += rate * dt
        free_rate += push / i_x * dt
        free += free_rate * dt
        peak = max(peak, theta)
        t += dt
    assert math.degrees(free) > 60.0
    assert math.degrees(peak) < 30.0 + 4.0
    assert lim.engaged > 0


def test_config_validation_and_table(tmp_path: Path) -> None:
    for bad in ({"max_tilt_deg": 0.0}, {"max_tilt_deg": 90.0}, {"lookahead_s": 0.0},
                {"height_m": 0.0}, {"delay_s": -0.01}):
        with pytest.raises(ValueError):
            FloorTiltConfig(**bad)  # type: ignore[arg-type]
    text = (REPO / "configs" / "controller.toml").read_text()
    assert load_controller_config().floor_tilt is not None
    head, _, tail = text.partition("\n[floor_tilt]\n")
    body, nxt, rest = tail.partition("\n[")
    bad = tmp_path / "c.toml"
    bad.write_text(head + "\n[floor_tilt]\n" + body.replace("enabled = true", "enabled = false")
                   + nxt + rest)
    assert load_controller_config(bad).floor_tilt is None
    bad.write_text(head + nxt + rest)
    assert load_controller_config(bad).floor_tilt is None
    bad.write_text(head + "\n[floor_tilt]\n" + body + "\nmax_tilt = 3\n" + nxt + rest)
    with pytest.raises(ConfigError, match="max_tilt"):
        load_controller_config(bad)
    bad.write_text(head + "\n[floor_tilt]\n" + body.replace("max_tilt_deg = 30.0",
                                                             "max_tilt_deg = 95.0") + nxt + rest)
    with pytest.raises(ConfigError, match="max_tilt_deg"):
        load_controller_config(bad)


def test_in_a_wind_takeoff_the_limit_keeps_the_lean_near_its_cap() -> None:
    """Lockstep, the repeated saccade's takeoff in the 160 cm/s wind on training rig 6 (its
    lean the largest of rigs 0-15 without the limit): the shipped policy, with and without
    the limit; the largest true tilt before the robot first rises 1 cm."""
    import dataclasses

    from flight_server.core import build_core
    from hil import DEFAULT_CONFIG
    from hil.evaluate import fly
    from protocol import load_policy, load_reference

    ref = load_reference(REPO / "references" / "repeated_saccade.npz")
    pol = load_policy(REPO / "policies" / "repeated_saccade.npz")

    def lean(on: bool) -> tuple[float, int, bool]:
        core = build_core(DEFAULT_CONFIG)
        assert core.ctrl_cfg.floor_tilt is not None      # shipped on
        if not on:
            core = core.rebuilt(ctrl=dataclasses.replace(core.ctrl_cfg, floor_tilt=None))
        f = fly(ref, policy=pol, scenario="wind_160", seed=5006, rig_seed=6, core=core)
        x = f.result.x
        lift = int(np.flatnonzero(x[:, 2] > 0.01)[0])
        tilt = np.degrees(np.arccos(np.clip(1.0 - 2.0 * (x[:lift, 7] ** 2 + x[:lift, 8] ** 2),
                                            -1.0, 1.0)))
        ft = f.result.core.floor_tilt
        return float(tilt.max()), 0 if ft is None else ft.engaged, bool(f.metrics["success"])

    off, n_off, ok_off = lean(False)
    on, n_on, ok_on = lean(True)
    cap = load_controller_config().floor_tilt
    assert cap is not None
    assert off > 50.0 and n_off == 0
    assert on < cap.max_tilt_deg + 8.0 and n_on > 0
    assert ok_on and ok_off
