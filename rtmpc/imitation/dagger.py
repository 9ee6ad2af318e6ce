"""DAgger fine-tuning (Methods, "Imitation learning of neural network controller").

Iteration i: fly the current policy in lockstep (rtmpc.evaluate.fly: server core with the UKF
in the loop against the emulator core, the scenario's disturbances drawn from a fresh seed per
rollout, tube monitor off so the policy's own state distribution is visited to the end), take
the true states every 0.005 s of trajectory time while TRACKING, relabel them with the NMPC
(one full solve per state, sequential along the rollout so each solve is warm-started from
the previous), and fine-tune the policy on all DAgger demonstrations so far (the augmented
initial set is discarded, as the paper, unless keep_initial), keeping the normalisation.
Every intermediate policy is kept; selection is the caller's (rtmpc.train).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from hil.evaluate import fly
from hil.lockstep import DEFAULT_CONFIG
from hil.seeds import check_training
from protocol import PhaseMap, PolicyArtifact, ReferenceArtifact
from rtmpc.expert import SensitivityError
from rtmpc.imitation.augment import (
    AugmentConfig,
    Dataset,
    augment,
    body_x_axes,
    demo_dataset,
    yaw_free,
)
from rtmpc.imitation.bc import BcConfig, FitResult, Weights, fit
from rtmpc.imitation.gated import Gate
from rtmpc.imitation.periodic import phased


@dataclass(frozen=True)
class DaggerConfig:
    """iterations: DAgger demonstrations (paper: typically 10, deployed after 3-6).
    epochs / patience: fine-tuning (fewer than the initial phase). scenario: of the rollouts;
    seed: base of the rollout seeds (rollout i uses seed + i). dt: relabel step (s).
    lr, lr_final: Adam step of the fine-tuning, decayed exponentially (smaller than the
    initial phase's: the dataset is small and the policy already close).
    samples_per_step: when > 0, each relabelled rollout is itself a demonstration for the
    sampling augmentation: its NMPC solves also give K, and that many states per visited state
    are drawn in the tube around it and labelled u + K (x - x_visited) (the initial augmented
    set stays discarded). 0: the visited states alone. rollouts: rollouts per iteration, each
    with its own disturbance seed (seed + i + 1000 r for the r-th) and each relabelled: one
    rollout is one DAgger demonstration (the paper's), more give each fine-tuning the states
    of several disturbance draws instead of one. gate: when > 0, the rollouts are expert-gated
    (rtmpc.gated): the NMPC takes over while the state is outside gate x the policy's tube and
    hands back inside gate_release x that (the expert's solves there count as spent).
    keep_initial: fine-tune on the initial (augmented) set too, beside every DAgger
    demonstration so far (Ross et al.'s aggregation; the paper discards it: False).
    align: relabel each visited state turned about its body z onto the expert's body x-axis
    (rtmpc.augment.yaw_free), the state the network sees, instead of the state itself: the
    NMPC regulates yaw (its reference has one), the network cannot see yaw (the frame
    alignment removes it), so a label taken at a yawed state holds a yaw correction that no
    network input explains.
    rigs: training rigs of the scenario's family (hil.seeds) the rollouts fly in turn, rollout
    r of iteration i on rigs[((i - 1) * rollouts + r) % len(rigs)]. Empty: the rig as written."""

    iterations: int = 6
    epochs: int = 100
    patience: int = 20
    scenario: str = "nominal"
    seed: int = 1000
    dt: float = 0.005
    tube_in_rollouts: bool = False
    lr: float = 1e-3
    lr_final: float = 1e-4
    samples_per_step: int = 0
    rollouts: int = 1
    gate: float = 0.0
    gate_release: float = 0.5
    keep_initial: bool = False
    rigs: tuple[int, ...] = ()
    config: str | None = None
    """The server configuration the rollouts fly (None: configs/emulator.toml's)."""
    align: bool = False
    body_inputs: bool = False

    def __post_init__(self) -> None:
        if self.align and self.body_inputs:
            raise ValueError("align (relabel at the yaw the network sees) needs an aligned "
                             "network: not with body_inputs")
        if self.gate < 0.0:
            raise ValueError(f"gate must be >= 0 (0: no gate), got {self.gate}")
        if not 0.0 < self.gate_release <= 1.0:
            raise ValueError(f"gate_release must be in (0, 1], got {self.gate_release}")


@dataclass(frozen=True)
class Relabelled:
    """Visited states x (M, 13) at trajectory times t (M,) and the NMPC's u (M, 3);
    ok (M,) solve succeeded; solves: NMPC solves spent; K (M, 3, 13) the sensitivities
    du0/dx0 (NaN where not computed) or None."""

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    ok: np.ndarray
    solves: int
    K: np.ndarray | None = None


@dataclass
class DaggerStep:
    index: int
    weights: Weights
    fit: FitResult
    rollout_metrics: dict[str, Any]
    samples: int
    solves: int


@dataclass
class DaggerResult:
    steps: list[DaggerStep] = field(default_factory=list)

    @property
    def solves(self) -> int:
        return sum(s.solves for s in self.steps)


def relabel(nmpc: Any, ref: ReferenceArtifact, t: np.ndarray, x: np.ndarray,
            progress: Callable[[int], None] | None = None,
            sensitivity: Callable[[Any], Any] | None = None) -> Relabelled:
    """Solve the NMPC at every (t_k, x_k), in order (warm starts chain along the rollout);
    with `sensitivity` (rtmpc.sensitivity.KktSensitivity) also K at each successful solve."""
    nmpc.reset()
    u = np.zeros((t.size, 3))
    ok = np.zeros(t.size, dtype=bool)
    K = None if sensitivity is None else np.full((t.size, 3, 13), np.nan)
    for k in range(t.size):
        xk = x[k].copy()
        xk[6:10] /= np.linalg.norm(xk[6:10])
        sol = nmpc.solve(xk, float(min(t[k], ref.duration)), ref)
        ok[k] = sol.stats.success
        u[k] = sol.u0
        if K is not None and sensitivity is not None and ok[k]:
            try:
                K[k] = sensitivity(sol).K
            except SensitivityError:
                pass  # that state contributes its own pair only
        if progress is not None:
            progress(k)
    return Relabelled(t=t, x=x, u=u, ok=ok, solves=int(t.size), K=K)


def rollout_seed(cfg: DaggerConfig, i: int, r: int) -> int:
    """Emulator seed of rollout r of DAgger iteration i (1-based)."""
    return cfg.seed + i + 1000 * r


def rollout_rig(cfg: DaggerConfig, i: int, r: int) -> int | None:
    """Rig seed of rollout r of DAgger iteration i (None: the rig as written)."""
    if not cfg.rigs:
        return None
    return cfg.rigs[((i - 1) * max(1, cfg.rollouts) + r) % len(cfg.rigs)]


def rollout_seeds(cfg: DaggerConfig) -> list[int]:
    """Every emulator seed the rollouts of `cfg` fly (training seeds, hil.seeds)."""
    return [rollout_seed(cfg, i, r) for i in range(1, cfg.iterations + 1)
            for r in range(max(1, cfg.rollouts))]


def dagger(ref: ReferenceArtifact, nmpc: Any, init: Weights,
           artifact: Callable[[Weights], PolicyArtifact], x_nominal: np.ndarray,
           u_set: tuple[np.ndarray, np.ndarray], u_scale: np.ndarray, cfg: DaggerConfig,
           bc_cfg: BcConfig, *, on_step: Callable[[DaggerStep], None] | None = None,
           log: Callable[[str], None] = print, progress: bool = True,
           tube_dx: np.ndarray | None = None,
           sensitivity: Callable[[Any], Any] | None = None,
           phase: PhaseMap | None = None,
           initial: Dataset | None = None) -> DaggerResult:
    """Run cfg.iterations DAgger iterations from `init`; artifact(w) builds a flyable policy.
    cfg.samples_per_step > 0 needs tube_dx (13,), the sampling box, and `sensitivity`;
    phase: the time map of the policy's input (the artifacts carry it), applied to the rows;
    initial: the initial set, which cfg.keep_initial needs."""
    if cfg.samples_per_step > 0 and (tube_dx is None or sensitivity is None):
        raise ValueError("DAgger with sampling augmentation needs tube_dx and sensitivity")
    if cfg.keep_initial and initial is None:
        raise ValueError("DAgger with keep_initial needs the initial set")

    check_training([None, *cfg.rigs], rollout_seeds(cfg))
    out = DaggerResult()
    cur = init
    parts: list[Dataset] = []
    ft = replace(bc_cfg, epochs=cfg.epochs, patience=cfg.patience, lr=cfg.lr,
                 lr_final=cfg.lr_final)
    for i in range(1, cfg.iterations + 1):
        metrics: list[dict[str, Any]] = []
        solves = rows = added = 0
        for r in range(max(1, cfg.rollouts)):
            seed = rollout_seed(cfg, i, r)
            rig = rollout_rig(cfg, i, r)
            art = artifact(cur)
            make = (Gate(nmpc, ref, art, cfg.gate, release=cfg.gate_release)
                    if cfg.gate > 0 else None)
            f = fly(ref, policy=art, controller=make, scenario=cfg.scenario, seed=seed,
                    tube=cfg.tube_in_rollouts, rig_seed=rig,
                    config=DEFAULT_CONFIG if cfg.config is None else Path(cfg.config))
            gate_note = ""
            if make is not None and make.made:
                g = make.made[-1]
                solves += g.expert.solves
                f.metrics["expert_share"] = g.expert_share
                gate_note = (f", expert {100 * g.expert_share:.0f} % of the ticks in "
                             f"{g.handovers} take-overs ({g.expert.solves} solves)")
            metrics.append(f.metrics)
            t, x = f.tracking_samples(cfg.dt, ref.duration)
            if t.size == 0:
                log(f"dagger {i}: rollout {r} (seed {seed}) never tracked")
                continue
            if cfg.align:
                k = np.clip(np.round(t / cfg.dt).astype(int), 0, x_nominal.shape[0] - 1)
                x = yaw_free(x, body_x_axes(x_nominal[k, 6:10]))
            with tqdm(total=t.size, desc=f"dagger {i}.{r} relabel", unit="solve", leave=False,
                      disable=not progress) as bar:
                lab = relabel(nmpc, ref, t, x, progress=lambda _k: bar.update(1),
                              sensitivity=sensitivity if cfg.samples_per_step > 0 else None)
            d = _demonstration(lab, cfg, x_nominal, u_set, u_scale, tube_dx,
                               {"dagger_iteration": i, "rollout_seed": seed,
                                "rollout_rig": rig}, seed)
            # rows of different demonstrations are distinct validation groups
            parts.append(Dataset(d.X, d.Y, d.step + 100_000 * (i + 1000 * r), d.meta))
            solves += lab.solves
            rows += d.size
            added += 1
            m = f.metrics
            log(f"dagger {i}.{r}: rollout of the previous policy rms "
                f"{m.get('rms_position_cm', 0):.2f} cm, success {m.get('success')}, crash "
                f"{m.get('crash')}; {lab.solves} solves ({int((~lab.ok).sum())} failed)"
                f"{gate_note}")
        if not added:
            log(f"dagger {i}: no rollout tracked; stopping")
            break
        data = Dataset.concat([initial, *parts] if cfg.keep_initial and initial is not None
                              else parts)
        res = fit(phased(data.X, phase), data.Y, data.step, replace(ft, seed=bc_cfg.seed + i),
                  init=cur, progress=f"dagger {i} fine-tune" if progress else False)
        cur = res.weights
        step = DaggerStep(i, cur, res, _mean_metrics(metrics), rows, solves)
        out.steps.append(step)
        log(f"dagger {i}: {solves} solves, {data.size} rows, val {res.val_loss:.2e} after "
            f"{res.epochs} epochs")
        if on_step is not None:
            on_step(step)
    return out


def _demonstration(lab: Relabelled, cfg: DaggerConfig, x_nominal: np.ndarray,
                   u_set: tuple[np.ndarray, np.ndarray], u_scale: np.ndarray,
                   tube_dx: np.ndarray | None, meta: dict[str, Any], seed: int) -> Dataset:
    """One relabelled rollout as training rows: its pairs, or (cfg.samples_per_step > 0)
    its pairs augmented in the tube around each visited state with that state's K."""
    if cfg.samples_per_step > 0 and lab.K is not None and tube_dx is not None:
        good = lab.ok
        idx = np.clip(np.round(lab.t[good] / cfg.dt).astype(int), 0, x_nominal.shape[0] - 1)
        return augment(lab.t[good], lab.x[good], lab.u[good], lab.K[good], tube_dx, u_set,
                       u_scale, AugmentConfig(samples_per_step=cfg.samples_per_step, seed=seed),
                       x_nominal=x_nominal[idx], meta=meta, aligned=not cfg.body_inputs)
    return demo_dataset(lab.t[lab.ok], lab.x[lab.ok], lab.u[lab.ok], x_nominal, cfg.dt, u_set,
                        u_scale, meta=meta, aligned=not cfg.body_inputs)


def _mean_metrics(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The rollouts' metrics of one iteration: the first run's keys, RMS position averaged,
    success / crash over all (one rollout: that rollout's metrics unchanged)."""
    if len(runs) == 1:
        return runs[0]
    out = dict(runs[0])
    rms = [float(m["rms_position_cm"]) for m in runs if m.get("rms_position_cm") is not None]
    out["rms_position_cm"] = float(np.mean(rms)) if rms else None
    out["success"] = all(bool(m.get("success")) for m in runs)
    out["crash"] = any(bool(m.get("crash")) for m in runs)
    out["rollouts"] = runs
    return out
