"""Demonstrations and the Monte-Carlo tube: plant, recording, seeding, executors, violations."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from robot_model import load_robot_params, rk4_step
from rtmpc.expert import (
    DisturbanceSet,
    KktSensitivity,
    ModelPlant,
    Nmpc,
    TubeResult,
    build_tube,
    deviations,
    hover_point_reference,
    lateral_move_reference,
    load_nmpc_config,
    load_tube_config,
    run_demonstration,
)
from rtmpc.problem import StateSet, default_sets
from rtmpc.workspace import SerialExecutor, get_executor

PARAMS = load_robot_params()
W = DisturbanceSet(force_max=(4e-4, 4e-4, 4e-4), force_sigma=(2e-3, 2e-3, 2e-3),
                   torque_max=(7e-6, 7e-6, 4e-9), torque_sigma=(3.5e-5, 3.5e-5, 2e-8))


@pytest.fixture(scope="module")
def nmpc() -> Nmpc:
    return Nmpc(load_nmpc_config(), PARAMS)


def test_random_walk_stays_in_w_and_moves() -> None:
    rng = np.random.default_rng(0)
    w = W.sample_start(rng)
    hi = np.concatenate((W.force_max, W.torque_max))
    seen = []
    for _ in range(4000):
        w = W.walk(w, 0.005, rng)
        assert np.all(np.abs(w) <= hi * (1 + 1e-12))
        seen.append(w)
    span = np.ptp(np.array(seen), axis=0)
    assert np.all(span > 0.5 * hi)  # explores the box, not stuck at a wall
    zero = DisturbanceSet()
    assert zero.is_zero
    np.testing.assert_array_equal(zero.walk(np.zeros(6), 0.005, rng), np.zeros(6))


def test_model_plant_is_the_nominal_model_and_has_a_floor() -> None:
    plant = ModelPlant(PARAMS)
    x0 = hover_point_reference(PARAMS, 0.1).x[0]
    x = plant.reset(x0, np.random.default_rng(1))
    u = np.array([1.1 * PARAMS.weight, 1e-6, -2e-6])
    np.testing.assert_array_equal(plant.step(u, 0.005), rk4_step(x, u, 0.005, PARAMS))
    ground = x0.copy()
    ground[2] = 0.0
    plant.reset(ground, np.random.default_rng(1))
    xs = plant.step(np.zeros(3), 0.005)  # no thrust: it stays on the floor, at rest
    assert xs[2] == 0.0 and np.all(xs[3:6] == 0.0)


def test_mapping_vertices_are_the_sixteen_corners_of_the_box() -> None:
    w = DisturbanceSet(mapping_error=0.33)
    corners = np.array([w.mapping_vertex(i) for i in range(16)])
    assert len({tuple(c) for c in corners}) == 16
    np.testing.assert_array_equal(np.abs(corners), 0.33)
    np.testing.assert_array_equal(w.mapping_vertex(16), w.mapping_vertex(0))
    np.testing.assert_array_equal(w.mapping_vertex(1), [-0.33, 0.33, 0.33, 0.33])
    with pytest.raises(ValueError):
        DisturbanceSet(mapping_error=-0.1)
    with pytest.raises(ValueError):
        DisturbanceSet(mapping_error=1.0)


def test_model_plant_delivers_the_mis_calibrated_modules_wrench() -> None:
    from robot_model import allocate_unit_forces

    x0 = hover_point_reference(PARAMS, 0.1).x[0]
    u = np.array([PARAMS.weight, 2e-6, -1e-6])
    same = ModelPlant(PARAMS, lift_error=np.zeros(4))
    same.reset(x0, np.random.default_rng(1))
    np.testing.assert_allclose(same.step(u, 0.005), rk4_step(x0, u, 0.005, PARAMS),
                               rtol=0, atol=1e-15)
    e = np.array([0.33, -0.33, 0.20, -0.10])  # the mapping_error_33 scenario's modules
    plant = ModelPlant(PARAMS, lift_error=e)
    f = allocate_unit_forces(u, PARAMS.arm_x, PARAMS.arm_y)
    lx, ly = PARAMS.arm_x, PARAMS.arm_y
    expect = np.array([np.sum(f * (1 + e)),
                       lx * (-f[0] * (1 + e[0]) + f[1] * (1 + e[1]) + f[2] * (1 + e[2])
                             - f[3] * (1 + e[3])),
                       ly * (-f[0] * (1 + e[0]) - f[1] * (1 + e[1]) + f[2] * (1 + e[2])
                             + f[3] * (1 + e[3]))])
    np.testing.assert_allclose(plant.delivered(u), expect, rtol=1e-12)
    # at hover thrust the roll bias is l_x m g / 4 (-e1 + e2 + e3 - e4): -1.0e-5 N m here
    bias = plant.delivered(np.array([PARAMS.weight, 0.0, 0.0]))[1]
    assert bias == pytest.approx(lx * PARAMS.weight / 4 * (-0.33 - 0.33 + 0.20 + 0.10))
    plant.reset(x0, np.random.default_rng(1))
    np.testing.assert_allclose(plant.step(u, 0.005), rk4_step(x0, expect, 0.005, PARAMS),
                               rtol=0, atol=1e-15)
    with pytest.raises(ValueError):
        ModelPlant(PARAMS, lift_error=np.array([0.1, 0.1, 0.1]))


def _flipping_plant(w: DisturbanceSet, seed: int) -> ModelPlant:
    """A model plant hovering at 0.5 m, about to roll through a flip at 40 rad/s."""
    plant = ModelPlant(PARAMS, w)
    x0 = hover_point_reference(PARAMS, 0.1).x[0].copy()
    x0[2] = 0.5
    x0[10] = 40.0
    plant.reset(x0, np.random.default_rng(seed))
    return plant


def test_a_completed_flip_wraps_the_tether_with_the_set_probability() -> None:
    hover = np.array([PARAMS.weight, 0.0, 0.0])
    always = DisturbanceSet(wrap_probability=1.0)
    plant = _flipping_plant(always, 3)
    assert not plant.wrapped and plant.wraps == []
    flipped_at = None
    while plant.t < 0.5 and not plant.wraps:
        x = plant.step(hover, 0.005)
        if flipped_at is None and 1.0 - 2.0 * (x[7] ** 2 + x[8] ** 2) < -0.5:
            flipped_at = plant.t
    assert flipped_at is not None and plant.wraps, "one roll at 40 rad/s completes a flip"
    t, module, duration = plant.wraps[0]
    assert t > flipped_at and plant.wrapped and 0 <= module < 4 and duration > 0.0
    # while wrapped the module loses 15 % of its lift, the edge pull is a horizontal torque
    from robot_model import allocate_unit_forces, forces_to_wrench

    f = allocate_unit_forces(hover, PARAMS.arm_x, PARAMS.arm_y)
    f[module] *= 1.0 - always.wrap_lift_loss
    np.testing.assert_allclose(plant.delivered(hover),
                               forces_to_wrench(f, PARAMS.arm_x, PARAMS.arm_y), rtol=1e-12)
    tau = plant.wrench[3:]
    assert np.linalg.norm(tau) == pytest.approx(always.wrap_torque) and tau[2] == 0.0
    while plant.wrapped:
        plant.step(hover, 0.005)
    assert plant.t >= t + duration - 1e-9
    np.testing.assert_array_equal(plant.delivered(hover), hover)
    np.testing.assert_array_equal(plant.wrench, np.zeros(6))
    # the same flip without wraps in W: no event, and the random stream is untouched
    plain = _flipping_plant(DisturbanceSet(), 3)
    for _ in range(100):
        plain.step(hover, 0.005)
    fresh = np.random.default_rng(3)
    DisturbanceSet().sample_start(fresh)  # the draws reset() makes
    assert plain.wraps == [] and plain._rng.random() == fresh.random()
    # over many flips the share that wraps is the probability
    hits = 0
    for seed in range(200):
        p = _flipping_plant(DisturbanceSet(wrap_probability=0.3), seed)
        while p.t < 0.25:  # the flip completes at ~0.2 s
            p.step(hover, 0.005)
        hits += len(p.wraps)
    assert 0.2 < hits / 200 < 0.4
    for bad in ({"wrap_probability": 1.5}, {"wrap_probability": -0.1},
                {"wrap_duration": 0.0}, {"wrap_lift_loss": 1.0}, {"wrap_torque": -1e-6}):
        with pytest.raises(ValueError):
            DisturbanceSet(**bad)  # type: ignore[arg-type]


@pytest.mark.parametrize(("traj", "option", "field", "value", "bad"),
                         [("flip", "wraps", "wrap_probability", 0.4, 2.0),
                          ("saccade", "snags", "snag_rate", 1.0, -1.0)])
def test_events_in_w_name_their_own_tube_with_at_least_16_rollouts(
        traj: str, option: str, field: str, value: float, bad: float) -> None:
    """Tether wraps and snags in W: a tube of their own hash, at least 16 rollouts."""
    from rtmpc.expert import SNAG_ROLLOUTS, WRAP_ROLLOUTS, tube_digest, tube_settings

    assert WRAP_ROLLOUTS == SNAG_ROLLOUTS == 16
    ref, plain = tube_settings(traj, rollouts=3)
    _, with_events = tube_settings(traj, rollouts=3, **{option: value})
    assert plain.rollouts == 3 and with_events.rollouts == 16
    assert getattr(plain.disturbance, field) == 0.0
    assert getattr(with_events.disturbance, field) == value
    assert (tube_digest(ref, 16, 0, None, **{option: value}) != tube_digest(ref, 16, 0, None)
            == tube_digest(ref, 16, 0, None, **{option: 0.0}))
    with pytest.raises(SystemExit, match=option):
        tube_settings(traj, **{option: bad})


def _still_and(w: DisturbanceSet) -> tuple[TubeResult, TubeResult]:
    """Two-rollout 0.1 s tubes about a 30 cm hover, no disturbance and no start spread: the
    plain one (all zero) and the one with W = w about the same nominal."""
    ref = hover_point_reference(PARAMS, 0.3)
    still = replace(load_tube_config(), disturbance=DisturbanceSet(), x0_position=0.0,
                    x0_tilt=0.0)
    nmpc_cfg = load_nmpc_config()
    plain = build_tube(nmpc_cfg, still, PARAMS, ref, SerialExecutor(), duration=0.1,
                       rollouts=2)
    other = build_tube(nmpc_cfg, replace(still, disturbance=w), PARAMS, ref, SerialExecutor(),
                       duration=0.1, rollouts=2, nominal=plain.nominal)
    return plain, other


def test_a_calibration_error_in_w_widens_the_tube() -> None:
    plain, r = _still_and(DisturbanceSet(mapping_error=0.2))
    np.testing.assert_allclose(plain.dxp, 0.0, atol=1e-12)
    # corner 0 (+20 % on every module) climbs, corner 1 (module 1 at -20 %) also rolls
    assert r.per_rollout_dxp[0, 2] > 1e-4 and r.per_rollout_dxp[0, 5] > 1e-3
    assert r.per_rollout_dxp[1, 9] > 10 * r.per_rollout_dxp[0, 9] + 1e-3


def test_demonstration_records_states_inputs_and_sensitivities(nmpc: Nmpc) -> None:
    ref = hover_point_reference(PARAMS, 0.2)
    x0 = ref.x[0].copy()
    x0[0] += 0.01
    plant = ModelPlant(PARAMS)
    sens = KktSensitivity(nmpc.problem, nmpc.cfg.active_tol)
    demo = run_demonstration(nmpc, ref, plant, np.random.default_rng(0), x0=x0,
                             sensitivity=sens, duration=0.1)
    assert demo.x_mpc.shape == (20, 13) and demo.u_mpc.shape == (20, 3)
    assert demo.K.shape == (20, 3, 13) and np.all(np.isfinite(demo.K))
    assert demo.failures == 0 and np.all(demo.iterations > 0)
    # lockstep: each recorded state is the plant's response to the previous input
    for k in range(19):
        np.testing.assert_allclose(demo.x_mpc[k + 1],
                                   rk4_step(demo.x_mpc[k], demo.u_mpc[k], 0.005, PARAMS),
                                   atol=1e-15)
    # the recorded K predicts the next solve's input change to first order
    du_pred = demo.K[0] @ (demo.x_mpc[1] - demo.x_mpc[0])
    du = demo.u_mpc[1] - demo.u_mpc[0]
    assert np.linalg.norm(du - du_pred) < 0.2 * np.linalg.norm(du)
    assert abs(demo.x_mpc[-1, 0] - ref.x[0, 0]) < abs(x0[0] - ref.x[0, 0])


def _tube_cfg(seed: int = 3):
    return replace(load_tube_config(), disturbance=W, seed=seed)


def test_tube_is_reproducible_and_executor_independent() -> None:
    ref = lateral_move_reference(PARAMS, hold=0.1, move=0.3)
    cfg = load_nmpc_config()
    sets = default_sets(PARAMS)
    a = build_tube(cfg, _tube_cfg(), PARAMS, ref, SerialExecutor(), sets=sets, duration=0.2,
                   rollouts=2)
    with get_executor("process:2") as ex:
        b = build_tube(cfg, _tube_cfg(), PARAMS, ref, ex, sets=sets, duration=0.2, rollouts=2)
    np.testing.assert_array_equal(a.per_rollout_dx, b.per_rollout_dx)
    np.testing.assert_array_equal(a.du, b.du)
    c = build_tube(cfg, _tube_cfg(seed=4), PARAMS, ref, SerialExecutor(), sets=sets,
                   duration=0.2, rollouts=2, nominal=a.nominal)
    assert not np.array_equal(a.per_rollout_dx, c.per_rollout_dx)
    # the tube bounds every rollout, is positive where W acts and holds no violations here
    assert np.all(a.per_rollout_dxp <= a.dxp) and np.all(a.dxp[:6] > 0)
    assert not a.violations and not a.nominal_violations and a.solver_failures == 0
    assert a.dxp.shape == (12,) and a.dx.shape == (13,) and a.du.shape == (3,)


def test_tube_on_a_local_dask_cluster_is_the_serial_one() -> None:
    """`--executor dask:N` starts a LocalCluster of N worker processes: the same tube."""
    ref = lateral_move_reference(PARAMS, hold=0.1, move=0.3)
    tubes = []
    for spec in ("serial", "dask:2"):
        with get_executor(spec) as ex:
            tubes.append(build_tube(load_nmpc_config(), _tube_cfg(), PARAMS, ref, ex,
                                    sets=default_sets(PARAMS), duration=0.2, rollouts=2))
            if spec != "serial":
                assert len(ex.client.scheduler_info()["workers"]) == 2  # type: ignore
    np.testing.assert_array_equal(tubes[0].per_rollout_dx, tubes[1].per_rollout_dx)
    np.testing.assert_array_equal(tubes[0].du, tubes[1].du)
    for bad in ("dask:0", "dask:x", "process:0"):
        with pytest.raises(ValueError, match=":N with N >= 1"):
            get_executor(bad)


def test_no_disturbance_no_spread_gives_a_zero_tube() -> None:
    ref = hover_point_reference(PARAMS, 0.2)
    cfg = replace(load_tube_config(), disturbance=DisturbanceSet(), x0_position=0.0,
                  x0_tilt=0.0)
    r = build_tube(load_nmpc_config(), cfg, PARAMS, ref, SerialExecutor(), duration=0.05,
                   rollouts=1)
    np.testing.assert_allclose(r.dxp, 0.0, atol=1e-12)


def test_violations_of_x_mpc_are_reported() -> None:
    ref = lateral_move_reference(PARAMS, hold=0.05, move=0.3)
    sets = default_sets(PARAMS)
    slow = replace(sets, x_mpc=StateSet("X_mpc", (-1.0, -1.0, 0.0), (1.0, 1.0, 1.0), 0.2,
                                        50.0))
    r = build_tube(load_nmpc_config(), _tube_cfg(), PARAMS, ref, SerialExecutor(), sets=slow,
                   duration=0.25, rollouts=1)
    assert any("speed" in m for m in r.nominal_violations)
    assert any("speed" in m and i == 0 for i, m in r.violations)


def test_deviations_ignore_the_quaternion_sign() -> None:
    x = np.tile(hover_point_reference(PARAMS, 0.01).x[0], (3, 1))
    xf = x.copy()
    xf[:, 6:10] *= -1.0
    dx, dxp, _ = deviations(xf, np.zeros((3, 3)), x, np.zeros((3, 3)))
    np.testing.assert_allclose(dx, 0.0, atol=1e-15)
    np.testing.assert_allclose(dxp, 0.0, atol=1e-7)


def test_expert_and_tube_commands_write_run_folders(tmp_path) -> None:
    import argparse
    import json

    from protocol import save_reference
    from rtmpc.commands import expert, tube

    ref_path = tmp_path / "hover_point.npz"
    save_reference(ref_path, hover_point_reference(PARAMS, 0.2))
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(required=True)
    expert.register(sub)
    tube.register(sub)
    a = ap.parse_args(["expert", str(ref_path), "--duration", "0.05", "--seed", "7",
                       "--out", str(tmp_path / "runs")])
    assert a.func(a) == 0
    (run,) = (tmp_path / "runs").glob("expert-hover_point-*-s7")
    s = json.loads((run / "summary.json").read_text())
    assert s["steps"] == 10 and s["solver_failures"] == 0 and s["k_missing"] == 0
    with np.load(run / "demo.npz") as z:
        assert z["K"].shape == (10, 3, 13)
    a = ap.parse_args(["tube", str(ref_path), "--duration", "0.05", "--rollouts", "1",
                       "--executor", "serial", "--out", str(tmp_path / "runs")])
    assert a.func(a) == 0
    (run,) = (tmp_path / "runs").glob("tube-hover_point-*-s0")
    t = json.loads((run / "tube.json").read_text())
    assert t["rollouts"] == 1 and not t["violations"]


def test_tube_settings_carry_the_mapping_error_into_w_and_the_hash() -> None:
    from rtmpc.expert import tube_digest, tube_settings

    ref = hover_point_reference(PARAMS, 0.2)
    same, plain = tube_settings(ref)
    assert same is ref and plain.disturbance.mapping_error == 0.0
    _, mis = tube_settings(ref, rollouts=16, mapping_error=0.15)
    assert mis.disturbance.mapping_error == 0.15 and mis.rollouts == 16
    assert mis.disturbance.force_max == plain.disturbance.force_max
    # with a calibration error every corner of the box is flown: at least 16 rollouts
    assert tube_settings(ref, rollouts=3, mapping_error=0.15)[1].rollouts == 16
    assert tube_settings(ref, rollouts=3)[1].rollouts == 3
    assert tube_digest(ref, 16, 0, None, mapping_error=0.0) == tube_digest(ref, 16, 0, None)
    assert tube_digest(ref, 16, 0, None, mapping_error=0.15) != tube_digest(ref, 16, 0, None)
    with pytest.raises(SystemExit):
        tube_settings(ref, mapping_error=1.0)


def test_a_rig_model_is_the_training_rig_the_emulator_draws() -> None:
    from hil.seeds import TRAINING_RIGS
    from plant_emulator import load_scenario
    from rtmpc.expert.family import rig_model

    s = load_scenario("nominal", rig_seed=TRAINING_RIGS[3])
    r = rig_model(3)
    assert r.rig_seed == TRAINING_RIGS[3]
    assert (r.mass_scale, r.inertia_scale, r.arm_scale) == (
        s.plant.mass_scale, s.plant.inertia_scale, s.plant.arm_scale)
    assert r.lift_error == tuple(s.actuator.mapping_error)
    p = r.params(PARAMS)
    assert p.mass == pytest.approx(PARAMS.mass * s.plant.mass_scale)
    assert p.inertia[0] == pytest.approx(PARAMS.inertia[0] * s.plant.inertia_scale)
    assert len({rig_model(k).mass_scale for k in range(4)}) == 4  # the rigs differ
    with pytest.raises(ValueError, match="training rigs"):
        rig_model(len(TRAINING_RIGS))


def test_a_family_tube_flies_each_rig_and_holds_its_offsets() -> None:
    from rtmpc.expert import tube_digest, tube_settings
    from rtmpc.expert.family import rig_model

    ref = hover_point_reference(PARAMS, 0.3)
    plain, r = _still_and(DisturbanceSet(rig_family=2))
    np.testing.assert_allclose(plain.dxp, 0.0, atol=1e-12)
    # rollout i flies rig i: a heavier or lighter body with its own calibration moves off
    # the hover point, each rig its own way
    for i in range(2):
        rig = rig_model(i)
        assert rig.mass_scale != 1.0 and any(e != 0.0 for e in rig.lift_error)
        assert np.max(r.per_rollout_dxp[i, 0:6]) > 1e-4
    assert not np.allclose(r.per_rollout_dxp[0], r.per_rollout_dxp[1])
    # two rollouts per rig at least, and the family in the run folder's hash
    assert tube_settings(ref, rollouts=3, family=8)[1].rollouts == 16
    assert tube_settings(ref, rollouts=3, family=8)[1].disturbance.rig_family == 8
    assert tube_digest(ref, 16, 0, None, family=8) != tube_digest(ref, 16, 0, None)
    assert tube_digest(ref, 16, 0, None, family=0) == tube_digest(ref, 16, 0, None)
    with pytest.raises(ValueError, match="not both"):
        DisturbanceSet(rig_family=2, mapping_error=0.1)


def test_snags_in_w_pull_towards_the_anchor_at_the_set_rate() -> None:
    from plant_emulator import load_scenario
    from rtmpc.expert import SNAG_ANCHOR, SNAG_DURATION, SNAG_FORCE

    te = load_scenario("nominal").tether  # the tube's snags are the emulator's
    assert (SNAG_FORCE, SNAG_DURATION) == (te.snag_force, te.snag_duration)
    assert SNAG_ANCHOR == tuple(te.anchor)
    hover = np.array([PARAMS.weight, 0.0, 0.0])
    x0 = hover_point_reference(PARAMS, 0.1).x[0].copy()
    x0[2] = 0.3
    w = DisturbanceSet(snag_rate=5.0)
    plant = ModelPlant(PARAMS, w, ground=False)
    plant.reset(x0, np.random.default_rng(4))
    pulls = []
    while plant.t < 20.0:
        plant.step(hover, 0.005)
        if plant.snagged:
            pulls.append((plant.wrench[:3], plant.x[0:3].copy()))
    starts = [s[0] for s in plant.snags]
    assert 60 < len(starts) < 140, "about 5 per second over 20 s"
    assert np.all(np.diff(starts) > 0.0)
    forces = np.array([s[1] for s in plant.snags])
    assert np.all((forces >= 0.5 * SNAG_FORCE) & (forces <= SNAG_FORCE))
    assert 0.5 * SNAG_DURATION < np.mean([s[2] for s in plant.snags]) < 2.0 * SNAG_DURATION
    assert pulls, "some snag holds at a step's end"
    for f, p in pulls[:20]:
        r = np.asarray(SNAG_ANCHOR) - p
        np.testing.assert_allclose(f / np.linalg.norm(f), r / np.linalg.norm(r), atol=1e-12)
        assert 0.5 * SNAG_FORCE <= np.linalg.norm(f) <= SNAG_FORCE
    # without snags in W: no event, the random stream untouched, no pull
    plain = ModelPlant(PARAMS, DisturbanceSet(), ground=False)
    plain.reset(x0, np.random.default_rng(4))
    for _ in range(200):
        plain.step(hover, 0.005)
    fresh = np.random.default_rng(4)
    DisturbanceSet().sample_start(fresh)
    assert plain.snags == [] and plain._rng.random() == fresh.random()
    np.testing.assert_array_equal(plain.wrench, np.zeros(6))
    for bad in ({"snag_rate": -1.0}, {"snag_force": -1e-3}, {"snag_duration": 0.0}):
        with pytest.raises(ValueError):
            DisturbanceSet(**bad)  # type: ignore[arg-type]
