"""The whole imitation chain at a reduced budget, on the first 1.2 s of the saccade (liftoff):
expert demonstration, tube, augmentation, BC, one DAgger iteration, selection, export."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flight_server.control import PolicyRuntime
from protocol import REPO, ReferenceArtifact, load_policy, load_reference, save_policy
from rtmpc.artifact import DXP_FLOOR, base_half_widths, monitor_half_widths, monitor_margins
from rtmpc.chain import BUDGETS, bc_schedule, expert_demo, get_tube, policy_file, score, train
from rtmpc.imitation import Dataset, Weights
from rtmpc.workspace import SerialExecutor


def head_reference(n: int = 241) -> ReferenceArtifact:
    ref = load_reference(REPO / "references" / "saccade.npz")
    return ReferenceArtifact(name="saccade_head", dt=ref.dt, t=ref.t[:n], x=ref.x[:n],
                             u=ref.u[:n], segments=((0.6, 0.2 * (n - 1) / 40),), plane="xz")


def test_score_orders_success_then_error() -> None:
    rows = [{"success": False, "rms_position_cm": 0.1},
            {"success": True, "rms_position_cm": 0.5},
            {"success": True, "rms_position_cm": 0.4},
            {"success": True, "rms_position_cm": float("nan")}]
    assert min(range(4), key=lambda i: score(rows[i])) == 2


def test_policy_file_names() -> None:
    assert policy_file(Path("p"), "saccade", 128) == Path("p/saccade.npz")
    assert policy_file(Path("p"), "saccade", 8) == Path("p/saccade_h8.npz")


@pytest.mark.timeout(400)
def test_reduced_chain_end_to_end(tmp_path: Path) -> None:
    ref = head_reference()
    logs: list[str] = []
    rep = train(ref, hidden=16, budget="quick", executor=SerialExecutor(),
                out=tmp_path / "policies", runs=tmp_path / "runs", threads=1, progress=False,
                log=logs.append)
    b = BUDGETS["quick"]
    # artifacts: the exported policy and every intermediate one, all loadable by the server
    assert rep.policy_path == tmp_path / "policies" / "saccade_head_h16.npz"
    art = load_policy(rep.policy_path)
    assert art.name == "saccade_head" and art.hidden == 16
    assert art.t.size == ref.t.size - 1 and art.dt == pytest.approx(0.005)
    prov = art.provenance
    assert prov["config_hash"] and prov["seed"] == 0 and "torch" in prov["versions"]
    assert prov["expert_solves_total"] == rep.expert_solves
    for i in range(b.dagger_iterations + 1):
        assert load_policy(rep.run_dir / f"policy_{i}.npz").hidden == 16
    # the selected one is the best candidate by the selection's own figures
    assert rep.selected == min(range(len(rep.candidates)),
                               key=lambda i: score(rep.candidates[i]))
    # solves: one demonstration, then one relabelled rollout per DAgger iteration
    solves = [c["expert_solves"] for c in rep.candidates]
    assert solves[0] == ref.t.size - 1
    assert len(solves) == b.dagger_iterations + 1 and all(np.diff(solves) > 0)
    data = Dataset.load(rep.run_dir / "dataset.npz")
    assert data.meta["seed"] == 0 and data.meta["config_hash"] == prov["config_hash"]
    assert data.size == (ref.t.size - 1) * (1 + b.samples_per_step)
    report = json.loads((rep.run_dir / "report.json").read_text())
    assert report["selected"] == rep.selected
    # the server's runtime flies it: finite output at the start state
    rt = PolicyRuntime(art)
    u = rt(ref.x[0, 0:3], ref.x[0, 3:6], ref.x[0, 6:10], ref.x[0, 10:13], 0.0)
    assert np.all(np.isfinite(u))
    # caches: a second run reuses the demonstration and the tube
    from robot_model import load_robot_params

    logs.clear()
    demo, _ = expert_demo(ref, load_robot_params(), None, tmp_path / "runs", 0, logs.append)
    tube = get_tube(ref, None, demo, b.tube_rollouts, None, tmp_path / "runs", 0, logs.append)
    assert logs[0].startswith("expert demonstration: cached") and logs[1].startswith("tube: cached")
    np.testing.assert_allclose(monitor_half_widths(tube["dxp"], art.xp_mpc, 0.005), art.dxp)
    assert np.all(art.dxp >= DXP_FLOOR) and np.all(art.dxp > tube["dxp"])
    np.testing.assert_allclose(demo.x_mpc[:, 0:6], art.x_mpc[:, 0:6])
    # two expert-gated DAgger demonstrations per iteration: both rollouts relabelled, their
    # solves and the gate's own (the NMPC flying where the policy left its tube) summed
    logs.clear()
    b2 = replace(b, dagger_rollouts=2, dagger_gate=1.0, name="quick+r2+g100")
    rep2 = train(ref, hidden=16, budget=b2, executor=SerialExecutor(),
                 out=tmp_path / "policies2", runs=tmp_path / "runs", threads=1,
                 progress=False, log=logs.append)
    pat = r"dagger 1\.[01]: .*; (\d+) solves .*take-overs \((\d+) solves\)"
    per_rollout = [(int(m.group(1)), int(m.group(2))) for line in logs
                   if (m := re.match(pat, line))]
    assert len(per_rollout) == 2 and all(n > 0 for n, _ in per_rollout)
    s2 = [c["expert_solves"] for c in rep2.candidates]
    assert s2[1] - s2[0] == sum(n + g for n, g in per_rollout)
    assert load_policy(rep2.policy_path).provenance["budget"] == "quick+r2+g100"
    # NMPC-labelled draws instead of the augmentation: one solve per draw plus one per step
    # (the nominal warm start), all counted before the first candidate; cached for a rerun
    b3 = replace(b, exact_samples=2, exact_scale=2.0, dagger_iterations=0,
                 name="quick+i0+x2+z20")
    rep3 = train(ref, hidden=16, budget=b3, executor=SerialExecutor(),
                 out=tmp_path / "policies3", runs=tmp_path / "runs", threads=1,
                 progress=False, log=logs.append)
    steps = ref.t.size - 1
    d3 = Dataset.load(rep3.run_dir / "dataset.npz")
    assert d3.meta["kind"] == "nmpc-labelled" and d3.meta["solves"] == steps * 3
    assert d3.size == steps + steps * 2 - d3.meta["failed"]
    assert d3.meta["failed"] < steps // 10
    assert [c["expert_solves"] for c in rep3.candidates] == [steps + steps * 3]
    logs.clear()
    train(ref, hidden=16, budget=b3, executor=SerialExecutor(), out=tmp_path / "policies3",
          runs=tmp_path / "runs", threads=1, progress=False, log=logs.append)
    assert any(line.startswith("nmpc-labelled draws: cached") for line in logs)
    # a network that sees the yaw: the same draws (same seed) in body conventions, exported
    # as a version 3 artifact the server's runtime feeds body inputs
    b4 = replace(b, body_inputs=1, name="quick+b1")
    rep4 = train(ref, hidden=16, budget=b4, executor=SerialExecutor(),
                 out=tmp_path / "policies4", runs=tmp_path / "runs", threads=1,
                 progress=False, log=logs.append)
    art4 = load_policy(rep4.policy_path)
    assert art4.aligned is False and art.aligned is True
    assert PolicyRuntime(art4).body_inputs and not PolicyRuntime(art).body_inputs
    d_al, d_body = data, Dataset.load(rep4.run_dir / "dataset.npz")
    assert d_body.size == d_al.size
    np.testing.assert_allclose(d_body.X[:, 0:6], d_al.X[:, 0:6])
    np.testing.assert_allclose(d_body.X[:, 13], d_al.X[:, 13])
    # the draws' yaw is in the body inputs: aligning them onto the nominal's heading gives the
    # aligned dataset's inputs exactly, and it does change them
    from flight_server.control import align, same_hemisphere
    from rtmpc.imitation import body_x_axes

    xn = demo.x_mpc[d_body.step]
    q_nn, w_nn, _ = align(d_body.X[:, 6:10], d_body.X[:, 10:13], body_x_axes(xn[:, 6:10]))
    np.testing.assert_allclose(same_hemisphere(q_nn, xn[:, 6:10]), d_al.X[:, 6:10],
                               atol=1e-9)
    np.testing.assert_allclose(w_nn, d_al.X[:, 10:13], atol=1e-9)
    assert np.abs(d_body.X[:, 6:13] - d_al.X[:, 6:13]).max() > 1e-3
    # a residual network: every candidate (BC and the DAgger fine-tunings) is taken about the
    # artifact's own nominal, and the runtime flies it as such
    b5 = replace(b, residual=1, name="quick+u1")
    rep5 = train(ref, hidden=16, budget=b5, executor=SerialExecutor(),
                 out=tmp_path / "policies5", runs=tmp_path / "runs", threads=1,
                 progress=False, log=logs.append)
    cands = sorted(rep5.run_dir.glob("policy_*.npz"))
    assert len(cands) == 1 + b.dagger_iterations
    for c in [*cands, rep5.policy_path]:
        a5 = load_policy(c)
        assert a5.residual and a5.provenance["budget"] == "quick+u1"
        w5 = Weights.from_artifact(a5)
        assert w5.norm.nominal is not None
        np.testing.assert_array_equal(w5.norm.nominal, a5.nominal_table)
    assert not art.residual
    # an anchored network: the candidates carry the expert's K, their nominal is the
    # tangential predictor's table, and the anchor is refused where K does not apply
    b6 = replace(b, anchored=1, name="quick+n1")
    rep6 = train(ref, hidden=16, budget=b6, executor=SerialExecutor(),
                 out=tmp_path / "policies6", runs=tmp_path / "runs", threads=1,
                 progress=False, log=logs.append)
    for c in [*sorted(rep6.run_dir.glob("policy_*.npz")), rep6.policy_path]:
        a6 = load_policy(c)
        assert a6.residual and a6.anchored and a6.k_mpc is not None
        assert np.abs(a6.k_mpc).max() > 0.0
        w6 = Weights.from_artifact(a6)
        assert w6.norm.nominal is not None and w6.norm.nominal.shape[1] == 61
        np.testing.assert_array_equal(w6.norm.nominal, a6.nominal_table)
    with pytest.raises(ValueError, match="anchored"):
        train(ref, hidden=16, budget=replace(b6, canonical_q=1), executor=SerialExecutor(),
              out=tmp_path / "policies7", runs=tmp_path / "runs", threads=1,
              progress=False, log=logs.append)


RIG_TOML = """extends = "nominal"
name = "synthetic_rig"
description = "an identified rig of known parameters (rtmpc train --rig)"

[plant]
mass_scale = 1.03
inertia_scale = 1.05

[actuator]
mapping_error = [0.04, -0.03, 0.02, -0.01]
"""


def write_rig(tmp_path: Path) -> Path:
    """A small identified rig, outside configs/scenarios/ as `rtmpc identify` writes it."""
    p = tmp_path / "rig" / "synthetic_rig.toml"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(RIG_TOML)
    return p


def test_without_a_rig_the_run_hashes_are_unchanged(tmp_path: Path) -> None:
    from rtmpc.chain import ATTITUDE_DRAWS, budget_key, train_options
    from rtmpc.expert import tube_digest
    from rtmpc.expert.family import load_rig_file

    b = BUDGETS["full"]
    old = {"hidden": 128, "budget": budget_key(b), "activation": "tanh", "seed": 0,
           "duration": None, "attitude_draws": ATTITUDE_DRAWS}
    assert train_options(128, b, "tanh", 0, None) == old
    rig = load_rig_file(write_rig(tmp_path))
    assert train_options(128, b, "tanh", 0, None, rig) == {**old, "rig": rig.digest}
    ref = head_reference()
    assert tube_digest(ref, 2, 0, None, rig_digest="") == tube_digest(ref, 2, 0, None)
    assert tube_digest(ref, 2, 0, None, rig_digest=rig.digest) != tube_digest(ref, 2, 0, None)
    # the digest is the file's content: another mass is another rig
    other = tmp_path / "other.toml"
    other.write_text(RIG_TOML.replace("1.03", "1.02"))
    assert load_rig_file(other).digest != rig.digest


def test_a_slow_rig_trains_with_the_servers_prediction(tmp_path: Path) -> None:
    """A rig whose actuator delay asks for step 4's prediction (docs/bringup.md): every
    training flight flies a server config with its [core] settings, and they enter the run
    hash; a rig like nominal's flies the server as configured."""
    from hil.lockstep import DEFAULT_CONFIG
    from protocol import load_toml
    from rtmpc.chain import rig_server_config, rig_server_core, train_options
    from rtmpc.expert.family import load_rig_file

    nominal_like = load_rig_file(write_rig(tmp_path))
    assert rig_server_core(nominal_like) == {}
    assert rig_server_config(rig_server_core(nominal_like), tmp_path / "a") == DEFAULT_CONFIG
    slow_path = tmp_path / "rig" / "slow_rig.toml"
    slow_path.write_text(RIG_TOML.replace("[actuator]\n", "[actuator]\ndelay = 0.0133\n"))
    slow = load_rig_file(slow_path)
    core = rig_server_core(slow)
    assert core == {"actuation_delay_ms": 13.8, "predict_ahead_ms": 10.8}
    cfg = rig_server_config(core, tmp_path / "b")
    assert cfg != DEFAULT_CONFIG and load_toml(cfg)["core"]["predict_ahead_ms"] == 10.8
    from flight_server.core import build_core
    assert build_core(cfg).cfg.predict_ahead == pytest.approx(0.0108)
    b = BUDGETS["full"]
    assert train_options(128, b, "tanh", 0, None, slow)["server_core"] == core
    assert "server_core" not in train_options(128, b, "tanh", 0, None, nominal_like)


def test_the_tube_plant_of_an_identified_rig(tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """The rollouts' model plant: the rig's lift errors (a calibration corner added to them),
    or with a family a member of the rig file's own family, its body from robot.toml."""
    import rtmpc.expert.montecarlo as mc
    from robot_model import load_robot_params
    from rtmpc.expert import DisturbanceSet, load_nmpc_config, load_tube_config
    from rtmpc.expert.family import load_rig_file, rig_model

    rig = load_rig_file(write_rig(tmp_path))
    robot = load_robot_params()
    params = rig.model.params(robot)
    assert params.mass == pytest.approx(1.03 * robot.mass)
    assert params.inertia[0] == pytest.approx(1.05 * robot.inertia[0])
    assert rig.model.lift_error == (0.04, -0.03, 0.02, -0.01) and rig.model.rig_seed is None
    seen: list[tuple[float, np.ndarray]] = []

    class Made(Exception):
        pass

    def plant(p: object, w: object, lift_error: np.ndarray | None = None) -> None:
        seen.append((p.mass, np.asarray(lift_error)))  # type: ignore[attr-defined]
        raise Made

    monkeypatch.setattr(mc, "ModelPlant", plant)
    monkeypatch.setattr(mc, "_nmpc_for", lambda *_a: None)
    ref = head_reference()
    base = replace(load_tube_config(), rig=rig.path)
    for w in (DisturbanceSet(), DisturbanceSet(mapping_error=0.1),
              DisturbanceSet(rig_family=2)):
        task = mc.RolloutTask(index=1, seed=np.random.SeedSequence(0),
                              nmpc_cfg=load_nmpc_config(), params=params, ref=ref,
                              tube_cfg=replace(base, disturbance=w), u_set=None,
                              x_nominal=ref.x, u_nominal=ref.u, sets=None)
        with pytest.raises(Made):
            mc.run_rollout(task)
    (m0, e0), (m1, e1), (m2, e2) = seen
    assert m0 == m1 == params.mass
    np.testing.assert_allclose(e0, rig.model.lift_error)
    corner = DisturbanceSet(mapping_error=0.1).mapping_vertex(1)  # [-0.1, 0.1, 0.1, 0.1]
    np.testing.assert_allclose(e1, np.add(rig.model.lift_error, corner))
    member = rig_model(1, rig.path)  # rollout 1 of a 2-rig family: training rig 1
    assert m2 == pytest.approx(robot.mass * member.mass_scale) and m2 != params.mass
    np.testing.assert_allclose(e2, member.lift_error)
    assert abs(member.mass_scale - 1.03) <= 0.05  # drawn around the rig, not nominal


@pytest.mark.timeout(400)
def test_the_quick_chain_trains_for_an_identified_rig(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """`rtmpc train --rig`: the expert's model is the rig's, the tube's plant flies its
    family, every training flight flies its scenario, its digest is in the provenance."""
    import rtmpc.chain as chain
    import rtmpc.expert.montecarlo as mc
    import rtmpc.imitation.dagger as dagger_mod
    from robot_model import load_robot_params
    from rtmpc.expert.family import load_rig_file, rig_model

    path = write_rig(tmp_path)
    rig = load_rig_file(path)
    robot = load_robot_params()
    experts: list[object] = []
    rollouts: list[object] = []
    flown: list[tuple[str, str]] = []
    configs: list[object] = []
    real_nmpc, real_for, real_fly, real_eval = (chain.Nmpc, mc._nmpc_for, dagger_mod.fly,
                                                chain.evaluate_policy)

    def nmpc(cfg: object, params: object, u_set: object = None) -> object:
        experts.append(params)
        return real_nmpc(cfg, params, u_set)

    def nmpc_for(cfg: object, params: object, u_set: object) -> object:
        rollouts.append(params)
        return real_for(cfg, params, u_set)

    def fly(*a: object, **k: object) -> object:
        flown.append(("dagger", str(k["scenario"])))
        configs.append(k["config"])
        return real_fly(*a, **k)

    def evaluate(*a: object, **k: object) -> object:
        flown.append(("selection", str(k["scenario"])))
        configs.append(k["config"])
        return real_eval(*a, **k)

    def envelope(ref: object, art: object, seeds: list[int], scenario: str = "nominal",
                 rig_seeds: object = None, params: object = None,
                 log: object = None, config: object = None) -> np.ndarray:
        flown.append(("envelope", scenario))
        configs.append(config)
        assert getattr(params, "mass", None) == pytest.approx(1.03 * load_robot_params().mass)
        return np.zeros((len(seeds), 12))

    monkeypatch.setattr(chain, "Nmpc", nmpc)
    monkeypatch.setattr(mc, "_nmpc_for", nmpc_for)
    monkeypatch.setattr(dagger_mod, "fly", fly)
    monkeypatch.setattr(chain, "evaluate_policy", evaluate)
    monkeypatch.setattr(chain, "expert_excursions", envelope)
    b = replace(BUDGETS["quick"], tube_family=1, envelope_seeds=1, name="quick+q1")
    rep = train(head_reference(), hidden=16, budget=b, executor=SerialExecutor(),
                out=tmp_path / "policies", runs=tmp_path / "runs", threads=1, progress=False,
                log=lambda _s: None, rig=path)
    # the expert's model (NMPC, demonstration, tube centre, labels): the rig's body
    want = rig.model.params(robot)
    assert experts and all(p == want for p in experts)
    assert want.mass == pytest.approx(1.03 * robot.mass)
    assert want.inertia == pytest.approx(tuple(1.05 * i for i in robot.inertia))
    # the tube's rollouts: the expert's NMPC, flying training rig 0 of the rig file's family
    assert len(rollouts) == 2 and all(p == want for p in rollouts)
    tube = json.loads(next((tmp_path / "runs").glob("tube-*/tube.json")).read_text())
    assert tube["rig"] == {"file": rig.path, "sha256": rig.digest} and tube["rig_family"] == 1
    assert rig_model(0, rig.path).mass_scale != 1.03
    # every training flight flew the rig's scenario
    kinds = {k for k, _ in flown}
    assert kinds == {"dagger", "selection", "envelope"}
    assert all(sc == rig.path for _, sc in flown) and Path(rig.path) == path.resolve()
    assert rep.scenario == rig.path
    # a loop like nominal's (the rig's delay is nominal's): the server as configured
    from hil.lockstep import DEFAULT_CONFIG
    assert configs and all(c == DEFAULT_CONFIG for c in configs)
    # the provenance: the rig file's digest and the expert model it gave
    prov = load_policy(rep.policy_path).provenance
    assert prov["rig"]["sha256"] == rig.digest and prov["rig"]["file"] == rig.path
    assert prov["rig"]["mass_kg"] == pytest.approx(want.mass)
    assert prov["rig"]["inertia_kg_m2"] == pytest.approx(list(want.inertia))
    assert prov["rig"]["lift_error"] == [0.04, -0.03, 0.02, -0.01]
    # and in the run folder's hash: not the rig as written's folder
    ref = head_reference()
    assert chain.config_hash(ref, chain.train_options(16, b, "tanh", 0, None, rig)) in str(
        rep.run_dir)
    assert chain.config_hash(ref, chain.train_options(16, b, "tanh", 0, None)) not in str(
        rep.run_dir)


def test_bc_schedule_keeps_gradient_steps_on_long_trajectories() -> None:
    b = BUDGETS["full"]
    assert bc_schedule(b, 98_980) == (b.bc_epochs, b.bc_patience)
    e, p = bc_schedule(b, 672_000)  # the 34 s hover at 100 samples per step
    assert e * 672_000 == pytest.approx(b.bc_epochs * 100_000, rel=0.02)
    assert 10 <= p < b.bc_patience


def test_refresh_monitor_rederives_the_half_widths(tmp_path: Path) -> None:
    import dataclasses

    from protocol import save_policy
    from rtmpc.artifact import LAG
    from rtmpc.evaluation import refresh_monitor

    art = load_policy(REPO / "policies" / "saccade.npz")
    mc = np.asarray(art.provenance["monitor_margins"]["monte_carlo"])
    mm = {k: v for k, v in art.provenance["monitor_margins"].items()
          if k not in ("expert_emulator", "expert_seeds", "expert_excursions",
                       "envelope_scale")}  # the derivation alone
    stale = dataclasses.replace(art, dxp=np.full(12, 7.0),
                                provenance={**art.provenance, "monitor_margins": mm})
    save_policy(tmp_path / "p.npz", stale)
    dxp = refresh_monitor(tmp_path / "p.npz")
    back = load_policy(tmp_path / "p.npz")
    np.testing.assert_allclose(back.dxp, monitor_half_widths(mc, art.xp_mpc, art.dt))
    np.testing.assert_allclose(back.dxp, dxp)
    assert back.provenance["monitor_margins"]["lag_s"] == LAG
    np.testing.assert_allclose(back.weights[0], art.weights[0])  # nothing else changed
    bare = dataclasses.replace(art, provenance={})
    save_policy(tmp_path / "q.npz", bare)
    with pytest.raises(ValueError, match="monte_carlo"):
        refresh_monitor(tmp_path / "q.npz")


def test_relabel_records_sensitivities_where_asked() -> None:
    from types import SimpleNamespace

    from rtmpc.expert import SensitivityError
    from rtmpc.imitation import relabel

    ref = head_reference()

    class FakeNmpc:
        def reset(self) -> None:
            self.calls = 0

        def solve(self, x: np.ndarray, t: float, _ref: object) -> SimpleNamespace:
            self.calls += 1
            ok = self.calls != 2  # the second solve fails
            return SimpleNamespace(stats=SimpleNamespace(success=ok), u0=np.full(3, t))

    def sens(sol: SimpleNamespace) -> SimpleNamespace:
        if sol.u0[0] == 0.02:
            raise SensitivityError("degenerate")
        return SimpleNamespace(K=np.full((3, 13), sol.u0[0]))

    t = np.array([0.0, 0.01, 0.02, 0.03])
    x = np.tile(ref.x[0], (4, 1))
    lab = relabel(FakeNmpc(), ref, t, x, sensitivity=sens)
    assert lab.K is not None and lab.K.shape == (4, 3, 13)
    assert list(lab.ok) == [True, False, True, True]
    assert np.all(lab.K[0] == 0.0) and np.all(np.isnan(lab.K[1])) and np.all(np.isnan(lab.K[2]))
    assert np.all(lab.K[3] == 0.03)
    assert relabel(FakeNmpc(), ref, t, x).K is None


def test_expert_envelope_only_widens_the_monitor_tube(tmp_path: Path) -> None:
    import dataclasses

    from protocol import save_policy
    from rtmpc.evaluation import refresh_monitor

    art = load_policy(REPO / "policies" / "saccade.npz")
    mc = np.asarray(art.provenance["monitor_margins"]["monte_carlo"])
    base = monitor_half_widths(mc, art.xp_mpc, art.dt)
    env = np.zeros(12)
    env[0] = 2.0 * base[0]  # the expert strayed twice the band in x, nowhere else
    np.testing.assert_allclose(monitor_half_widths(mc, art.xp_mpc, art.dt, env)[1:], base[1:])
    assert monitor_half_widths(mc, art.xp_mpc, art.dt, env)[0] == pytest.approx(env[0])
    # a stored envelope survives a refresh that does not measure it anew
    mm = {**{k: v for k, v in art.provenance["monitor_margins"].items()
             if k not in ("expert_excursions", "envelope_scale")},  # an envelope alone
          "expert_emulator": env.tolist(), "expert_seeds": [0]}
    save_policy(tmp_path / "p.npz",
                dataclasses.replace(art, provenance={**art.provenance, "monitor_margins": mm}))
    dxp = refresh_monitor(tmp_path / "p.npz")
    assert dxp[0] == pytest.approx(env[0])
    back = load_policy(tmp_path / "p.npz")
    assert back.provenance["monitor_margins"]["expert_seeds"] == [0]


def test_envelope_scale_is_the_largest_leave_one_flight_out_score() -> None:
    from rtmpc.artifact import envelope_scale

    base = np.full(12, 1.0)
    # inside the base half-widths every flight is held: no scale
    assert envelope_scale(np.full((5, 12), 0.5), base) == 1.0
    # px: the top two flights at 3 and 2 half-widths of the base; left out, the top one is
    # 1.5 times the others' envelope, the second 2/3 of the top's
    e = np.full((4, 12), 0.5)
    e[0, 0], e[1, 0] = 3.0, 2.0
    assert envelope_scale(e, base) == pytest.approx(1.5)
    # a flight left out (NaN row) is no score, and does not hold the others
    e_nan = np.vstack([e, np.full(12, np.nan)])
    assert envelope_scale(e_nan, base) == pytest.approx(1.5)
    # one flight is no leave-one-out: no scale
    assert envelope_scale(e[:1], base) == 1.0
    # the scale multiplies the whole of max(base, envelope)
    mc = np.zeros(12)
    half = monitor_half_widths(mc, None, 0.005, e.max(axis=0), e)
    plain = monitor_half_widths(mc, None, 0.005, e.max(axis=0))
    np.testing.assert_allclose(half, envelope_scale(e, base_half_widths(mc)) * plain)
    # the provenance keeps each flight's row (None: left out) and the scale
    mm = monitor_margins(mc, np.zeros((3, 12)), 0.005, e.max(axis=0), [0] * 5, None, e_nan)
    assert mm["expert_excursions"][4] is None and mm["expert_excursions"][0][0] == 3.0
    assert mm["envelope_scale"] == pytest.approx(
        envelope_scale(e, base_half_widths(mc, np.zeros((3, 12)))))


def test_refresh_monitor_same_flights_flies_the_recorded_ones(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    import rtmpc.evaluation.monitor as monitor
    from rtmpc.cli import main

    asked: list[tuple[list[int], list[int | None] | None]] = []
    rows = np.full((35, 12), 1e-4)
    rows[0, 0], rows[1, 0] = 0.2, 0.1  # px: the top flight twice the next

    def fake(ref: object, art: object, seeds: list[int], scenario: str = "nominal",
             rig_seeds: list[int | None] | None = None, params: object = None,
             log: object = None) -> np.ndarray:
        asked.append((list(seeds), None if rig_seeds is None else list(rig_seeds)))
        return rows[:len(seeds)]

    monkeypatch.setattr(monitor, "expert_excursions", fake)
    shutil.copy(REPO / "policies" / "circle.npz", tmp_path / "p.npz")
    before = load_policy(tmp_path / "p.npz").provenance["monitor_margins"]
    assert main(["refresh-monitor", str(tmp_path / "p.npz"), "--same-flights"]) == 0
    assert asked == [(before["expert_seeds"], before["expert_rigs"])]
    art = load_policy(tmp_path / "p.npz")
    mm = art.provenance["monitor_margins"]
    assert mm["expert_seeds"] == before["expert_seeds"]
    assert mm["expert_rigs"] == before["expert_rigs"]
    assert len(mm["expert_excursions"]) == len(before["expert_seeds"])
    base = base_half_widths(np.asarray(mm["monte_carlo"]), art.xp_mpc, art.dt)
    want = max(1.0, 0.2 / max(base[0], 0.1))
    assert mm["envelope_scale"] == pytest.approx(want)
    np.testing.assert_allclose(art.dxp, want * np.maximum(base, rows.max(axis=0)))
    printed = capsys.readouterr().out
    where = f"seed {before['expert_seeds'][0]}" + (
        "" if before["expert_rigs"][0] is None else f", rig {before['expert_rigs'][0]}")
    assert f"envelope scale {want:.3f} over 35 flights (set by {where} in px)" in printed
    # a re-derivation without flights keeps the stored rows and their scale
    assert main(["refresh-monitor", str(tmp_path / "p.npz")]) == 0
    np.testing.assert_allclose(load_policy(tmp_path / "p.npz").dxp, art.dxp)
    assert len(asked) == 1
    with pytest.raises(SystemExit):
        main(["refresh-monitor", str(tmp_path / "p.npz"), "--same-flights", "--add"])


def test_expert_envelope_leaves_out_a_flight_the_expert_fails(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A failed expert flight's excursions do not widen the monitor's tube; each flight is
    told to the log, and the flights fly the rigs and seeds asked for."""
    from types import SimpleNamespace

    import rtmpc.evaluation.monitor as monitor

    art = load_policy(REPO / "policies" / "saccade.npz")
    x = art.x_mpc
    asked: list[tuple[int, int | None]] = []

    def fake_fly(ref: object, *, seed: int, rig_seed: int | None,
                 **_k: object) -> SimpleNamespace:
        asked.append((seed, rig_seed))
        off = 0.01 if seed == 300 else 1.0  # the failed flight strays a metre
        rows = [{"mode": "TRACKING", "t_traj": float(t), "est_p": xi[0:3] + np.array([off, 0, 0]),
                 "est_v": xi[3:6], "est_q": xi[6:10], "est_omega": xi[10:13]}
                for t, xi in zip(art.t, x, strict=True)]
        ok = seed == 300
        return SimpleNamespace(metrics={"success": ok, "crash": None if ok else "tilted"},
                               result=SimpleNamespace(rows=rows))

    monkeypatch.setattr(monitor, "fly", fake_fly)
    monkeypatch.setattr(monitor, "Nmpc", lambda *_a: None)
    monkeypatch.setattr(monitor, "placeholder_policy", lambda _r: None)
    told: list[str] = []
    env = monitor.expert_envelope(SimpleNamespace(name="saccade"), art, [300, 301],
                                  rig_seeds=[0, 1], log=told.append)
    assert asked == [(300, 0), (301, 1)]
    assert env[0] == pytest.approx(0.01, abs=1e-9)
    assert np.all(env[1:] < 1e-6), env
    assert told == ["expert envelope: seed 300, rig 0, widens px",
                    "expert envelope: seed 301, rig 1 left out, the expert did not complete "
                    "it (tilted)"]


def test_envelope_flights_add_training_rigs_apart_from_the_nominal_ones() -> None:
    from hil.seeds import check_training
    from rtmpc.chain import ENVELOPE_RIG_SEED, envelope_flights

    b = replace(BUDGETS["full"], envelope_rigs=4)
    seeds, rigs = envelope_flights(b)
    assert seeds == [0, 1, 2, *range(ENVELOPE_RIG_SEED, ENVELOPE_RIG_SEED + 4)]
    assert rigs == [None, None, None, 0, 1, 2, 3]
    check_training(rigs, seeds)
    assert envelope_flights(BUDGETS["full"]) == ([0, 1, 2], [None, None, None])
    seeds, rigs = envelope_flights(replace(BUDGETS["full"], rigs=2, envelope_rigs=1))
    assert (seeds, rigs) == ([0, 1, 2, ENVELOPE_RIG_SEED], [0, 1, 0, 0])


def test_command_line_overrides_name_the_budget() -> None:
    import argparse

    from rtmpc.budgets import budget_of
    from rtmpc.commands.train import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    a = parser.parse_args(["train", "saccade", "--hidden", "8", "--bc-epochs", "2000"])
    b = budget_of(a)
    assert b.name == "full+e2000" and b.bc_epochs == 2000
    assert b.dagger_rollouts == BUDGETS["full"].dagger_rollouts
    a = parser.parse_args(["train", "x_shape", "--budget", "library", "--dagger-rollouts", "3",
                           "--dagger-iterations", "3"])
    b = budget_of(a)
    assert (b.name, b.dagger_rollouts, b.dagger_iterations) == ("library+r3+i3", 3, 3)
    assert budget_of(parser.parse_args(["train", "flip"])) is BUDGETS["full"]
    with pytest.raises(SystemExit):
        budget_of(parser.parse_args(["train", "flip", "--dagger-rollouts", "0"]))
    b = budget_of(parser.parse_args(["train", "repeated_saccade", "--budget", "library",
                                     "--tube-mapping-error", "0.33"]))
    assert (b.name, b.tube_mapping_error) == ("library+m33", 0.33)
    for bad in ("-0.1", "1.0"):
        with pytest.raises(SystemExit):
            budget_of(parser.parse_args(["train", "flip", "--tube-mapping-error", bad]))
    b = budget_of(parser.parse_args(["train", "figure8", "--budget", "library",
                                     "--dagger-gate", "1", "--ft-epochs", "200"]))
    assert (b.name, b.dagger_gate, b.ft_epochs) == ("library+g100+f200", 1.0, 200)
    with pytest.raises(SystemExit):
        budget_of(parser.parse_args(["train", "flip", "--dagger-gate", "-1"]))
    b = budget_of(parser.parse_args(["train", "saccade", "--hidden", "16", "--ft-lr", "2e-4"]))
    assert (b.name, b.ft_lr) == ("full+l20", 2e-4)
    with pytest.raises(SystemExit):
        budget_of(parser.parse_args(["train", "saccade", "--ft-lr", "0"]))
    b = budget_of(parser.parse_args(["train", "flips_10", "--budget", "library",
                                     "--bc-epochs", "6000", "--bc-minutes", "45"]))
    assert (b.name, b.bc_epochs, b.bc_max_seconds) == ("library+e6000+t45", 6000, 2700.0)
    b = budget_of(parser.parse_args(["train", "saccade", "--select-seeds", "5",
                                     "--dagger-samples", "20"]))
    assert (b.name, b.select_seeds, b.dagger_samples) == ("full+s5+d20", 5, 20)
    b = budget_of(parser.parse_args(["train", "flips_10", "--budget", "library",
                                     "--canonical-q"]))
    assert (b.name, b.canonical_q) == ("library+c1", 1)
    b = budget_of(parser.parse_args(["train", "flips_10", "--budget", "library",
                                     "--canonical-q", "--phase-time"]))
    assert (b.name, b.canonical_q, b.phase_time) == ("library+c1+p1", 1, 1)
    b = budget_of(parser.parse_args(["train", "flips_10", "--ft-keep-initial"]))
    assert (b.name, b.ft_keep_initial) == ("full+k1", 1)
    b = budget_of(parser.parse_args(["train", "flips_10", "--wide-scale", "2"]))
    assert (b.name, b.wide_scale) == ("full+w20", 2.0)
    b = budget_of(parser.parse_args(["train", "flips_10", "--exact-samples", "40",
                                     "--exact-scale", "2"]))
    assert (b.name, b.exact_samples, b.exact_scale) == ("full+x40+z20", 40, 2.0)
    with pytest.raises(SystemExit):
        budget_of(parser.parse_args(["train", "flips_10", "--exact-scale", "0.5"]))
    b = budget_of(parser.parse_args(["train", "flips_10", "--budget", "library",
                                     "--body-inputs"]))
    assert (b.name, b.body_inputs) == ("library+b1", 1)
    b = budget_of(parser.parse_args(["train", "figure8", "--residual"]))
    assert (b.name, b.residual) == ("full+u1", 1)
    b = budget_of(parser.parse_args(["train", "figure8", "--anchored"]))
    assert (b.name, b.anchored) == ("full+n1", 1)
    with pytest.raises(SystemExit, match="wide-scale"):
        budget_of(parser.parse_args(["train", "flip", "--wide-scale", "0.5"]))
    b = budget_of(parser.parse_args(["train", "flips_10", "--budget", "library",
                                     "--tube-wraps", "0.4"]))
    assert (b.name, b.tube_wraps) == ("library+o40", 0.4)
    for bad in ("-0.1", "1.5"):
        with pytest.raises(SystemExit, match="tube-wraps"):
            budget_of(parser.parse_args(["train", "flips_10", "--tube-wraps", bad]))
    b = budget_of(parser.parse_args(["train", "repeated_saccade", "--budget", "shipped",
                                     "--dagger-snags", "1"]), "repeated_saccade")
    assert (b.name, b.dagger_snags) == ("library+m15+j10", 1.0)
    with pytest.raises(SystemExit, match="dagger-snags"):
        budget_of(parser.parse_args(["train", "flip", "--dagger-snags", "-1"]))
    b = budget_of(parser.parse_args(["train", "saccade", "--tube-snags", "1"]), "saccade")
    assert (b.name, b.tube_snags) == ("full+h10", 1.0)
    b = budget_of(parser.parse_args(["train", "saccade", "--budget", "shipped",
                                     "--tube-snags", "1"]), "saccade")
    assert (b.name, b.tube_snags, b.dagger_snags) == ("full+d20+j20+h10", 1.0, 2.0)
    with pytest.raises(SystemExit, match="tube-snags"):
        budget_of(parser.parse_args(["train", "flip", "--tube-snags", "-1"]))


def test_snag_scenario_raises_only_the_snag_rate(tmp_path: Path) -> None:
    """The DAgger rollouts' scenario with snags is the trained-for scenario with its tether's
    snag rate raised, everything else (the rig family too) inherited; rate 0 is the
    scenario itself."""
    from plant_emulator import load_scenario
    from rtmpc.chain import budget_key, snag_scenario

    assert snag_scenario("nominal", 0.0, tmp_path) == "nominal"
    assert not list(tmp_path.iterdir())
    base = load_scenario("nominal")
    for given in ("nominal", str(REPO / "configs" / "scenarios" / "nominal.toml")):
        sc = load_scenario(snag_scenario(given, 1.5, tmp_path))
        assert sc.tether.snag_rate == 1.5 != base.tether.snag_rate
        assert replace(sc.tether, snag_rate=base.tether.snag_rate) == base.tether
        assert sc.rig == base.rig and sc.plant == base.plant
    # a budget without snags keeps the hash it had before the field existed
    assert "dagger_snags" not in budget_key(BUDGETS["library"])
    assert budget_key(replace(BUDGETS["library"], dagger_snags=1.0))["dagger_snags"] == 1.0
    assert "tube_snags" not in budget_key(BUDGETS["library"])
    assert budget_key(replace(BUDGETS["library"], tube_snags=1.0))["tube_snags"] == 1.0


def test_phase_time_refuses_a_reference_it_cannot_serve(tmp_path: Path) -> None:
    """Before any expert solve: no repeats (the saccade), or flips without the canonical
    quaternion sign (each full turn would negate the network's q between repeats)."""
    with pytest.raises(ValueError, match="repeated blocks"):
        train("saccade", budget=replace(BUDGETS["quick"], phase_time=1), runs=tmp_path,
              out=tmp_path, progress=False, log=lambda _s: None)
    with pytest.raises(ValueError, match="--canonical-q"):
        train("flips_10", budget=replace(BUDGETS["quick"], phase_time=1), runs=tmp_path,
              out=tmp_path, progress=False, log=lambda _s: None)
    # a network that sees the yaw cannot take labels made at the aligned states
    with pytest.raises(ValueError, match="--body-inputs"):
        train("flips_10", budget=replace(BUDGETS["quick"], body_inputs=1, dagger_align=1),
              runs=tmp_path, out=tmp_path, progress=False, log=lambda _s: None)
    assert not any(tmp_path.iterdir())


def test_train_all_is_what_make_policies_ships() -> None:
    import argparse

    from rtmpc.budgets import SHIPPED_OVERRIDES, SHIPPED_SEEDS, SWEEP_BC_EPOCHS, jobs
    from rtmpc.commands.train import register
    from rtmpc.reference import policy_names

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    todo = jobs(parser.parse_args(["train", "--all"]))
    by = {(n, h): b for n, h, b, _ in todo}
    seeds = {(n, h): s for n, h, _, s in todo}
    assert seeds[("saccade", 16)] == SHIPPED_SEEDS[("saccade", 16)] == 1
    assert all(s == 0 for k, s in seeds.items() if k not in SHIPPED_SEEDS)
    assert len(by) == len(todo) == len(policy_names()) + 4
    sac = by[("saccade", 128)]
    assert sac == replace(BUDGETS["full"], dagger_samples=20, dagger_snags=2.0,
                          name="full+d20+j20")
    assert all(by[(t, 128)] is BUDGETS["library"] for t in policy_names()
               if t not in ("saccade", *SHIPPED_OVERRIDES))
    for name, tag in (("plus_shape", "library+i4+g100+f200+u1+n1"),
                      ("x_shape", "library+i4+u1")):
        b = by[(name, 128)]
        assert b.name == tag and b.dagger_iterations == 4 and b.residual == 1
        assert b.bc_epochs == BUDGETS["library"].bc_epochs
    rs = by[("repeated_saccade", 128)]
    assert rs.name == "library+m15" and rs.tube_mapping_error == 0.15
    for name, tag in (("figure8", "library+i4+g100+f200+u1+n1"),
                      ("hover", "library+i4+g100+f200")):
        b = by[(name, 128)]
        assert b.name == tag
        assert (b.dagger_iterations, b.dagger_gate, b.ft_epochs) == (4, 1.0, 200)
    assert all(by[(t, 128)].residual == 0 for t in policy_names()
               if t not in ("figure8", "plus_shape", "x_shape"))
    assert by[("figure8", 128)].anchored == by[("plus_shape", 128)].anchored == 1
    assert all(by[(t, 128)].anchored == 0 for t in policy_names()
               if t not in ("figure8", "plus_shape"))
    assert all(by[(t, 128)].dagger_gate == 0.0 for t in policy_names()
               if t not in SHIPPED_OVERRIDES or "dagger_gate" not in SHIPPED_OVERRIDES[t])
    f10 = by[("flips_10", 128)]
    assert f10.name == "library+e6000+i4+g100+f200+t25+c1+p1+b1"
    assert (f10.canonical_q, f10.phase_time, f10.bc_max_seconds) == (1, 1, 1500.0)
    assert f10.body_inputs == 1 and f10.dagger_align == 0 and f10.exact_samples == 0
    assert all(by[(t, 128)].exact_samples == 0 and by[(t, 128)].dagger_align == 0
               and by[(t, 128)].body_inputs == 0
               for t in policy_names() if t != "flips_10")
    assert all(by[(t, 128)].phase_time == 0 for t in policy_names() if t != "flips_10")
    assert all(by[(t, 128)].tube_mapping_error == 0.0 for t in policy_names()
               if t != "repeated_saccade")
    for h in (8, 16, 32, 64):
        assert by[("saccade", h)].bc_epochs == SWEEP_BC_EPOCHS
        assert by[("saccade", h)].name == f"full+e{SWEEP_BC_EPOCHS}"
    # named trajectories come first, with the command line's budget; no job twice
    todo = jobs(parser.parse_args(["train", "flip", "--all", "--budget", "quick",
                                   "--seed", "3"]))
    assert todo[0][:2] == ("flip", 128) and todo[0][2] is BUDGETS["quick"]
    assert todo[0][3] == 3
    assert sum(1 for n, h, _, _ in todo if (n, h) == ("flip", 128)) == 1


def test_refresh_monitor_command_flies_the_seeds_asked(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    import shutil

    import rtmpc.evaluation.monitor as monitor
    from rtmpc.cli import main

    flown: list[list[int]] = []
    where: list[tuple[str, object]] = []

    def fake_envelope(ref: object, art: object, seeds: list[int],
                      scenario: str = "nominal",
                      rig_seeds: list[int | None] | None = None,
                      params: object = None, log: object = None) -> np.ndarray:
        flown.append(list(seeds))
        where.append((scenario, getattr(params, "mass", None)))
        return np.zeros((len(seeds), 12))

    monkeypatch.setattr(monitor, "expert_excursions", fake_envelope)
    shutil.copy(REPO / "policies" / "saccade.npz", tmp_path / "p.npz")
    assert main(["refresh-monitor", str(tmp_path / "p.npz"), "--expert-seeds", "3",
                 "--expert-first-seed", "100"]) == 0
    assert flown == [[100, 101, 102]]
    assert load_policy(tmp_path / "p.npz").provenance["monitor_margins"]["expert_seeds"] == [
        100, 101, 102]
    with pytest.raises(SystemExit):
        main(["refresh-monitor", str(tmp_path / "p.npz"), "--expert-seeds", "-1"])
    # an artifact trained for an identified rig: its flights fly that rig, with its body as
    # the expert's model, unless --scenario names another
    assert where == [("nominal", None)]
    art = load_policy(tmp_path / "p.npz")
    rig = {"file": "/labs/rig.toml", "sha256": "0" * 12, "mass_kg": 8.3e-4,
           "inertia_kg_m2": [4.5e-8, 4.5e-8, 9.0e-8], "arm_m": [0.015, 0.015],
           "lift_error": [0.0] * 4}
    save_policy(tmp_path / "r.npz", replace(art, provenance={**art.provenance, "rig": rig}))
    assert main(["refresh-monitor", str(tmp_path / "r.npz"), "--expert-seeds", "1"]) == 0
    assert main(["refresh-monitor", str(tmp_path / "r.npz"), "--expert-seeds", "1",
                 "--scenario", "wind_160"]) == 0
    assert where[1:] == [("/labs/rig.toml", 8.3e-4), ("wind_160", 8.3e-4)]


def test_train_refuses_to_overwrite_its_reference(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    from protocol import REPO
    from rtmpc.cli import main

    ref = tmp_path / "saccade.npz"
    shutil.copy(REPO / "references" / "saccade.npz", ref)
    before = ref.read_bytes()
    assert main(["train", str(ref), "--out", str(tmp_path), "--budget", "quick"]) == 2
    assert "overwrite its reference" in capsys.readouterr().out
    assert ref.read_bytes() == before


def test_budget_shipped_is_the_recipe_make_policies_trains_with() -> None:
    import argparse

    from rtmpc.budgets import SHIPPED_OVERRIDES, budget_of, library_budget
    from rtmpc.commands.train import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    for name in ("plus_shape", "saccade", "circle"):
        b = budget_of(parser.parse_args(["train", name, "--budget", "shipped"]), name)
        assert b == library_budget(name)
    assert "plus_shape" in SHIPPED_OVERRIDES
    b = budget_of(parser.parse_args(["train", "x", "--budget", "shipped", "--rigs", "8"]),
                  "references/plus_shape.npz")
    assert b.dagger_iterations == library_budget("plus_shape").dagger_iterations
    assert b.rigs == 8 and b.name.startswith("library+")
    outside = budget_of(parser.parse_args(["train", "mine.npz", "--budget", "shipped"]),
                        "runs/mine.npz")
    assert outside == replace(BUDGETS["full"], anchored=1, envelope_rigs=32,
                              name="full+n1+v32")
    # the default budget too: a trajectory outside the library trains anchored, with the
    # expert's envelope over 32 training rigs, unless told
    default = budget_of(parser.parse_args(["train", "mine.npz"]), "runs/mine.npz")
    assert default == outside
    off = budget_of(parser.parse_args(["train", "mine.npz", "--anchored", "0",
                                       "--envelope-rigs", "0"]), "runs/mine.npz")
    assert off is BUDGETS["full"]
    fewer = budget_of(parser.parse_args(["train", "mine.npz", "--envelope-rigs", "8"]),
                      "runs/mine.npz")
    assert (fewer.name, fewer.envelope_rigs) == ("full+n1+v8", 8)
    assert budget_of(parser.parse_args(["train", "flip"]), "flip") is BUDGETS["full"]


def test_make_policies_refreshes_every_library_monitor_over_the_family() -> None:
    """`make policies` widens each library policy's monitor with the expert's envelope over
    the same training rigs and seeds as the chain's envelope_rigs (rtmpc.chain)."""
    import re

    from rtmpc.budgets import NEW_TRAJECTORY
    from rtmpc.chain import ENVELOPE_RIG_SEED
    from rtmpc.reference import policy_names

    make = (REPO / "Makefile").read_text()
    listed = re.search(r"^LIBRARY_POLICIES := (.+)$", make, re.M)
    assert listed is not None
    # every library policy but the hover (32 expert flights of its 34 s hover: ~2 h)
    assert sorted(listed.group(1).split()) == sorted(set(policy_names()) - {"hover"})
    refresh = re.findall(r"refresh-monitor \$\(LIBRARY_POLICIES:[^)]*\)[^\n]*\\\n\s*(.+)", make)
    assert len(refresh) == 2  # the library and `make policies RIG=...`
    for opts in refresh:
        rigs = str(int(NEW_TRAJECTORY["envelope_rigs"]))
        assert opts.split() == ["--expert-seeds", rigs, "--expert-first-seed",
                                str(ENVELOPE_RIG_SEED), "--expert-rigs", "--add"]
