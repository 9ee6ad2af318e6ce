"""K = d u0 / d x0 from the KKT system against central finite differences of re-solves."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from robot_model import load_robot_params
from rtmpc.expert import (
    KktSensitivity,
    Nmpc,
    SensitivityError,
    hover_point_reference,
    load_nmpc_config,
)

PARAMS = load_robot_params()
# Re-solves converge to ipopt tol 1e-11; with a step H the central difference carries
# O(H^2 |u'''|) truncation and O(tol / H) solver noise, both ~1e-7 relative at H = 1e-5.
SOLVE_TOL = 1e-11
H = 1e-5
REL_TOL = 1e-6


@pytest.fixture(scope="module")
def setup() -> tuple[Nmpc, KktSensitivity]:
    cfg = replace(load_nmpc_config(), tol=SOLVE_TOL)
    m = Nmpc(cfg, PARAMS)
    return m, KktSensitivity(m.problem, cfg.active_tol)


def _fd(m: Nmpc, x: np.ndarray, ref) -> tuple[np.ndarray, list[int]]:
    """Central differences of cold re-solves; also the number of active input rows seen."""
    kfd = np.zeros((3, 13))
    counts = []
    G, h = m.problem.G, m.problem.h
    for j in range(13):
        cols = []
        for sgn in (1.0, -1.0):
            xp = x.copy()
            xp[j] += sgn * H
            m.reset()
            sol = m.solve(xp, 0.0, ref)
            assert sol.stats.success
            cols.append(sol.u0)
            counts.append(int(np.sum(h[None, :] - sol.U @ G.T < 1e-9 * h.max())))
        kfd[:, j] = (cols[0] - cols[1]) / (2 * H)
    return kfd, counts


def _state(rng: np.random.Generator, ref, pos: float) -> np.ndarray:
    x = ref.x[0].copy()
    x[0:3] += rng.normal(0.0, pos, 3)
    x[3:6] += rng.normal(0.0, 0.1, 3)
    x[10:13] += rng.normal(0.0, 1.0, 3)
    return x


@pytest.mark.parametrize("seed", [0, 1])
def test_k_matches_finite_differences_unconstrained(setup, seed: int) -> None:
    m, sens = setup
    ref = hover_point_reference(PARAMS, 2.0)
    x = _state(np.random.default_rng(seed), ref, 0.01)
    m.reset()
    sol = m.solve(x, 0.0, ref)
    s = sens(sol)
    assert s.n_active == 0
    kfd, counts = _fd(m, x, ref)
    assert max(counts) == 0  # the active set did not change over the differences
    scale = np.abs(kfd).max(axis=1, keepdims=True)
    assert np.all(scale > 0)
    assert np.max(np.abs(s.K - kfd) / scale) < REL_TOL
    # feedback has the right sign: a position offset along +x asks for a -x acceleration,
    # i.e. a negative torque about body y; an offset up asks for less thrust
    assert s.K[2, 0] < 0 and s.K[0, 2] < 0


def test_k_with_an_active_input_constraint(setup) -> None:
    m, sens = setup
    ref = hover_point_reference(PARAMS, 2.0)
    x = _state(np.random.default_rng(2), ref, 0.2)
    m.reset()
    sol = m.solve(x, 0.0, ref)
    s = sens(sol)
    G = m.problem.G
    node0 = s.active[s.active < m.problem.n_eq + 8] - m.problem.n_eq
    assert node0.size >= 1  # an input constraint of u0 is active
    # the active constraint's normal direction of u0 does not move with x0
    np.testing.assert_allclose(G[node0] @ s.K, 0.0, atol=1e-12 * np.abs(s.K).max())
    kfd, _ = _fd(m, x, ref)
    scale = np.abs(kfd).max(axis=1, keepdims=True)
    assert np.max(np.abs(s.K - kfd) / scale) < REL_TOL


def test_tiny_multipliers_are_not_active(setup) -> None:
    m, sens = setup
    ref = hover_point_reference(PARAMS, 2.0)
    x = _state(np.random.default_rng(0), ref, 0.01)
    m.reset()
    sol = m.solve(x, 0.0, ref)
    lam_in = sol.lam_g[m.problem.n_eq:]
    assert np.all(lam_in > 0) and lam_in.max() < sens.active_tol  # ipopt's interior values
    assert sens.active_set(sol).size == 0
    assert np.abs(sens(sol).K).max() > 1e-4
    # taking every inequality as active (8 rows on 3 inputs per node) is degenerate: refused
    strict = KktSensitivity(m.problem, active_tol=0.0)
    with pytest.raises(SensitivityError, match="singular"):
        strict(sol)


H_DEMO = 1e-6


def _active_rows(m: Nmpc, U: np.ndarray) -> frozenset[tuple[int, int]]:
    """(node, row) of the input constraints that hold with equality in a plan U (N, 3)."""
    G, h = m.problem.G, m.problem.h
    slack = h[None, :] - U @ G.T
    return frozenset(zip(*np.nonzero(slack < 1e-9 * h.max()), strict=True))


def test_k_along_a_demonstration_matches_finite_differences(setup) -> None:
    """K recorded by run_demonstration at sampled steps of a lateral move, against central
    differences of cold re-solves at the same time, where the active set does not change.

    The move lies in the xz-plane, so omega_x = 0 and the drag term c omega_x |omega_x| is only
    C1 there: u0 has a kink in its second derivative and a central difference carries an O(H)
    (not O(H^2)) error in the tau_x row (2e-6 relative at H = 1e-5, 2e-7 at 1e-6, measured).
    Hence the smaller step here; the other rows then agree to ~3e-11 (solver noise is not
    visible at tol 1e-11)."""
    from rtmpc.expert import ModelPlant, lateral_move_reference, run_demonstration

    m, sens = setup
    ref = lateral_move_reference(PARAMS, distance=0.3, move=0.4, hold=0.1)
    demo = run_demonstration(m, ref, ModelPlant(PARAMS), np.random.default_rng(0),
                             sensitivity=sens, duration=0.4)
    assert demo.failures == 0 and np.all(np.isfinite(demo.K))
    checked = 0
    for k in (25, 45, 65):  # before, at and after the peak speed of the move
        x, t = demo.x_mpc[k], float(demo.t[k])
        m.reset()
        base = m.solve(x, t, ref)
        assert base.stats.success
        # the recorded (warm-started) solution and a cold re-solve agree
        np.testing.assert_allclose(base.u0, demo.u_mpc[k], rtol=0, atol=1e-9 * PARAMS.weight)
        active = _active_rows(m, base.U)
        kfd = np.zeros((3, 13))
        same = True
        for j in range(13):
            cols = []
            for sgn in (1.0, -1.0):
                xp = x.copy()
                xp[j] += sgn * H_DEMO
                m.reset()
                sol = m.solve(xp, t, ref)
                assert sol.stats.success
                same &= _active_rows(m, sol.U) == active
                cols.append(sol.u0)
            kfd[:, j] = (cols[0] - cols[1]) / (2 * H_DEMO)
        if not same:
            continue
        scale = np.abs(kfd).max(axis=1, keepdims=True)
        assert np.all(scale > 0)
        assert np.max(np.abs(demo.K[k] - kfd) / scale) < REL_TOL, k
        checked += 1
    assert checked >= 2
