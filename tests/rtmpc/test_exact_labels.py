"""rtmpc.imitation.exact_labels: NMPC-labelled tube draws, with a stand-in NMPC."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from protocol import PhaseMap
from robot_model import input_polytope, load_robot_params
from rtmpc.expert import input_scale
from rtmpc.imitation import ExactConfig, demo_dataset, exact_dataset, labelled_steps
from rtmpc.workspace import SerialExecutor

PARAMS = load_robot_params()
U_SET = input_polytope(PARAMS.arm_x, PARAMS.arm_y, np.full(4, 3.0e-3))
SCALE = input_scale(PARAMS)
DT = 0.005
T = 30


class StandIn:
    """u*(x, t) = [m g (1 + z - x_nom_z), 1e-7 x_0, 0]; records each solve's warm start; fails
    where x's position x exceeds `fail_above`."""

    def __init__(self, x_nom: np.ndarray, fail_above: float = np.inf) -> None:
        self.x_nom, self.fail_above = x_nom, fail_above
        self.warm: Any = None
        self.log: list[tuple[float, bool, Any]] = []  # (t, at the nominal state, warm start)
        self.returned: list[Any] = []

    def reset(self) -> None:
        self.warm = None

    def warm_from(self, sol: Any) -> None:
        self.warm = sol

    def law(self, x: np.ndarray, t: float) -> np.ndarray:
        k = round(t / DT)
        w = PARAMS.mass * PARAMS.gravity
        return np.array([w * (1.0 + x[2] - self.x_nom[k, 2]), 1e-7 * x[0], 0.0])

    def solve(self, x: np.ndarray, t: float, ref: Any) -> Any:
        k = round(t / DT)
        self.log.append((t, bool(np.allclose(x, self.x_nom[k])), self.warm))
        sol = SimpleNamespace(u0=self.law(x, t), t=t,
                              stats=SimpleNamespace(success=bool(x[0] <= self.fail_above)))
        self.warm = sol
        self.returned.append(sol)
        return sol


def _demo() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    t = DT * np.arange(T)
    x = np.zeros((T, 13))
    x[:, 0] = np.linspace(0.0, 0.05, T)
    x[:, 2] = 0.1
    x[:, 6] = 1.0
    u = np.tile([PARAMS.mass * PARAMS.gravity, 0.0, 0.0], (T, 1))
    dx = np.array([0.01, 0.01, 0.01, 0.05, 0.05, 0.05, 0.0, 0.02, 0.02, 0.0, 0.5, 0.5, 0.2])
    return t, x, u, dx


def _run(nmpc: StandIn, cfg: ExactConfig, phase: PhaseMap | None = None) -> tuple[Any, int]:
    import rtmpc.expert.montecarlo as montecarlo

    t, x, u, dx = _demo()
    ref = SimpleNamespace(duration=float(t[-1]))
    orig = montecarlo._nmpc_for
    montecarlo._nmpc_for = lambda *a: nmpc  # type: ignore[assignment]
    try:
        return exact_dataset(ref, None, PARAMS, t, x, u, dx, DT, U_SET, SCALE,  # type: ignore[arg-type]
                             cfg, SerialExecutor(), phase=phase)
    finally:
        montecarlo._nmpc_for = orig


def test_every_draw_is_labelled_by_the_nmpc_at_it_warm_from_the_nominal() -> None:
    t, x, u, _ = _demo()
    nmpc = StandIn(x)
    data, solves = _run(nmpc, ExactConfig(samples_per_step=4, scale=2.0, seed=3))
    assert solves == T * (1 + 4) == len(nmpc.log)
    assert data.size == T + T * 4 and data.meta["failed"] == 0
    # demonstration pairs first, then the draws, each labelled by the law at its own state
    pairs = demo_dataset(t, x, u, x, DT, U_SET, SCALE)
    np.testing.assert_array_equal(data.X[:T], pairs.X)
    draws_x = np.array(_states(x))
    ref_rows = demo_dataset(np.repeat(t, 4), draws_x,
                            np.array([nmpc.law(s, tk) for s, tk in
                                      zip(draws_x, np.repeat(t, 4), strict=True)]),
                            x, DT, U_SET, SCALE)
    np.testing.assert_allclose(data.Y[T:], ref_rows.Y, rtol=0, atol=1e-12)
    assert np.ptp(data.Y[T:, 0]) > 0.0  # the draws' labels differ from the nominal's
    # each step: the nominal state solved first, warm from the previous step's nominal, then
    # every draw warm-started from that step's nominal solution, not from the draw before it
    last_nominal = None
    for (_, at_nominal, warm), sol in zip(nmpc.log, nmpc.returned, strict=True):
        assert warm is last_nominal
        if at_nominal:
            last_nominal = sol
    assert sum(at for _, at, _ in nmpc.log) == T


def _states(x: np.ndarray) -> list[np.ndarray]:
    """Re-draw the states exactly as exact_dataset does (same seed and split)."""
    from rtmpc.imitation import sample_tube_states

    _, _, _, dx = _demo()
    rng = np.random.default_rng(3)
    a = sample_tube_states(x, dx, 2, rng)
    b = sample_tube_states(x, 2.0 * dx, 2, rng)
    xs = np.concatenate((a, b), axis=1)
    xs[:, :, 6:10] /= np.linalg.norm(xs[:, :, 6:10], axis=2, keepdims=True)
    return list(xs.reshape(-1, 13))


def test_failed_solves_are_dropped_and_counted() -> None:
    _, x, _, _ = _demo()
    data, solves = _run(StandIn(x, fail_above=0.025), ExactConfig(samples_per_step=3))
    assert solves == T * 4
    assert 0 < data.meta["failed"] < T * 3
    assert data.size == T + T * 3 - data.meta["failed"]
    assert np.all(data.X[T:, 0] <= 0.025)


def test_with_a_phase_map_only_steps_of_distinct_network_time_are_labelled() -> None:
    t = DT * np.arange(T)
    phase = PhaseMap(start=0.02, period=0.03, repeats=3)  # steps 4-9 repeat at 10-15, 16-21
    steps = labelled_steps(t, DT, phase)
    np.testing.assert_array_equal(steps, np.r_[0:10, 22:T])
    np.testing.assert_array_equal(labelled_steps(t, DT, None), np.arange(T))
    _, x, _, _ = _demo()
    data, solves = _run(StandIn(x), ExactConfig(samples_per_step=2), phase)
    assert solves == steps.size * 3
    assert set(np.unique(data.step[T:])) == set(steps.tolist())


def test_bad_configs_are_refused() -> None:
    with pytest.raises(ValueError, match="samples_per_step >= 1"):
        ExactConfig(samples_per_step=0)
    with pytest.raises(ValueError, match="scale >= 1"):
        ExactConfig(scale=0.5)
