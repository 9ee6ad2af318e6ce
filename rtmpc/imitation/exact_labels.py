"""NMPC-labelled sampling: tube draws labelled by the NMPC itself, not by its tangent.

The sampling augmentation (rtmpc.augment) labels a state x drawn in the tube around the
demonstration with the tangential predictor clip(u_mpc + K (x - x_mpc), U_mpc). Its error
grows with the square of the offset (rtmpc.label_check: at the tube's edge through a flip the
thrust label misses the NMPC by 56-78 % of the feedback), and the states a policy reaches on a
rig lie beyond that edge. Here every draw is labelled by a full NMPC solve at it instead,
warm-started from the NMPC's own solution at the demonstration state of the same step (so each
draw starts from the expert's branch at that time, not from a neighbouring draw's). The price
is one solve per draw (about 20-30 ms each on this machine) where the augmentation spends
none; the draws are therefore few per step, spread over a box `scale` x the tube, and with a
phase map only the steps whose network time input is not shared with an earlier step are
labelled (the later repeats of a block have the same inputs and the same NMPC law).

Draws: half of each step's in the tube, half in the box `scale` x as wide (scale > 1; all in
the tube when 1), tilt-only attitudes, as the augmentation draws them
(rtmpc.augment.draw_states). Failed solves are dropped (their count is reported).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Executor, as_completed
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from protocol import PhaseMap, ReferenceArtifact
from robot_model import RobotParams
from rtmpc.expert import NmpcConfig, montecarlo
from rtmpc.imitation.augment import AugmentConfig, Dataset, demo_dataset, draw_states

CHUNK_STEPS = 40
"""Demonstration steps per task: consecutive steps chain their nominal warm starts."""


@dataclass(frozen=True)
class ExactConfig:
    """samples_per_step: NMPC-labelled draws per labelled step; scale: the wide box, in tube
    widths (>= 1); seed: of the draws."""

    samples_per_step: int = 20
    scale: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.samples_per_step < 1 or not self.scale >= 1.0:
            raise ValueError(f"exact labels: samples_per_step >= 1 and scale >= 1, got "
                             f"{self.samples_per_step}, {self.scale}")


@dataclass(frozen=True)
class ExactTask:
    """One chunk of steps: t (n,) s, x_nominal (n, 13) the demonstration's states, draws
    (n, N, 13) the states to label."""

    index: int
    nmpc_cfg: NmpcConfig
    params: RobotParams
    u_set: tuple[np.ndarray, np.ndarray]
    ref: ReferenceArtifact
    t: np.ndarray
    x_nominal: np.ndarray
    draws: np.ndarray


@dataclass(frozen=True)
class ExactResult:
    """u (n, N, 3) the NMPC's first input at each draw (N), ok (n, N) solve succeeded,
    solves: spent (the nominal re-solves included)."""

    index: int
    u: np.ndarray
    ok: np.ndarray
    solves: int


def label_chunk(task: ExactTask) -> ExactResult:
    """Solve the NMPC at every draw of the chunk (a task for an executor)."""
    nmpc = montecarlo._nmpc_for(task.nmpc_cfg, task.params, task.u_set)
    nmpc.reset()
    n, m = task.draws.shape[:2]
    u = np.zeros((n, m, 3))
    ok = np.zeros((n, m), dtype=bool)
    solves = 0
    nominal = None
    for k in range(n):
        tk = float(min(task.t[k], task.ref.duration))
        nmpc.warm_from(nominal)
        sol = nmpc.solve(task.x_nominal[k], tk, task.ref)
        solves += 1
        nominal = sol if sol.stats.success else None
        for j in range(m):
            nmpc.warm_from(nominal)
            d = nmpc.solve(task.draws[k, j], tk, task.ref)
            solves += 1
            u[k, j] = d.u0
            ok[k, j] = d.stats.success
    return ExactResult(task.index, u, ok, solves)


def labelled_steps(t: np.ndarray, dt: float, phase: PhaseMap | None) -> np.ndarray:
    """Indices of the steps t (T,) (every dt s) whose network time input no earlier step has:
    all of them without a phase map, else the first of each mapped time."""
    if phase is None:
        return np.arange(t.size)
    _, first = np.unique(np.round(phase.array(np.asarray(t, dtype=float)) / dt).astype(int),
                         return_index=True)
    return np.sort(first)


def exact_dataset(ref: ReferenceArtifact, nmpc_cfg: NmpcConfig, params: RobotParams,
                  t: np.ndarray, x_mpc: np.ndarray, u_mpc: np.ndarray, dx: np.ndarray,
                  dt: float, u_set: tuple[np.ndarray, np.ndarray], u_scale: np.ndarray,
                  cfg: ExactConfig, executor: Executor, *, x_nominal: np.ndarray | None = None,
                  phase: PhaseMap | None = None, meta: dict[str, Any] | None = None,
                  progress: Callable[[int], None] | None = None) -> tuple[Dataset, int]:
    """The demonstration's pairs (every step) and NMPC-labelled draws around the labelled
    steps (`labelled_steps`), in network conventions, with the expert solves spent.
    t (T,), x_mpc (T, 13), u_mpc (T, 3): the demonstration every dt s; dx (13,): tube
    half-widths; x_nominal (T, 13): the trajectory the artifact carries (default x_mpc);
    progress(solves) is called as chunks finish."""
    xn = x_mpc if x_nominal is None else x_nominal
    steps = labelled_steps(t, dt, phase)
    n = cfg.samples_per_step
    xs = draw_states(x_mpc[steps], dx, AugmentConfig(samples_per_step=n, wide_scale=cfg.scale),
                     np.random.default_rng(cfg.seed))
    tasks = [ExactTask(i, nmpc_cfg, params, u_set, ref, t[steps[a:a + CHUNK_STEPS]],
                       x_mpc[steps[a:a + CHUNK_STEPS]], xs[a:a + CHUNK_STEPS])
             for i, a in enumerate(range(0, steps.size, CHUNK_STEPS))]
    futures = [executor.submit(label_chunk, tk) for tk in tasks]
    for f in as_completed(futures):
        if progress is not None:
            progress(f.result().solves)
    results = sorted((f.result() for f in futures), key=lambda r: r.index)
    u = np.concatenate([r.u for r in results])
    ok = np.concatenate([r.ok for r in results])
    solves = sum(r.solves for r in results)
    srow = np.repeat(steps, n)
    good = ok.reshape(-1)
    draws = demo_dataset(t[srow[good]], xs.reshape(-1, 13)[good], u.reshape(-1, 3)[good], xn,
                         dt, u_set, u_scale)
    pairs = demo_dataset(t, x_mpc, u_mpc, xn, dt, u_set, u_scale)
    info = {"kind": "nmpc-labelled", "exact": asdict(cfg), "steps": int(t.size),
            "labelled_steps": int(steps.size), "draws": int(ok.size),
            "failed": int(ok.size - good.sum()), "solves": int(solves),
            "rows": int(pairs.size + draws.size), **(meta or {})}
    return Dataset.concat([pairs, draws], info), int(solves)
