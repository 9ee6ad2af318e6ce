"""Held-out separation (hil.seeds): no evaluation path reaches a rig or seed training saw."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hil.seeds import (
    HELDOUT_RIGS,
    HELDOUT_SEEDS,
    TRAINING_RIGS,
    TRAINING_SEEDS,
    SeedLeak,
    check_heldout,
    check_training,
    heldout_flights,
)
from hil.sweep import sweep_items
from protocol import REPO, load_policy, load_reference
from rtmpc.budgets import BUDGETS
from rtmpc.chain import dagger_base_seed, selection_seeds
from rtmpc.evaluation import expert_envelope
from rtmpc.evaluation.heldout import LIBRARY_EXPERIMENTS, check_records, fly_job, plan_jobs
from rtmpc.imitation import BcConfig, DaggerConfig
from rtmpc.imitation.dagger import dagger, rollout_seeds


def test_training_and_heldout_sets_are_disjoint() -> None:
    assert not set(TRAINING_RIGS) & set(HELDOUT_RIGS)
    assert not set(TRAINING_SEEDS) & set(HELDOUT_SEEDS)


@pytest.mark.parametrize("rig, seed", [(None, 100_000), (0, 100_000), (999, 100_000),
                                       (1000, 0), (1000, 99_999), (2000, 100_000)])
def test_check_heldout_refuses_every_training_rig_and_seed(rig: int | None, seed: int) -> None:
    with pytest.raises(SeedLeak):
        check_heldout(rig, seed)


def test_check_training_refuses_heldout_rigs_and_seeds() -> None:
    check_training([None, 0, 999], [0, 500, 99_999])
    with pytest.raises(SeedLeak):
        check_training([1000], [0])
    with pytest.raises(SeedLeak):
        check_training([None], [100_000])


def test_heldout_flights_are_held_out_and_each_rig_has_its_own_seed() -> None:
    fl = heldout_flights(20)
    assert len({f.rig_seed for f in fl}) == 20 and len({f.seed for f in fl}) == 20
    for f in fl:
        check_heldout(f.rig_seed, f.seed)
    with pytest.raises(ValueError):
        heldout_flights(10, first=len(HELDOUT_RIGS) - 5)


def test_every_planned_heldout_flight_is_held_out() -> None:
    jobs = plan_jobs(LIBRARY_EXPERIMENTS, rigs=20, expert_rigs=5)
    assert {j.experiment for j in jobs} == {e for e, _, _ in LIBRARY_EXPERIMENTS}
    for j in jobs:
        check_heldout(j.rig_seed, j.seed)
    expert = [j for j in jobs if j.controller == "expert"]
    assert len(expert) == 5 * len(LIBRARY_EXPERIMENTS)


def test_a_heldout_flight_on_a_training_rig_is_refused_before_it_flies() -> None:
    job = plan_jobs([("saccade", "saccade", "nominal")], rigs=1, controllers=["nn"])[0]
    for bad in (replace(job, rig_seed=3), replace(job, seed=7)):
        with pytest.raises(SeedLeak):
            fly_job(bad)


def test_records_flown_on_a_training_seed_are_refused() -> None:
    job = plan_jobs([("saccade", "saccade", "nominal")], rigs=1, controllers=["nn"])[0]
    good = {"job": {"rig_seed": job.rig_seed, "seed": job.seed}}
    check_records([good])
    with pytest.raises(SeedLeak):
        check_records([good, {"job": {"rig_seed": job.rig_seed, "seed": 12}}])


def test_every_repeat_of_the_sweeps_heldout_group_flies_a_heldout_rig_and_seed() -> None:
    items = [it for it in sweep_items(5, ("nn", "baseline")) if it.group == "heldout"]
    assert len(items) >= 6
    for it in items:
        assert it.exp.rig_seed is not None and it.exp.repeats >= 20
        for k in range(it.exp.repeats):  # hil.run: repeat k flies rig + k and seed + k
            check_heldout(it.exp.rig_seed + k, it.exp.seed + k)
    others = [it for it in sweep_items(5, ("nn", "baseline")) if it.group != "heldout"]
    assert all(it.exp.rig_seed is None for it in others)


def test_training_paths_refuse_heldout_seeds_before_they_fly() -> None:
    ref = load_reference(REPO / "references" / "saccade.npz")
    art = load_policy(REPO / "policies" / "saccade.npz")
    with pytest.raises(SeedLeak):  # the monitor's expert envelope
        expert_envelope(ref, art, [HELDOUT_SEEDS[0]])
    with pytest.raises(SeedLeak):  # the policy selection's flights
        selection_seeds(3, seed=HELDOUT_SEEDS[0])
    cfg = DaggerConfig(seed=HELDOUT_SEEDS[0] - 1)
    with pytest.raises(SeedLeak):  # DAgger rollouts: refused before the first one flies
        dagger(ref, None, None, lambda _w: art, ref.x, (ref.u, ref.u), np.ones(3), cfg,
               BcConfig())


def test_the_shipped_training_budgets_fly_training_seeds_only() -> None:
    for b in BUDGETS.values():
        for seed in range(4):  # `rtmpc train --seed` of the shipped policies is 0 or 1
            selection_seeds(b.select_seeds, seed)
            dcfg = DaggerConfig(iterations=b.dagger_iterations, rollouts=b.dagger_rollouts,
                                seed=dagger_base_seed(seed))
            check_training([None], rollout_seeds(dcfg))
