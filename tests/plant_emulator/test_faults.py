"""Fault injection in lockstep: every fault kind happens as configured (emulator side)."""

from __future__ import annotations

import dataclasses
import itertools
import math
import socket
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from plant_emulator import (
    Fault,
    MocapDelivery,
    PlantCore,
    SyncDelivery,
    TruthWriter,
    fault_from_dict,
    load_scenario,
)
from plant_emulator.cli import build_parser, start_state
from plant_emulator.config import ShellConfig
from plant_emulator.shell import EmulatorShell
from protocol import REPO, ConfigError, decode_dac_sync, decode_vicon
from tests.support.emulator import Driver, airborne, make_core, scenario, volts_for

G = 9.81


def _with_faults(*faults: Fault, base: str = "ideal") -> PlantCore:
    sc = dataclasses.replace(scenario(base), faults=tuple(faults))
    return make_core(sc, x0=airborne(0.5))


def _mocap(outs: Sequence[object]) -> list[MocapDelivery]:
    return [o for o in outs if isinstance(o, MocapDelivery)]


def _syncs(outs: Sequence[object]) -> list[SyncDelivery]:
    return [o for o in outs if isinstance(o, SyncDelivery)]


def _run(core: PlantCore, until: float, dt: float = 1e-3) -> list[object]:
    out: list[object] = []
    t = core.t
    while t < until - 1e-12:
        t = min(until, t + dt)
        out.extend(core.advance(t))
    return out


def _period(core: PlantCore) -> float:
    return core.vicon.period


# ------------------------------------------------------------------ mocap faults


@pytest.mark.parametrize("duration", [0.05, 0.5])
def test_mocap_outage_suppresses_exactly_the_window(duration: float) -> None:
    core = _with_faults(Fault("mocap_outage", at=0.2, duration=duration))
    m = _mocap(_run(core, 1.0))
    t = np.array([d.deliver_at for d in m])  # ideal: no latency, deliver_at = capture time
    assert not np.any((t >= 0.2) & (t < 0.2 + duration))
    assert np.any(t < 0.2) and np.any(t >= 0.2 + duration)
    lost = round(duration / _period(core))
    assert core.fault_counters["mocap_outage"] in (lost, lost + 1)
    frames = np.array([d.frame for d in m])
    assert np.all(np.diff(frames) >= 1)  # frame numbers go on across the gap
    assert frames[-1] - frames[0] + 1 == len(m) + core.fault_counters["mocap_outage"]


def test_permanent_outage_never_ends() -> None:
    core = _with_faults(Fault("mocap_outage", at=0.1, duration=math.inf))
    m = _mocap(_run(core, 0.6))
    assert max(d.deliver_at for d in m) < 0.1
    assert _syncs(core.advance(0.61))  # the DAC is unaffected


def test_loss_burst_drops_the_configured_fraction() -> None:
    core = _with_faults(Fault("mocap_loss", at=0.0, duration=1.0, probability=0.5))
    m = _mocap(_run(core, 2.0))
    inside = sum(1 for d in m if d.deliver_at < 1.0)
    after = sum(1 for d in m if d.deliver_at >= 1.0)
    assert 160 <= inside <= 240  # 400 frames, p = 0.5: +-4 sigma
    assert after >= 399
    assert core.fault_counters["mocap_loss"] == 400 - inside


def test_delay_spike_delays_and_keeps_order() -> None:
    core = _with_faults(Fault("mocap_delay", at=0.3, duration=0.02, delay=0.02))
    m = _mocap(_run(core, 0.6))
    frames = [d.frame for d in m]
    assert frames == sorted(frames)  # order kept
    f0 = core.scenario.vicon.frame_start
    t_start = core.vicon.t_start
    lat = [d.deliver_at - (t_start + (d.frame - f0) * _period(core)) for d in m]
    cap = [t_start + (d.frame - f0) * _period(core) for d in m]
    spiked = [la for la, c in zip(lat, cap, strict=True) if 0.3 <= c < 0.32]
    normal = [la for la, c in zip(lat, cap, strict=True) if c < 0.3 or c >= 0.35]
    assert len(spiked) == 8 and all(la == pytest.approx(0.02, abs=1e-9) for la in spiked)
    assert all(abs(la) < 1e-9 for la in normal)
    # the frames just after the spike queue behind the last delayed one (a burst)
    after = [d for d, c in zip(m, cap, strict=True) if 0.32 <= c < 0.34]
    assert after and min(d.deliver_at for d in after) >= max(
        d.deliver_at for d, c in zip(m, cap, strict=True) if 0.3 <= c < 0.32) - 1e-12


def test_duplicate_storm_repeats_every_frame() -> None:
    core = _with_faults(Fault("mocap_duplicate", at=0.1, duration=0.1, count=2, delay=1e-4))
    m = _mocap(_run(core, 0.4))
    counts: dict[int, int] = {}
    for d in m:
        counts[d.frame] = counts.get(d.frame, 0) + 1
    f0 = core.scenario.vicon.frame_start
    t_start = core.vicon.t_start
    for fr, n in counts.items():
        c = t_start + (fr - f0) * _period(core)
        assert n == (3 if 0.1 <= c < 0.2 else 1), (fr, c, n)


def test_reorder_storm_reorders_without_loss() -> None:
    core = _with_faults(Fault("mocap_reorder", at=0.1, duration=0.2, probability=0.5,
                              delay=0.004))
    m = _mocap(_run(core, 0.5))
    frames = [d.frame for d in m]
    assert sorted(frames) == list(range(frames[0], frames[0] + len(frames)))  # none lost
    inversions = sum(1 for a, b in itertools.pairwise(frames) if b < a)
    assert inversions >= 10
    assert core.fault_counters["mocap_reordered"] >= 20


def test_second_body_appears_in_the_window_only() -> None:
    core = _with_faults(Fault("second_body", at=0.1, duration=0.1, body_name="robot",
                              body_position=(0.2, 0.0, 0.0)))
    m = _mocap(_run(core, 0.3))
    for d in m:
        pkt = decode_vicon(d.data)
        if 0.1 <= d.deliver_at < 0.2:
            assert [o.name for o in pkt.objects] == ["robot", "robot"]
            assert pkt.objects[0].translation_mm == (200.0, 0.0, 0.0)
        else:
            assert [o.name for o in pkt.objects] == ["robot"]


# ------------------------------------------------------------------ DAC faults


def test_dac_sync_lost_keeps_applying_commands() -> None:
    core = _with_faults(Fault("dac_sync_lost", at=0.2, duration=0.3))
    d = Driver(core)
    hover = volts_for(np.full(4, core.params.mass * G / 4))
    outs = d.hold(hover, 0.7)
    ts = np.array([s.deliver_at for s in _syncs(outs)])
    assert not np.any((ts >= 0.2) & (ts < 0.5))
    assert np.any(ts >= 0.5) and np.any(ts < 0.2)
    applied0 = core.dac.counters.applied
    assert core.fault_counters["syncs_suppressed"] == pytest.approx(0.3 * 330, abs=1)
    assert applied0 >= 0.65 * 330  # commands applied throughout
    assert np.allclose(core.amplitudes, hover)


def test_dac_drift_100ppm_scenario() -> None:
    sc = load_scenario("dac_drift_100ppm")
    assert sc.dac.drift_ppm == 100.0
    core = make_core(dataclasses.replace(sc, dac=dataclasses.replace(sc.dac, sync_jitter=0.0)))
    syncs = _syncs(_run(core, 1.0))
    ts = np.array([s.deliver_at for s in syncs])
    ks = np.array([decode_dac_sync(s.data).cycle for s in syncs])
    assert np.all(np.diff(ks) == 1)
    assert np.allclose(np.diff(ts), (1 / 330) / (1 + 100e-6), rtol=1e-9, atol=1e-12)


def test_emulator_restart_resets_dac_and_frames_and_keeps_the_robot() -> None:
    core = _with_faults()
    d = Driver(core)
    hover = volts_for(np.full(4, core.params.mass * G / 4))
    d.hold(hover, 0.3)
    k_before = core.dac.k_next
    assert k_before > 90
    core.inject(Fault("emulator_restart", duration=0.1), 0.3)
    outs = d.hold(hover, 0.3995)  # commands during the downtime are lost
    assert not outs
    assert np.all(core.amplitudes == 0.0)
    assert core.fault_counters["commands_lost_down"] >= 99
    z_down = core.x[2]
    outs = _run(core, 0.45)
    syncs = [decode_dac_sync(s.data) for s in _syncs(outs)]
    assert syncs[0].cycle == 0 and syncs[0].dac_time == 0.0 and syncs[0].applied == 0
    assert _mocap(outs)[0].frame == core.scenario.vicon.frame_start
    assert core.restarts and int(str(core.restarts[0]["dac_cycles"])) >= k_before
    assert core.x[2] < z_down < 0.5  # the robot went on falling, no reset of its state
    # a command for the old cycle numbering is refused as too early; the new one applies
    d.command(hover, core.t, cycle=k_before + 1000)
    d.command(hover, core.t)
    core.advance(core.t + 0.01)
    assert core.dac.counters.too_early == 1 and np.allclose(core.amplitudes, hover)


# ------------------------------------------------------------------ disturbance impulse


def test_impulse_changes_momentum_by_force_times_duration() -> None:
    f = (1.0e-3, 0.0, 0.0)
    tq = (0.0, 2.0e-7, 0.0)
    core = _with_faults(Fault("impulse", at=0.1, duration=0.05, force=f, torque=tq))
    core.advance(0.1)
    v0, w0 = core.x[3], core.x[11]
    core.advance(0.15)
    m = core.params.mass
    dv_expected = f[0] * 0.05 / m * (1 - 0.5 * 0.05 * core.params.drag_translational / m)
    assert core.x[3] - v0 == pytest.approx(dv_expected, rel=0.02)
    assert core.x[11] - w0 == pytest.approx(tq[1] * 0.05 / core.params.inertia[1], rel=0.02)
    core.advance(0.3)
    assert core.x[11] == pytest.approx(tq[1] * 0.05 / core.params.inertia[1], rel=0.02)
    assert np.all(core.f_ext == 0.0)


def test_tether_snag_pulls_towards_the_anchor_in_its_window() -> None:
    """A tether_snag fault adds its pull (N) along the attachment-to-anchor direction for
    its window only, as a random snag would; the random snags are off here."""
    base = scenario("nominal")
    sc = dataclasses.replace(base, tether=dataclasses.replace(base.tether, snag_rate=0.0),
                             faults=(Fault("tether_snag", at=0.1, duration=0.05,
                                           pull=1.2e-3),))
    core = make_core(sc, x0=airborne(0.5))
    tether = core.tether
    assert tether is not None
    core.advance(0.099)
    assert tether.fault_pull == 0.0
    core.advance(0.12)
    assert tether.fault_pull == pytest.approx(1.2e-3)
    x, t, va = list(core.x), core.t, [0.0, 0.0, 0.0]
    with_pull, _ = tether.wrench(x, t, va)
    tether.fault_pull = 0.0
    without, _ = tether.wrench(x, t, va)
    qw, qx, qy, qz = x[6:10]
    r = np.array([[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)],
                  [2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)],
                  [2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)]])
    to_anchor = np.asarray(sc.tether.anchor) - (np.asarray(x[:3]) + r @ np.asarray(
        sc.tether.attach))
    expected = 1.2e-3 * to_anchor / np.linalg.norm(to_anchor)
    assert np.asarray(with_pull) - np.asarray(without) == pytest.approx(expected, abs=1e-9)
    core.advance(0.2)
    assert tether.fault_pull == 0.0
    assert core.faults.log[0]["kind"] == "tether_snag"
    with pytest.raises(ConfigError, match="pull"):
        Fault("tether_snag", pull=-1e-3)


def test_a_derived_scenario_file_extends_its_base_with_tables_and_faults(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """write_derived: the base by name or by a relative path (written absolute, so the file
    may lie anywhere), its tables' keys over the base's, and [[fault]] tables."""
    from plant_emulator import load_scenario, write_derived

    base = load_scenario("nominal")
    monkeypatch.chdir(REPO)
    for given in ("nominal", "configs/scenarios/nominal.toml"):
        p = write_derived(tmp_path / "d.toml", given, "derived", "a test",
                          {"tether": {"snag_rate": 0.5}},
                          [{"kind": "tether_snag", "at": 1.5, "duration": 0.04, "pull": 1e-3}])
        sc = load_scenario(str(p))
        assert (sc.name, sc.tether.snag_rate) == ("derived", 0.5)
        assert dataclasses.replace(sc.tether, snag_rate=base.tether.snag_rate) == base.tether
        assert sc.faults == (Fault("tether_snag", at=1.5, duration=0.04, pull=1e-3),)


# ------------------------------------------------------------------ triggers and parsing


def test_enable_trigger_starts_at_first_enabled_command() -> None:
    core = _with_faults(Fault("mocap_outage", at=0.05, duration=0.1, trigger="enable"))
    _run(core, 0.2)
    assert not core.faults.log  # waiting
    d = Driver(core)
    d.command(np.zeros(4), 0.2, flags=0)  # a disarm is not an enable
    core.advance(0.25)
    assert not core.faults.log
    d.command(np.zeros(4), 0.25)
    core.advance(0.26)
    assert core.faults.log[0]["start"] == pytest.approx(0.30)
    m = _mocap(_run(core, 0.6))
    t = np.array([x.deliver_at for x in m])
    assert not np.any((t >= 0.3) & (t < 0.4)) and np.any(t >= 0.4)


def test_manual_fire_and_takeoff_trigger() -> None:
    core = _with_faults(Fault("dac_sync_lost", duration=0.1, trigger="manual", name="x"),
                        Fault("mocap_outage", duration=0.1, trigger="takeoff"))
    assert core.fire("other", 0.0) == 0
    _run(core, 0.1)
    assert core.fire("x", 0.1) == 1
    assert not [s for s in _syncs(_run(core, 0.2)) if s.deliver_at < 0.2]
    assert _syncs(_run(core, 0.25))
    assert core.fire("x", 0.3) == 0  # fires once
    # resting robot, takeoff trigger
    sc = dataclasses.replace(scenario("ideal"),
                             faults=(Fault("mocap_outage", duration=0.1, trigger="takeoff"),))
    ground = make_core(sc)
    d = Driver(ground)
    d.hold(volts_for(np.full(4, 1.3 * ground.params.mass * G / 4)), 0.2)
    assert ground.takeoffs == 1
    assert ground.faults.log[0]["start"] == pytest.approx(ground.faults.takeoff_time)


def test_fault_tables_parse_and_refuse_bad_values(tmp_path: Path) -> None:
    f = fault_from_dict({"kind": "mocap_outage", "at": 3.2, "duration": math.inf,
                         "trigger": "enable"}, "x")
    assert f.duration == math.inf and f.name == "mocap_outage"
    with pytest.raises(ConfigError, match="kind"):
        fault_from_dict({"kind": "meteor"}, "x")
    with pytest.raises(ConfigError, match="probability"):
        fault_from_dict({"kind": "mocap_loss", "probability": 2.0}, "x")
    with pytest.raises(ConfigError, match="speed"):
        fault_from_dict({"kind": "impulse", "speed": 1.0}, "x")
    p = tmp_path / "s.toml"
    p.write_text('extends = "%s"\nname = "t"\n[[fault]]\nkind = "mocap_outage"\nat = 3.2\n'
                 'duration = inf\ntrigger = "enable"\n[[fault]]\nkind = "impulse"\n'
                 'force = [0.0, 0.0, 0.01]\nduration = 0.02\n'
                 % (REPO / "configs/scenarios/nominal.toml"))
    sc = load_scenario(str(p))
    assert [x.kind for x in sc.faults] == ["mocap_outage", "impulse"]
    assert sc.faults[1].force == (0.0, 0.0, 0.01)


@pytest.mark.parametrize("name", ["fault_mocap_outage_50ms", "fault_mocap_outage_500ms",
                                  "fault_mocap_outage_permanent", "fault_mocap_loss_bursts",
                                  "fault_mocap_delay_spike", "fault_mocap_storm",
                                  "fault_dac_sync_lost", "fault_flip_impulse"])
def test_shipped_fault_scenarios_load(name: str) -> None:
    sc = load_scenario(name)
    assert sc.faults and sc.tether == load_scenario("nominal").tether


# ------------------------------------------------------------------ shell control and CLI


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()
    return port


def test_shell_control_requests() -> None:
    core = _with_faults(Fault("impulse", duration=0.1, trigger="manual", name="kick",
                              force=(0.0, 0.0, 1e-3)))
    sh = EmulatorShell(core, ShellConfig(), ("127.0.0.1", _free_port()),
                       ("127.0.0.1", _free_port()), ("127.0.0.1", _free_port()),
                       control=("127.0.0.1", _free_port()))
    try:
        assert sh.handle_control(b'{"fire": "kick"}', 0.0) == {"ok": True, "fired": 1,
                                                               "t": 0.0}
        r = sh.handle_control(b'{"inject": {"kind": "mocap_outage", "duration": 0.5}}', 0.0)
        assert r["ok"] and core.faults.active("mocap_outage", 0.1)
        assert sh.handle_control(b'{"restart": 0.05}', 0.0)["ok"]
        assert not sh.handle_control(b"garbage", 0.0)["ok"]
        assert not sh.handle_control(b'{"inject": {"kind": "meteor"}}', 0.0)["ok"]
        sh.restart_now()
        assert [a["kind"] for a in core.faults.log] == ["impulse", "mocap_outage",
                                                        "emulator_restart",
                                                        "emulator_restart"]
    finally:
        sh.close()


def test_start_position_and_start_state(tmp_path: Path) -> None:
    args = build_parser().parse_args(["--config", "c", "--start-position", "0.1", "-0.2",
                                      "0"])
    x = start_state(args)
    assert x is not None and np.allclose(x[0:3], [0.1, -0.2, 0.0]) and x[6] == 1.0
    core = make_core(scenario("ideal"), x0=x)
    assert core.contact and np.allclose(core.x[0:3], [0.1, -0.2, 0.0])
    # a truth log of a flying robot: the restarted emulator resumes from its last sample
    fly = make_core(scenario("ideal"), x0=airborne(0.4, v=(0.3, 0.0, 0.0)))
    w = TruthWriter(tmp_path / "t.mcap")
    for i in range(1, 6):
        fly.advance(0.01 * i)
        w.sample(fly)
    w.close()
    args = build_parser().parse_args(["--config", "c", "--start-state", str(tmp_path / "t.mcap")])
    x = start_state(args)
    assert x is not None and np.allclose(x, fly.x)
    resumed = make_core(scenario("ideal"), x0=x, t0=5.0)
    assert not resumed.contact and resumed.dac.k_next == math.ceil(
        resumed.dac.dac_time(5.0) * 330 - 1e-9)
