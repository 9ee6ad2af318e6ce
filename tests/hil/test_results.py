"""hil: metric alignment, run configs, sweep bookkeeping, RESULTS.md; loopback flights."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flight_server.control import tube_coordinates
from hil import (
    METRIC_KEYS,
    PAPER_TARGETS,
    active_mask,
    aggregate,
    dumps_toml,
    estimate_lag,
    flight_metrics,
    flight_record,
    load_sweep,
    mode_sequence,
    policy_path,
    rate_trend,
    render_results,
    run_sweep,
    select,
    source_version,
    sweep_items,
    tick_late_p99,
    tracking_window,
    verdict,
    write_run_config,
)
from hil import sweep as sweep_mod
from protocol import REPO, PolicyArtifact, load_policy, load_reference, save_policy
from robot_model import quat_to_rotmat

SACCADE = load_reference(REPO / "references" / "saccade.npz")


# --------------------------------------------------------------------------- synthetic logs


def synthetic_logs(ref, t0: float, *, dz: float = 0.0, late_us: float = 20.0,
                   exit_mode: str = "LANDED", truth_rate: float = 500.0,
                   tick_rate: float = 1000.0) -> tuple[dict, list, dict, dict]:
    """A flight log and truth log on one clock: IDLE, ARMED, TRACKING from server time t0
    (reference t = 0), then exit_mode. The truth is the reference, offset by dz in z inside
    the maneuver segment and resting at the end."""
    t_srv = np.arange(t0 - 1.0, t0 + ref.duration + 1.0, 1.0 / tick_rate)
    modes = np.where(t_srv < t0 - 0.5, "IDLE",
                     np.where(t_srv < t0, "ARMED",
                              np.where(t_srv <= t0 + ref.duration, f"TRACKING({ref.name})",
                                       exit_mode))).astype(str)
    t_traj = np.where(np.char.startswith(modes, "TRACKING"), t_srv - t0, -1.0)
    late = np.full(t_srv.shape, late_us)
    late[modes == "IDLE"] = 5e4  # start-up lateness outside the flight: must be ignored
    t_tr = np.arange(t0 - 1.0, t0 + ref.duration + 1.0, 1.0 / truth_rate)
    tau = np.clip(t_tr - t0, 0.0, ref.duration)
    x = np.stack([np.interp(tau, ref.t, ref.x[:, i]) for i in range(13)], axis=1)
    x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
    for a, b in ref.segments:
        x[(t_tr - t0 >= a) & (t_tr - t0 <= b), 2] += dz
    p_est = np.stack([np.interp(t_srv, t_tr, x[:, i]) for i in range(3)], axis=1)
    ticks = {"t": t_srv, "mode": modes, "t_traj": t_traj, "tick_late_us": late,
             "est_p": p_est}
    status = [{"counters": {"tube_exits": 0, "fallback_engaged": 0}},
              {"counters": {"tube_exits": 2, "fallback_engaged": 1}}]
    truth = {"t": t_tr, "p": x[:, 0:3], "v": x[:, 3:6], "q": x[:, 6:10],
             "omega": x[:, 10:13], "event_kind": np.array([], dtype=str),
             "event_json": np.array([], dtype=str)}
    summary = {"dac": {"missed": 3}, "crash": None}
    return ticks, status, truth, summary


# --------------------------------------------------------------------------- alignment


def test_tracking_window_finds_entry_and_exit() -> None:
    t0 = 1234.5678
    ticks, *_ = synthetic_logs(SACCADE, t0)
    win = tracking_window(ticks["t"], ticks["mode"], ticks["t_traj"])
    assert win.t_start == pytest.approx(t0, abs=1e-9)
    assert win.exit_mode == "LANDED"
    assert win.duration == pytest.approx(SACCADE.duration, abs=2e-3)
    assert win.modes == ("IDLE", "ARMED", "TRACKING(saccade)", "LANDED")
    with pytest.raises(ValueError, match="no TRACKING"):
        tracking_window(ticks["t"][:10], ticks["mode"][:10], ticks["t_traj"][:10])


def test_mode_sequence_and_active_mask() -> None:
    assert mode_sequence(["A", "A", "B", "A"]) == ("A", "B", "A")
    m = np.array(["IDLE", "ARMED", "TRACKING(x)", "IDLE"])
    assert active_mask(m).tolist() == [False, True, True, False]
    assert tick_late_p99(np.array([1.0, 2.0, 1e6, np.nan]), np.array([1, 1, 0, 1], bool)) \
        == pytest.approx(1.99)


def test_metrics_aligned_on_the_shared_clock() -> None:
    """Truth equal to the reference plus 1 cm in z inside the segment: altitude RMS 1 cm,
    lateral 0; the start-up lateness and the counters come from the right places."""
    t0 = 5000.25
    ticks, status, truth, summary = synthetic_logs(SACCADE, t0, dz=0.01)
    rec, _ = flight_record(ticks, status, truth, summary, SACCADE)
    assert rec.t_start == pytest.approx(t0)
    assert rec.completed
    m = flight_metrics(rec, SACCADE)
    assert m["rms_altitude_cm"] == pytest.approx(1.0, abs=0.02)
    assert m["rms_lateral_cm"] < 0.05
    assert m["max_speed_cms"] == pytest.approx(100 * np.max(np.linalg.norm(
        SACCADE.x[:, 3:6], axis=1)), rel=0.02)
    assert m["tick_late_p99_us"] == pytest.approx(20.0)
    assert m["dac_missed"] == 3
    assert m["tube_exits"] == 2 and m["fallback_engaged"] is True
    assert m["success"] is True


def test_misaligned_clock_shows_as_error() -> None:
    """The same flight with the truth 50 ms late against the server clock has a large error:
    the alignment is what makes the figures small."""
    t0 = 100.0
    ticks, status, truth, summary = synthetic_logs(SACCADE, t0)
    good = flight_metrics(flight_record(ticks, status, truth, summary, SACCADE)[0], SACCADE)
    truth_late = dict(truth, t=truth["t"] + 0.05)
    bad = flight_metrics(flight_record(ticks, status, truth_late, summary, SACCADE)[0],
                         SACCADE)
    assert good["rms_lateral_cm"] < 0.05
    assert bad["rms_lateral_cm"] > 2.0


def test_fallback_exit_is_not_completed_and_crash_is_reported() -> None:
    ticks, status, truth, summary = synthetic_logs(SACCADE, 10.0, exit_mode="RECOVERY")
    rec, win = flight_record(ticks, status, truth, summary, SACCADE)
    assert win.exit_mode == "RECOVERY" and not rec.completed
    assert flight_metrics(rec, SACCADE)["success"] is False
    summary = {"dac": {"missed": 0}, "crash": {"reason": "tilted_impact", "detail": "80 deg"}}
    rec, _ = flight_record(ticks, status, truth, summary, SACCADE)
    assert rec.crashed == "tilted_impact: 80 deg"


def test_estimate_lag_recovers_a_known_shift() -> None:
    t = np.arange(0.0, 2.0, 0.002)
    p = np.stack([0.1 * np.sin(3 * t), 0.05 * np.cos(5 * t), 0.1 + 0.02 * t], axis=1)
    te = np.arange(0.2, 1.8, 0.001)
    pe = np.stack([np.interp(te - 0.004, t, p[:, i]) for i in range(3)], axis=1)
    lag, rms = estimate_lag(te, pe, t, p, (0.3, 1.7))
    assert lag == pytest.approx(0.004, abs=5e-4)
    assert rms < 1e-4


# --------------------------------------------------------------------------- configs, policy


def test_dumps_toml_round_trips() -> None:
    doc = {"a": 1, "b": {"x": 1.5, "s": 'q"uote', "l": [1, 2.5], "t": True,
                         "sub": {"k": "v"}}, "c": {"d": [-1.0, 0.0]}}
    assert tomllib.loads(dumps_toml(doc, "header\nline")) == doc


def test_run_config_paths_ports_rate(tmp_path: Path) -> None:
    files = write_run_config(tmp_path / "run", rate_hz=200, ports=[41001, 41002, 41003, 41004])
    doc = tomllib.loads(files.config.read_text())
    assert all(Path(v).is_absolute() and Path(v).exists() for v in doc["paths"].values())
    assert doc["network"] == {"mocap": "127.0.0.1:41001", "dac_command": "127.0.0.1:41002",
                              "dac_sync": "127.0.0.1:41003", "control": "127.0.0.1:41004"}
    assert Path(doc["server"]["log_dir"]) == files.dir
    ctrl = tomllib.loads(Path(doc["paths"]["controller"]).read_text())
    assert ctrl["feedback"]["rate_hz"] == 200
    base = tomllib.loads((REPO / "configs" / "controller.toml").read_text())
    assert ctrl["geometric"] == base["geometric"]
    from flight_server.core import build_core

    core = build_core(files.config)
    assert core.rate.rate_hz == 200
    assert "saccade" in core.references
    # more controller keys in the same copy: the bring-up gains
    files = write_run_config(tmp_path / "bringup", rate_hz=200, ports=[1, 2, 3, 4],
                             controller={"geometric": {"bandwidth_scale": 0.5}})
    doc = tomllib.loads(files.config.read_text())
    ctrl = tomllib.loads(Path(doc["paths"]["controller"]).read_text())
    assert ctrl["geometric"]["bandwidth_scale"] == 0.5 and ctrl["feedback"]["rate_hz"] == 200
    slow = build_core(files.config)
    assert slow.geo.cfg.k_rate == pytest.approx(0.5 * core.geo.cfg.k_rate)


def synthetic_policy(ref, name: str = "saccade", hidden: int = 8) -> PolicyArtifact:
    """A policy that commands 0.9 m g and no torque whatever the state (all weights zero):
    the robot stays on the ground, leaves the tube as the reference climbs, and the
    fallback lands it. Tube centre and frame alignment from the reference."""
    rng = np.random.default_rng(3)
    n = hidden
    q = ref.x[:, 6:10]
    xp = tube_coordinates(ref.x[:, 0:3], ref.x[:, 3:6], q, ref.x[:, 10:13])
    return PolicyArtifact(
        name=name, hidden=n, activation="tanh",
        weights=(np.zeros((n, 14)), np.zeros(n), np.zeros((n, n)), np.zeros(n),
                 np.zeros((3, n)), np.zeros(3)),
        in_mean=rng.normal(size=14) * 0.0, in_std=np.ones(14),
        out_mean=np.array([0.9 * 8.0e-4 * 9.81, 0.0, 0.0]), out_std=np.array([1e-3, 1e-6,
                                                                                1e-6]),
        dt=ref.dt, t=ref.t, x_mpc=ref.x, u_mpc=ref.u, xp_mpc=xp,
        dxp=np.array([0.02] * 3 + [0.5] * 3 + [0.5] * 3 + [20.0] * 3),
        r1_mpc=quat_to_rotmat(q)[:, :, 0])


def test_policy_selection_and_staging(tmp_path: Path) -> None:
    pd = tmp_path / "policies"
    pd.mkdir()
    assert policy_path("saccade", None, policy_dir=pd) == pd / "saccade.npz"
    assert policy_path("saccade", 8, policy_dir=pd) == pd / "saccade_h8.npz"
    assert policy_path("saccade", 128, policy_dir=pd) == pd / "saccade_h128.npz"
    (pd / "saccade.npz").write_bytes(b"")
    assert policy_path("saccade", 128, policy_dir=pd) == pd / "saccade.npz"
    assert policy_path("saccade", 8, Path("/x/p.npz"), pd) == Path("/x/p.npz")
    src = pd / "saccade_h8.npz"
    save_policy(src, synthetic_policy(SACCADE, name="saccade_h8"))
    files = write_run_config(tmp_path / "run", policy=src, trajectory="saccade",
                             ports=[1, 2, 3, 4])
    doc = tomllib.loads(files.config.read_text())
    staged = list(Path(doc["paths"]["policies"]).glob("*.npz"))
    assert [p.name for p in staged] == ["saccade.npz"]
    assert load_policy(staged[0]).name == "saccade" and load_policy(staged[0]).hidden == 8


# --------------------------------------------------------------------------- sweep, results


def _metrics(traj: str, ctrl: str, *, rms: float, lat: float | None = None,
             alt: float | None = None, ok: bool = True, n: int = 2, speed: float = 120.0,
             scenario: str = "nominal", rate: float = 1000.0) -> dict[str, Any]:
    runs = []
    for k in range(n):
        r: dict[str, Any] = {key: 0.0 for key in METRIC_KEYS[6:]}
        r.update(success=ok or k > 0, rms_position_cm=rms, rms_lateral_cm=lat or rms,
                 rms_altitude_cm=alt or rms / 2, max_speed_cms=speed, mean_speed_cms=speed / 2,
                 tube_exits=0, fallback_engaged=False, tick_late_p99_us=30.0, dac_missed=0,
                 crash=None if ok or k > 0 else "tilted_impact: 70 deg", error=None)
        runs.append(r)
    return aggregate(runs, trajectory=traj, scenario=scenario, controller=ctrl, rate_hz=rate)


def _write_sweep(root: Path) -> None:
    def put(eid: str, m: dict[str, Any] | None, skipped: str | None = None) -> None:
        d = root / eid
        d.mkdir(parents=True)
        if m is not None:
            (d / "metrics.json").write_text(json.dumps(m))
            (d / "flight.png").write_bytes(b"\x89PNG fake")
        else:
            (d / "skipped.json").write_text(json.dumps({"reason": skipped}))

    put("lib_saccade_nn", _metrics("saccade", "nn", rms=1.0, lat=0.9, alt=0.5))
    put("lib_saccade_baseline", _metrics("saccade", "baseline", rms=3.0, lat=2.7, alt=1.2))
    put("lib_repeated_saccade_nn", _metrics("repeated_saccade", "nn", rms=3.0, lat=2.9,
                                            alt=0.8))
    put("lib_flip_nn", None, "no policy artifact policies/flip.npz (train it)")
    put("robust_wind_160_nn", _metrics("repeated_saccade", "nn", rms=4.0, ok=False,
                                       scenario="wind_160"))
    for r, e in zip(sweep_mod.RATES, (1.0, 1.1, 1.2, 1.5, 2.0, 5.0), strict=True):
        put(f"rate_{r}_nn", _metrics("saccade", "nn", rms=e, rate=float(r), ok=r != 50))


def test_results_verdicts_and_causes(tmp_path: Path) -> None:
    _write_sweep(tmp_path / "sweep")
    entries = load_sweep(tmp_path / "sweep")
    by = {(t.exp_id, t.metric): t for t in PAPER_TARGETS}
    ours, ver, why = verdict(by[("lib_saccade_nn", "rms_lateral_cm")],
                             entries["lib_saccade_nn"])
    assert (ours, ver, why) == ("0.90", "met", "")
    ours, ver, why = verdict(by[("lib_repeated_saccade_nn", "rms_lateral_cm")],
                             entries["lib_repeated_saccade_nn"])
    assert ver == "**missed**" and "2.90 cm vs 2.58 cm" in why
    _, ver, why = verdict(by[("robust_wind_160_nn", "rms_position_cm")],
                          entries["robust_wind_160_nn"])
    assert ver == "**missed**" and "1 of 2 repeats failed" in why and "tilted_impact" in why
    _, ver, why = verdict(by[("lib_flip_nn", "rms_position_cm")], entries["lib_flip_nn"])
    assert ver == "not flown" and "no policy artifact" in why
    assert verdict(by[("lib_circle_nn", "mean_speed_cms")], None)[1] == "not flown"
    trend = rate_trend(entries, "nn")
    assert trend.startswith("The trend matches") and "5.00x" in trend


def test_rate_trend_flags_a_flat_curve(tmp_path: Path) -> None:
    root = tmp_path / "sweep"
    for r in sweep_mod.RATES:
        d = root / f"rate_{r}_baseline"
        d.mkdir(parents=True)
        (d / "metrics.json").write_text(json.dumps(_metrics("saccade", "baseline", rms=1.0)))
    assert rate_trend(load_sweep(root), "baseline").startswith("The trend does not match")


def test_cause_names_a_fallback_handover() -> None:
    from hil import cause

    m = _metrics("flip", "nn", rms=2.0, n=3)
    m["runs"][0].update(success=False, fallback_engaged=True, tube_exits=1)
    m["runs"][1].update(success=False)
    m["fallback_engaged"] = True
    why = cause(m)
    assert "2 of 3 repeats failed" in why
    assert "a tube exit handed it to the fallback" in why
    assert "did not land upright at rest" in why


def test_cause_names_the_disturbance_before_a_handover() -> None:
    from hil import cause

    m = _metrics("flips_10", "nn", rms=3.0, n=3)
    wrap = {"kind": "tether_wrap", "module": 0, "duration": 0.216, "t_traj": 3.608}
    m["runs"][0].update(success=False, fallback_engaged=True, tube_exits=1,
                        fallback_at_s=3.935, plant_events=[wrap])
    # a wrap long before the exit is not named with it
    m["runs"][1].update(success=False, fallback_engaged=True, tube_exits=1,
                        fallback_at_s=9.427, plant_events=[{**wrap, "t_traj": 6.767}])
    m["fallback_engaged"] = True
    why = cause(m)
    assert "2 of 3 repeats failed" in why
    assert "fallback at 3.94 s, 0.33 s after a tether wrap" in why
    assert "fallback at 9.43 s" in why and why.count("tether wrap") == 1


@pytest.mark.parametrize(("failed_at_50", "marked"), [(1, False), (2, True), (3, True)])
def test_rate_trend_success_drop_at_50_hz(tmp_path: Path, failed_at_50: int,
                                          marked: bool) -> None:
    """Same error at every rate: the 50 Hz loss is marked only by a drop of >= 40 points of
    success (2 of 5 repeats), not by one failed repeat."""
    root = tmp_path / "sweep"
    for r in sweep_mod.RATES:
        m = _metrics("saccade", "nn", rms=1.0, n=5)
        if r == 50:
            for run in m["runs"][:failed_at_50]:
                run["success"] = False
        d = root / f"rate_{r}_nn"
        d.mkdir(parents=True)
        (d / "metrics.json").write_text(json.dumps(m))
    trend = rate_trend(load_sweep(root), "nn")
    assert trend.startswith("The trend matches" if marked else "The trend does not match")
    assert f"{5 - failed_at_50}/5 succeeded" in trend


def test_delay_rate_section_has_its_own_trend(tmp_path: Path) -> None:
    """The rate sweep on the slower rig gets its own table and trend line, independent of
    the nominal one's; without it the section is left out."""
    root = tmp_path / "sweep"
    for r in sweep_mod.RATES:
        for prefix, e50 in (("rate", 1.1), ("delay_rate", 6.0)):
            d = root / f"{prefix}_{r}_nn"
            d.mkdir(parents=True)
            m = _metrics("saccade", "nn", rms=e50 if r == 50 else 1.0, rate=float(r),
                         scenario="nominal" if prefix == "rate" else
                         sweep_mod.DELAY_SCENARIO)
            (d / "metrics.json").write_text(json.dumps(m))
    entries = load_sweep(root)
    assert rate_trend(entries, "nn").startswith("The trend does not match")
    slow = rate_trend(entries, "nn", "delay_rate")
    assert slow.startswith("The trend matches") and "6.00x" in slow
    text = render_results(entries)
    head = f"### The same on a rig with 10 ms more loop delay (`{sweep_mod.DELAY_SCENARIO}`)"
    assert head in text and slow in text
    assert text.index("## Feedback rate") < text.index(head) < text.index("## Hidden")
    nominal_only = {k: v for k, v in entries.items() if not k.startswith("delay_")}
    assert head not in render_results(nominal_only)
    (root / "delay_rate_500_nn" / "metrics.json").write_text(json.dumps(
        _metrics("saccade", "nn", rms=1.0, rate=500.0, ok=False)))
    slow = rate_trend(load_sweep(root), "nn", "delay_rate")
    assert slow.startswith("The trend does not match")
    assert "some flights failed (500 Hz 1/2)" in slow


def test_render_results_writes_tables_and_plots(tmp_path: Path) -> None:
    _write_sweep(tmp_path / "sweep")
    entries = load_sweep(tmp_path / "sweep")
    text = render_results(entries, tmp_path / "docs" / "results", "hil sweep --repeats 5")
    assert "`hil sweep --repeats 5`" in text
    for t in PAPER_TARGETS:
        assert t.label in text
    row = next(ln for ln in text.splitlines() if ln.startswith("| saccade | rms_lateral_cm"))
    assert "| <= 1.12 cm | 0.90 | 2.70 | met |" in row
    assert "(results/lib_saccade_nn_flight.png)" in text
    assert (tmp_path / "docs" / "results" / "lib_saccade_nn_flight.png").exists()
    assert "| 50 | 5.00 |" in text and "1/2" in text
    assert "findings.md" not in text
    (tmp_path / "docs" / "results" / "findings.md").write_text("# Findings\n")
    text = render_results(entries, tmp_path / "docs" / "results", "hil sweep --repeats 5")
    assert "[results/findings.md](results/findings.md)" in text


def test_sweep_items_select_and_resume(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    items = sweep_items(5, ("nn", "baseline"))
    ids = [it.id for it in items]
    assert len(ids) == len(set(ids))
    assert {f"rate_{r}_nn" for r in (1000, 500, 330, 200, 100, 50)} <= set(ids)
    slow = [it for it in items if it.group == "delay_rate"]
    assert {it.id for it in slow} == {f"delay_rate_{r}_{c}" for r in sweep_mod.RATES
                                      for c in ("nn", "baseline")}
    assert {it.exp.scenario for it in slow} == {"latency_plus_10ms"}
    assert not any(it.group == "delay_rate" for it in select(items, ["rate"]))
    assert {f"hidden_{n}" for n in (8, 16, 32, 64, 128)} <= set(ids)
    assert {"robust_mapping_error_33_nn", "robust_wind_160_baseline"} <= set(ids)
    assert all(it.exp.repeats == 5 for it in items if it.group not in ("heldout", "wing"))
    wing = [it for it in items if it.group == "wing"]
    assert [it.id for it in wing] == [f"wing_{t}_nn" for t in ("hover", *sweep_mod.LIBRARY)]
    assert all(it.exp.scenario == "wing_resolved" and it.exp.repeats == 10
               and it.exp.controller == "nn" and it.exp.actuators is None for it in wing)
    from hil.seeds import HELDOUT_SEEDS
    assert all(it.exp.seed + k in HELDOUT_SEEDS for it in wing for k in range(10))
    assert [it.id for it in select(items, ["wing"])] == [it.id for it in wing]
    held = [it for it in items if it.group == "heldout"]
    assert held and all(it.exp.repeats == sweep_mod.HELDOUT_REPEATS for it in held)
    assert [it.id for it in select(items, ["hidden"])] == [f"hidden_{n}" for n in
                                                           (8, 16, 32, 64, 128)]
    assert {it.id for it in select(items, ["lib_*_baseline"])} == \
        {f"lib_{t}_baseline" for t in sweep_mod.LIBRARY}
    flown: list[str] = []

    def fake_run(exp, d: Path, say, command: str) -> dict:
        if exp.controller == "nn":
            raise FileNotFoundError("no policy artifact")
        flown.append(d.name)
        d.mkdir(parents=True, exist_ok=True)
        (d / "metrics.json").write_text("{}")
        return {}

    monkeypatch.setattr(sweep_mod, "run_experiment", fake_run)
    sel = select(items, ["lib_saccade"])
    st = run_sweep(tmp_path, sel)
    assert st == {"lib_saccade_nn": "skipped: no policy artifact", "lib_saccade_baseline": "flown"}
    assert (tmp_path / "lib_saccade_nn" / "skipped.json").exists()
    st = run_sweep(tmp_path, sel)  # resumes: the baseline is done, the nn tried again
    assert st["lib_saccade_baseline"] == "done" and flown == ["lib_saccade_baseline"]
    run_sweep(tmp_path, sel, force=True)
    assert flown == ["lib_saccade_baseline"] * 2
    # RESULTS.md lists when and with which code each experiment was flown
    m = {"flown_at": "2026-12-17T14:52", "commit": "abc1234"}
    (tmp_path / "lib_saccade_baseline" / "metrics.json").write_text(json.dumps(m))
    text = render_results(load_sweep(tmp_path), None)
    assert "| lib_saccade_baseline | 2026-12-17T14:52 | abc1234 |" in text


# --------------------------------------------------------------------------- loopback


OVERLOADED_US = 2000.0
"""Server tick lateness p99 beyond which a loopback flight is not a real-time flight."""


def _hil(args: list[str], timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.integration
def test_hil_run_saccade_baseline_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "hil"
    res = _hil(["run", "--trajectory", "saccade", "--scenario", "nominal", "--controller",
                "baseline", "--repeat", "1", "--out", str(out)], timeout=90)
    assert res.returncode in (0, 1), res.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert set(METRIC_KEYS) <= set(m) and len(m["runs"]) == 1
    assert set(METRIC_KEYS[6:]) <= set(m["runs"][0])
    assert (m["trajectory"], m["scenario"], m["controller"], m["rate_hz"], m["repeats"]) == \
        ("saccade", "nominal", "baseline", 1000.0, 1)
    # when and with which code it was flown
    assert m["commit"] == source_version() != ""
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d", m["flown_at"])
    run = m["runs"][0]
    assert run["error"] is None, run["error"]
    assert m["tick_late_p99_us"] is not None and m["dac_missed"] is not None
    diag = json.loads((out / "run1" / "diagnostics.json").read_text())
    for name in ("flight.png", "path.png"):
        assert (out / name).stat().st_size > 10_000
    assert "rms_lateral_cm" in res.stdout and "flight.png" in res.stdout
    if m["tick_late_p99_us"] > OVERLOADED_US:
        # other work starves the 2-core machine: the flight is not real time and its
        # figures say nothing about the controller (the crash or error is recorded)
        assert m["success"] or run["crash"] or run["error"] or m["dac_missed"] > 0
        pytest.skip(f"machine overloaded: server tick lateness p99 "
                    f"{m['tick_late_p99_us']:.0f} us, {m['dac_missed']} DAC cycles missed")
    assert m["success"] is True, run
    # the baseline flies the 30 cm saccade: peak ~124 cm/s, errors of centimetres at most
    assert 100.0 < m["max_speed_cms"] < 160.0
    assert 0.0 < m["rms_lateral_cm"] < 5.0 and 0.0 < m["rms_altitude_cm"] < 5.0
    assert 20.0 < m["max_body_angle_deg"] < 80.0
    assert m["tube_exits"] == 0 and m["fallback_engaged"] is False
    assert abs(diag["clock_lag_ms"]) <= 5.0  # the two logs share the host's monotonic clock


@pytest.mark.integration
def test_hil_run_nn_with_synthetic_policy_falls_back(tmp_path: Path) -> None:
    """--controller nn with a policy artifact flies the server's NN path: this one cannot
    climb, leaves the tube, and the fallback lands it (counted, not a success)."""
    pol = tmp_path / "saccade_h8.npz"
    save_policy(pol, synthetic_policy(SACCADE, name="saccade_h8"))
    out = tmp_path / "nn"
    res = _hil(["run", "--trajectory", "saccade", "--controller", "nn", "--policy", str(pol),
                "--out", str(out)], timeout=90)
    assert res.returncode == 1, res.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["controller"] == "nn" and m["success"] is False
    assert m["fallback_engaged"] is True and m["tube_exits"] >= 1
    diag = json.loads((out / "run1" / "diagnostics.json").read_text())
    assert diag["tracking_exit"] == "RECOVERY"
    if m["tick_late_p99_us"] is not None and m["tick_late_p99_us"] > OVERLOADED_US:
        pytest.skip(f"machine overloaded: server tick lateness p99 "
                    f"{m['tick_late_p99_us']:.0f} us; the landing is not judged")
    assert diag["final_mode"] == "LANDED" and m["runs"][0]["error"] is None
    assert m["runs"][0]["crash"] is None


def test_results_keep_what_a_partial_sweep_did_not_fly(tmp_path: Path) -> None:
    from hil import write_results

    _write_sweep(tmp_path / "sweep")
    docs = tmp_path / "docs"
    text = write_results(tmp_path / "sweep", docs).read_text()
    assert "| <= 1.12 cm | 0.90 | 2.70 | met |" in text and "Not flown by the last" not in text
    assert (docs / "results" / "metrics" / "lib_saccade_nn.json").exists()
    # a later sweep flies the saccade NN only: its new figure, the rest as archived
    part = tmp_path / "sweep2" / "lib_saccade_nn"
    part.mkdir(parents=True)
    (part / "metrics.json").write_text(json.dumps(_metrics("saccade", "nn", rms=1.5, lat=1.3,
                                                           alt=0.5)))
    text = write_results(tmp_path / "sweep2", docs).read_text()
    assert "| <= 1.12 cm | 1.30 | 2.70 | **missed** |" in text
    assert "lib_saccade_baseline" in text.split("Not flown by the last sweep")[1].split("\n")[0]
    assert "lib_saccade_nn," not in text.split("Not flown by the last sweep")[1].split("\n")[0]
    assert "(results/lib_saccade_baseline_flight.png)" in text  # archived plots still shown
    assert "| 50 | 5.00 |" in text


def test_hil_run_core_keys_reach_the_servers_config(tmp_path: Path) -> None:
    """hil run --core KEY=VALUE: TOML values, a clear error for a malformed one, and the keys
    in the run's server config, which the core reads."""
    from flight_server.core import build_core
    from hil.commands.run import core_keys
    from hil.runconfig import write_run_config
    from protocol import load_toml

    keys = core_keys(["predict_ahead_ms=10.8", "actuation_delay_ms = 13.8",
                      "body=\"robot\""])
    assert keys == (("predict_ahead_ms", 10.8), ("actuation_delay_ms", 13.8), ("body", "robot"))
    for bad in ("predict_ahead_ms", "=3", "predict_ahead_ms=", "body=robot"):
        with pytest.raises(ValueError, match="--core"):
            core_keys([bad])
    files = write_run_config(tmp_path, core=dict(keys))
    assert load_toml(files.config)["core"]["predict_ahead_ms"] == 10.8
    cfg = build_core(files.config).cfg
    assert cfg.predict_ahead == pytest.approx(0.0108)
    assert cfg.actuation_delay == pytest.approx(0.0138)


def test_a_run_with_another_calibration_keeps_the_plants_modules(tmp_path: Path) -> None:
    """hil run --actuators: the server flies the given calibration, the emulator still builds
    its robot from the configured one (the truth never follows the server's maps)."""
    from flight_server.core import build_core
    from hil.runconfig import write_run_config
    from plant_emulator.config import load_emulator_config
    from protocol import REPO
    from robot_model import load_actuators

    src = (REPO / "configs" / "actuators.toml").read_text()
    other = tmp_path / "balance.toml"
    other.write_text(src.replace("gain = 2.30e-9", "gain = 2.10e-9"))
    files = write_run_config(tmp_path / "run", actuators=other)
    core = build_core(files.config)
    assert core.bank.maps[0].gain == 2.10e-9
    assert load_emulator_config(files.config).actuators == REPO / "configs" / "actuators.toml"
    assert load_actuators(load_emulator_config(files.config).actuators)[0].maps[0].gain == 2.30e-9
    plain = write_run_config(tmp_path / "plain")
    assert load_emulator_config(plain.config).actuators == REPO / "configs" / "actuators.toml"
    with pytest.raises(FileNotFoundError, match="not found"):
        write_run_config(tmp_path / "bad", actuators=tmp_path / "missing.toml")


def test_the_wing_group_gets_its_table_beside_the_averaged_plants(tmp_path: Path) -> None:
    root = tmp_path / "sweep"
    for eid, traj, sc, rms in (("wing_saccade_nn", "saccade", "wing_resolved", 1.5),
                               ("wing_hover_nn", "hover", "wing_resolved", 0.4),
                               ("lib_saccade_nn", "saccade", "nominal", 0.7)):
        d = root / eid
        d.mkdir(parents=True)
        (d / "metrics.json").write_text(json.dumps(_metrics(traj, "nn", rms=rms, n=10,
                                                            scenario=sc)))
    text = render_results(load_sweep(root))
    head = "## Trajectory library, wing-resolved plant: the shipped NN, no retraining"
    assert head in text
    rows = [ln for ln in text[text.index(head):].splitlines() if ln.startswith("| ")]
    sac = next(r for r in rows if r.startswith("| saccade |"))
    assert sac.split("|")[2].strip() == "10/10" and "| 1.50 |" in sac and sac.endswith(
        "| 10/10 | 0.70 |")
    assert next(r for r in rows if r.startswith("| hover |")).endswith("| – | – |")
    without = {k: v for k, v in load_sweep(root).items() if not k.startswith("wing_")}
    assert head not in render_results(without)
