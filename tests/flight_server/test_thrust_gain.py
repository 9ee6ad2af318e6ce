"""The in-flight thrust-gain estimate (flight_server.control.thrust_gain)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flight_server.control import ThrustGain
from flight_server.core import build_core
from hil.evaluate import fly
from hil.lockstep import DEFAULT_CONFIG
from protocol import REPO, load_policy, load_reference

WEIGHT = 7.5e-3  # N


def _tilt_q(angle: float) -> np.ndarray:
    """Attitude tilted by angle (rad) about the body x-axis."""
    return np.array([math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0])


def test_it_learns_the_gain_from_the_force_along_the_thrust() -> None:
    # a robot making 0.95 of its thrust, flying a thrust that varies 1.0-1.5 x its weight at
    # 30 deg of tilt: the force the UKF misses lies along b3 and scales with the thrust
    g = ThrustGain(tau=0.5, dt=1e-3, weight=WEIGHT)
    q = _tilt_q(math.radians(30.0))
    b3 = np.array([0.0, -math.sin(math.radians(30.0)), math.cos(math.radians(30.0))])
    rng = np.random.default_rng(0)
    for k in range(5000):
        f = WEIGHT * (1.25 + 0.25 * math.sin(2 * math.pi * 1.7 * k * 1e-3))
        f_ext = (0.95 - 1.0) * f * b3 + rng.normal(0.0, 2e-5, 3)
        g.update(f_ext, q, f, 0.1)
    assert g.eta == pytest.approx(0.95, abs=2e-3)
    assert g.updates == 5000


def test_a_steady_wind_on_the_tilted_robot_is_not_a_thrust_error() -> None:
    # the robot holds 15 deg of tilt against a horizontal push of m g tan(15 deg): the force
    # the UKF misses is horizontal; along b3 it would read as eta = cos^2(15 deg) = 0.93
    tilt = math.radians(15.0)
    g = ThrustGain(tau=0.5, dt=1e-3, weight=WEIGHT)
    push = np.array([0.0, WEIGHT * math.tan(tilt), 0.0])
    for _ in range(5000):
        g.update(push, _tilt_q(tilt), WEIGHT / math.cos(tilt), 0.1)
    assert g.eta == pytest.approx(1.0, abs=1e-9)
    assert g.updates == 5000


def test_the_force_it_explains_is_taken_out_of_the_compensated_force() -> None:
    # a tilted robot making 0.95 of its thrust in a steady push: once eta is learnt the
    # residual is the push alone, not the thrust deficit's horizontal part
    tilt = math.radians(20.0)
    q = _tilt_q(tilt)
    b3 = np.array([0.0, -math.sin(tilt), math.cos(tilt)])
    push = np.array([0.4e-3, 0.3e-3, 0.0])
    f = WEIGHT / math.cos(tilt)
    g = ThrustGain(tau=0.5, dt=1e-3, weight=WEIGHT)
    f_ext = (0.95 - 1.0) * f * b3 + push
    np.testing.assert_allclose(g.residual(f_ext, q, f), f_ext, atol=1e-15)  # eta = 1: all
    for _ in range(8000):
        g.update(f_ext, q, f, 0.1)
    assert g.eta == pytest.approx(0.95, abs=1e-6)
    np.testing.assert_allclose(g.residual(f_ext, q, f), push, atol=1e-8)


def test_it_starts_at_one_and_resets() -> None:
    g = ThrustGain(tau=0.5, dt=1e-3, weight=WEIGHT)
    assert g.eta == 1.0
    for _ in range(3000):
        g.update(np.array([0.0, 0.0, 0.05 * WEIGHT]), _tilt_q(0.0), WEIGHT, 0.1)
    assert g.eta == pytest.approx(1.05, abs=1e-3)
    g.reset()
    assert (g.eta, g.updates) == (1.0, 0)


def test_low_thrust_inverted_and_bad_inputs_are_not_learnt() -> None:
    g = ThrustGain(tau=0.5, dt=1e-3, weight=WEIGHT)
    push = np.array([0.0, 0.0, -0.1 * WEIGHT])
    g.update(push, _tilt_q(0.0), 0.3 * WEIGHT, 0.1)           # spin-up, a flip's low thrust
    g.update(push, _tilt_q(math.radians(70.0)), WEIGHT, 0.1)  # b3 too far from vertical
    g.update(push, _tilt_q(math.pi), WEIGHT, 0.1)             # upside down
    g.update(push, _tilt_q(0.0), WEIGHT, 0.01)                # the floor may carry it
    g.update(np.array([0.0, 0.0, math.nan]), _tilt_q(0.0), WEIGHT, 0.1)
    g.update(push, _tilt_q(0.0), math.nan, 0.1)
    assert (g.eta, g.updates) == (1.0, 0)


def test_the_estimate_is_clipped() -> None:
    g = ThrustGain(tau=0.1, dt=1e-3, weight=WEIGHT, limit=0.2)
    for _ in range(2000):
        g.update(np.array([0.0, 0.0, -0.6 * WEIGHT]), _tilt_q(0.0), WEIGHT, 0.1)
    assert g.eta == pytest.approx(0.8)


@pytest.mark.parametrize("kw", [{"tau": 0.0}, {"dt": -1e-3}, {"weight": math.nan},
                                {"limit": 1.0}])
def test_bad_settings_are_refused(kw: dict[str, float]) -> None:
    args = {"tau": 0.5, "dt": 1e-3, "weight": WEIGHT, **kw}
    limit = args.pop("limit", 0.2)
    with pytest.raises(ValueError):
        ThrustGain(args["tau"], args["dt"], args["weight"], limit=limit)


def _learnt(tmp_path: Path, mass_scale: float) -> tuple[float, int, list[float]]:
    """(eta at the end of TRACKING, the number of its control steps, eta at each of them)
    of a lockstep saccade on the nominal rig made mass_scale heavier."""
    sc = tmp_path / f"heavy_{mass_scale:g}.toml"
    sc.write_text(f'extends = "nominal"\nname = "heavy"\ndescription = "test"\n'
                  f"[plant]\nmass_scale = {mass_scale}\n")
    core = build_core(DEFAULT_CONFIG)
    core.thrust_gain = ThrustGain(1.0, core.cfg.tick_period, core.robot.weight)
    seen: list[float] = []
    status: dict[str, Any] = {}
    orig = core._control

    def control(est: Any, now: float, dt: float, est_now: Any) -> Any:
        tube = orig(est, now, dt, est_now)
        if core.modes.mode.name == "TRACKING" and core.thrust_gain is not None:
            seen.append(core.thrust_gain.eta)
            if len(seen) == 3000:
                status.update(core.status(now)["thrust_gain"])
        return tube

    core._control = control  # type: ignore[method-assign]
    ref = load_reference(REPO / "references" / "saccade.npz")
    f = fly(ref, policy=load_policy(REPO / "policies" / "saccade.npz"), scenario=str(sc),
            seed=3, core=core)
    assert f.metrics["success"], f.metrics
    assert status["eta"] == pytest.approx(seen[2999], abs=1e-5)   # what status shows
    assert 0 < status["updates"] <= 3000
    return seen[-1], len(seen), seen


def test_a_heavier_robot_is_learnt_in_lockstep_flight(tmp_path: Path) -> None:
    # the nominal rig's own thrust gain is its lift and tether errors; 5 % heavier it
    # accelerates 1/1.05 of that, which the estimate holds once it has settled
    eta_nominal, n, _ = _learnt(tmp_path, 1.0)
    eta_heavy, _, seen = _learnt(tmp_path, 1.05)
    assert n > 1000
    assert eta_nominal == pytest.approx(1.0, abs=0.06)
    assert eta_heavy == pytest.approx(eta_nominal / 1.05, abs=0.01)
    # tracking starts on the floor, where nothing is learnt; by the maneuver (the saccade's
    # segment starts 2 s in, one control step per ms), ~1.2 s after the robot cleared 3 cm,
    # the 1 s low-pass has come more than half of the way
    start = round(load_reference(REPO / "references" / "saccade.npz").segments[0][0] * 1e3)
    assert seen[0] == 1.0
    assert 1.0 - seen[start] > 0.5 * (1.0 - eta_heavy)
