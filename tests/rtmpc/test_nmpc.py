"""Ancillary NMPC: configuration, hover equilibrium, constraints, warm start, tracking."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from protocol import ConfigError, ReferenceArtifact, Section
from robot_model import RobotParams, load_robot_params, mrp_error, quat_exp, rk4_step
from rtmpc.expert import (
    Nmpc,
    hover_point_reference,
    load_nmpc_config,
    nmpc_config_from_table,
    reference_window,
    state_error,
)

PARAMS = load_robot_params()


@pytest.fixture(scope="module")
def nmpc() -> Nmpc:
    return Nmpc(load_nmpc_config(), PARAMS)


def cruise_reference(params: RobotParams, speed: float, duration: float,
                     dt: float = 0.005) -> ReferenceArtifact:
    """Steady level flight along +x at `speed` (m/s): tilt balances the linear drag."""
    n = round(duration / dt) + 1
    t = dt * np.arange(n)
    drag = params.drag_translational * speed
    theta = np.arctan2(drag, params.weight)
    x = np.zeros((n, 13))
    x[:, 0] = speed * t
    x[:, 2] = 0.1
    x[:, 3] = speed
    x[:, 6:10] = quat_exp(np.array([0.0, theta, 0.0]))
    u = np.tile([np.hypot(drag, params.weight), 0.0, 0.0], (n, 1))
    return ReferenceArtifact("cruise", dt, t, x, u, ((0.0, t[-1]),), "xz")


def test_config_file_loads_and_typos_are_refused() -> None:
    cfg = load_nmpc_config()
    assert cfg.horizon >= 2 and cfg.step > 0
    with pytest.raises(ConfigError, match="horizn"):
        nmpc_config_from_table(Section({"horizn": 10}, "t.toml:nmpc"))
    with pytest.raises(ConfigError, match="horizon"):
        nmpc_config_from_table(Section({"horizon": 1}, "t.toml:nmpc"))


def test_missing_config_file_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nope\.toml"):
        load_nmpc_config(tmp_path / "nope.toml")


def test_casadi_mrp_error_matches_numpy() -> None:
    import casadi as ca

    rng = np.random.default_rng(4)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        qr = rng.normal(size=4)
        qr /= np.linalg.norm(qr)
        if np.dot(q, qr) < 0:
            qr = -qr
        x = np.concatenate((rng.normal(size=6), q, rng.normal(size=3)))
        xr = np.concatenate((rng.normal(size=6), qr, rng.normal(size=3)))
        e = np.asarray(state_error(ca, ca.DM(x), ca.DM(xr))).ravel()
        np.testing.assert_allclose(e[6:9], mrp_error(q, qr), atol=1e-12)
        np.testing.assert_allclose(e[:6], x[:6] - xr[:6], atol=1e-12)
        np.testing.assert_allclose(e[9:], x[10:] - xr[10:], atol=1e-12)


def test_reference_window_samples_and_holds_the_end() -> None:
    ref = cruise_reference(PARAMS, 0.5, 0.3)
    xw, uw = reference_window(ref, 0.1, 4, 0.025)
    idx = [20, 25, 30, 35, 40]
    np.testing.assert_allclose(xw, ref.x[idx], atol=1e-12)
    np.testing.assert_allclose(uw, ref.u[idx[:4]], atol=1e-12)
    # halfway between samples: linear interpolation of position
    xw, _ = reference_window(ref, 0.1025, 1, 0.025)
    assert xw[0, 0] == pytest.approx(0.5 * 0.1025, abs=1e-12)
    # past the end: the last sample is held
    xw, _ = reference_window(ref, 0.29, 3, 0.025)
    np.testing.assert_allclose(xw[1:], np.tile(ref.x[-1], (3, 1)), atol=1e-12)


def test_hover_is_an_equilibrium(nmpc: Nmpc) -> None:
    ref = hover_point_reference(PARAMS, 1.0)
    nmpc.reset()
    sol = nmpc.solve(ref.x[0], 0.0, ref)
    assert sol.stats.success and not sol.stats.warm
    np.testing.assert_allclose(sol.u0, [PARAMS.weight, 0.0, 0.0], atol=1e-9 * PARAMS.weight)
    np.testing.assert_allclose(sol.X, np.tile(ref.x[0], (nmpc.horizon + 1, 1)), atol=1e-8)
    assert sol.X.shape == (nmpc.horizon + 1, 13) and sol.U.shape == (nmpc.horizon, 3)


def test_input_polytope_respected_and_reached(nmpc: Nmpc) -> None:
    ref = hover_point_reference(PARAMS, 1.0)
    x0 = ref.x[0].copy()
    x0[2] -= 0.3          # far below the set point: wants more thrust than the modules give
    x0[0] += 0.1
    nmpc.reset()
    sol = nmpc.solve(x0, 0.0, ref)
    assert sol.stats.success
    G, h = nmpc.problem.G, nmpc.problem.h
    slack = h[None, :] - sol.U @ G.T
    # the NMPC keeps 10 tol x f_max inside U_mpc to absorb ipopt's constraint tolerance
    assert slack.min() >= 0.0
    assert slack[0].min() < 20 * nmpc.cfg.tol * h.max()  # u0 sits on the polytope boundary


def test_warm_start_reaches_the_cold_solution(nmpc: Nmpc) -> None:
    ref = hover_point_reference(PARAMS, 1.0)
    x0 = ref.x[0].copy()
    x0[0] += 0.02
    nmpc.reset()
    first = nmpc.solve(x0, 0.0, ref)
    x1 = rk4_step(x0, first.u0, 0.005, PARAMS)
    warm = nmpc.solve(x1, 0.005, ref)
    nmpc.reset()
    cold = nmpc.solve(x1, 0.005, ref)
    assert warm.stats.warm and not cold.stats.warm
    assert warm.stats.success and cold.stats.success
    np.testing.assert_allclose(warm.u0, cold.u0, rtol=1e-6, atol=1e-6 * PARAMS.weight)
    # a sign-flipped quaternion of the same attitude gives the same command
    x1f = x1.copy()
    x1f[6:10] *= -1.0
    flipped = nmpc.solve(x1f, 0.01, ref)
    nmpc.reset()
    plain = nmpc.solve(x1, 0.01, ref)
    np.testing.assert_allclose(flipped.u0, plain.u0, rtol=1e-6, atol=1e-6 * PARAMS.weight)


def test_closed_loop_tracks_a_moving_reference(nmpc: Nmpc) -> None:
    ref = cruise_reference(PARAMS, 0.5, 1.0)
    x = ref.x[0].copy()
    x[2] += 0.01
    nmpc.reset()
    errs = []
    for k in range(120):
        t = 0.005 * k
        sol = nmpc.solve(x, t, ref)
        assert sol.stats.success
        x = rk4_step(x, sol.u0, 0.005, PARAMS)
        errs.append(np.linalg.norm(x[0:3] - ref.x[k + 1, 0:3]))
    assert errs[0] > 5e-3
    assert max(errs[-20:]) < 1e-3  # converged onto the moving point, not a lagging copy


def test_longer_steps_via_config(nmpc: Nmpc) -> None:
    cfg = replace(load_nmpc_config(), horizon=5, step=0.05, substeps=2)
    short = Nmpc(cfg, PARAMS)
    ref = hover_point_reference(PARAMS, 1.0)
    sol = short.solve(ref.x[0], 0.0, ref)
    assert sol.X.shape == (6, 13)
    np.testing.assert_allclose(sol.u0, [PARAMS.weight, 0.0, 0.0], atol=1e-9 * PARAMS.weight)
