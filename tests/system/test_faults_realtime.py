"""Faults against the real processes on loopback: each fault of docs/operations.md, flown.

Each fault is flown once, at the shipped timeouts (the DAC-sync timeout 50 ms), and its test
asserts the one outcome docs/operations.md documents for it: a flight that departs from it
fails, whatever the host did (no retry). The flight-quality figures (RMS error against the
clean flight, the tick lateness under a flood) are separate tests marked `timing`, which
tests/conftest.py reports skipped when they fail under measured hypervisor steal; the
functional tests never skip. The flooded flight alone runs with `make test-realtime` (its
docstring says why). tests/hil/test_faults_lockstep.py flies the same faults in
lockstep on a virtual clock.

One flight server runs for the whole module (bench/session.py's `Session`); the plant emulator
is restarted per case (a fresh robot resting at the start point, its own truth log and
summary) and faults are injected through its control socket during a saccade (at 2.1 s
after `fly`, inside the maneuver segment 2.07-2.54 s) or by signals. After every case the
server's flight log is read back (unfinished, while the server runs) and must hold every
tick the scheduler ran up to the fault or the kill. 127.0.0.1 only; the processes request
SCHED_FIFO and one core each (the lab setting; refused quietly elsewhere).
"""

from __future__ import annotations

import math
import signal
import sys
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from protocol import REPO

sys.path.insert(0, str(REPO / "bench"))

from figures import tick_continuity
from flood import Flood
from session import Flight, Session

from hil import base_mode, flight_metrics, flight_record
from plant_emulator import read_truth
from protocol import FlightLog, load_reference, read_flight_log
from tests.support.faultcases import BENIGN, IMPULSE, NN_IMPULSE_GAIN, T_FAULT, inverted_time

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]
SACCADE = load_reference(REPO / "references" / "saccade.npz")
FLIP = load_reference(REPO / "references" / "flip.npz")
MAX_LOG_S = 45.0  # a new server (and flight log) after this long: logs read back quickly
WATCHDOG = 0.05 + 0.1  # emulator DAC watchdog timeout + ramp (configs/scenarios/nominal.toml)


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Session]:
    s = Session(tmp_path_factory.mktemp("faults"))
    try:
        s.start_emulator("nominal")
        s.start_server()
        s.wait_ready(60.0)
        yield s
    finally:
        s.close()


@pytest.fixture(scope="module")
def clean(rig: Session) -> dict[str, Any]:
    """The same saccade without any fault: the reference for accuracy and timing."""
    return fly_once(rig)


# --------------------------------------------------------------------------- helpers


def inject(rig: Session, fault: dict[str, Any]) -> Any:
    return lambda t_fly: rig.emu({"inject": fault})


def modes_between(log: FlightLog, t0: float, t1: float) -> list[str]:
    out: list[str] = []
    for e in log.events:
        if e["kind"] == "mode" and t0 <= e["t"] <= t1:
            m = base_mode(str(e["detail"]["mode"]))
            if not out or out[-1] != m:
                out.append(m)
    return out


def event_t(log: FlightLog, mode: str, after: float) -> float:
    for e in log.events:
        if e["kind"] == "mode" and base_mode(e["detail"]["mode"]) == mode and e["t"] >= after:
            return float(e["t"])
    raise AssertionError(f"no {mode} after {after}")


def check_log_complete(log: FlightLog, t_until: float | None = None) -> dict[str, Any]:
    """Nothing lost: every tick the scheduler ran up to each /status snapshot (up to
    t_until) is a row of the log (rows with t <= snapshot time == its tick count), the rows
    are in order, and the grid ticks absent between them are exactly the ticks the
    scheduler skipped (overruns), up to the last snapshot (and the row after it)."""
    t = log.ticks["t"]
    assert t.size > 0
    start = next(e["t"] for e in log.events if e["kind"] == "start")
    snaps = [s for s in log.status if s.get("server", {}).get("uptime_s")]
    if t_until is not None:
        snaps = [s for s in snaps if start + s["server"]["uptime_s"] <= t_until]
    assert snaps
    for s in snaps:
        ts = start + s["server"]["uptime_s"]
        rows = int(np.searchsorted(t, ts + 0.0005, side="right"))
        assert abs(rows - s["tick"]["count"]) <= 2, (rows, s["tick"]["count"])
    t_last = start + snaps[-1]["server"]["uptime_s"]
    # A snapshot counts the ticks skipped after the last tick before it (the scheduler
    # counts a skip when that tick ends); those grid ticks show as absent only against the
    # next row, so the row after the snapshot closes the comparison.
    upto = min(int(np.searchsorted(t, t_last + 0.0005, side="right")) + 1, t.size)
    cont = tick_continuity(t[:upto], log.ticks["tick_late_us"][:upto])
    assert cont["backwards"] == 0
    skipped = snaps[-1]["tick"]["skipped"]
    assert abs(cont["missing"] - skipped) <= 2, (cont, skipped)
    return cont


def evaluate(rig: Session, fl: Flight, ref: Any = SACCADE) -> dict[str, Any]:
    """Flight metrics of one flight (truth of the current emulator, the window of the
    server log that belongs to this flight), its modes, its tick lateness and its log."""
    time.sleep(1.2)  # the truth log is flushed every second
    assert rig.emulator is not None
    log = read_flight_log(rig.flight_log)
    truth = read_truth(rig.emulator.truth)
    t = log.ticks["t"]
    w = (t >= fl.t_fly - 0.3) & (t <= fl.t_end)
    ticks = {k: v[w] for k, v in log.ticks.items()}
    rec, win = flight_record(ticks, log.status, truth, None, ref)
    m = flight_metrics(rec, ref)
    tilt_end = _tilt(truth["q"][-1])
    return {"log": log, "truth": truth, "metrics": m, "window": win,
            "modes": modes_between(log, fl.t_fly - 0.1, fl.t_end + 0.01),
            "late_us": ticks["tick_late_us"], "tilt_end": tilt_end, "flight": fl}


def fly_once(rig: Session, at_start: Any = None, ref: Any = SACCADE,
             **kw: Any) -> dict[str, Any]:
    """Fly once (the emulator restarted first when the robot is not on its start point) and
    evaluate the flight: one flight, whatever happens in it."""
    fl = rig.fly(at_start=at_start, **kw)
    return evaluate(rig, fl, ref)


def mode_story(r: dict[str, Any]) -> str:
    """The flight's mode changes after `fly` (s) with their reasons, and its worst tick:
    what a failed assertion prints."""
    fl = r["flight"]
    late = np.asarray(r["late_us"])
    return "; ".join(f"{e['t'] - fl.t_fly:.3f} s {e['detail']}" for e in r["log"].events
                     if e["kind"] == "mode" and e["t"] > fl.t_fly - 0.1) + \
        f"; worst tick {float(np.nanmax(late)) / 1e3 if late.size else math.nan:.1f} ms late"


def _tilt(q: np.ndarray) -> float:
    b3z = 1.0 - 2.0 * (q[..., 1] ** 2 + q[..., 2] ** 2)
    return float(np.degrees(np.arccos(np.clip(b3z, -1.0, 1.0))))


def landed_upright(r: dict[str, Any]) -> None:
    truth = r["truth"]
    assert bool(truth["contact"][-1]) and r["tilt_end"] < 10.0, r["tilt_end"]


def stall_cycles(t_server: np.ndarray, summary: dict[str, Any], t0: float, t1: float) -> int:
    """DAC cycles in [t0, t1] (host s) that a stall of the server (a tick gap over 1 ms: no
    command sent) or of the emulator (a send over 1 ms late) may have left without a
    command: ceil(stall / cycle period) per stall."""
    period = 1.0 / 330.0
    t = t_server[(t_server >= t0) & (t_server <= t1)]
    gaps = np.diff(t)
    n = int(np.sum(np.ceil(gaps[gaps > 1e-3] / period)))
    for t_stall, late in summary["stalls"]["episodes"]:
        if t0 <= t_stall <= t1:
            n += math.ceil(late / period)
    return n


def dac_counters(rig: Session) -> dict[str, int]:
    d = rig.status()["dac"]
    return {k: int(d[k]) for k in ("applied", "late", "missed", "relocks")}


# --------------------------------------------------------------------------- the clean flight


def test_clean_saccade_flies_and_lands(clean: dict[str, Any]) -> None:
    assert clean["modes"] == ["TRACKING", "LANDED"], mode_story(clean)
    assert clean["metrics"]["success"], clean["metrics"]
    landed_upright(clean)
    check_log_complete(clean["log"])


@pytest.mark.timing
def test_clean_saccade_accuracy(clean: dict[str, Any]) -> None:
    assert clean["metrics"]["rms_position_cm"] < 3.0, clean["metrics"]


# --------------------------------------------------------------------------- mocap: coasted

_COASTED: dict[str, tuple[dict[str, Any], dict[str, Any], dict[str, Any]]] = {}


def coasted(rig: Session, case: str) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """The saccade flown once with the short mocap fault `case` (cached for the module):
    (flight, mocap status before, after)."""
    if case not in _COASTED:
        rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
        before = rig.status()["mocap"]

        def start(t_fly: float) -> None:
            for f in BENIGN[case]:
                rig.emu({"inject": f})

        r = fly_once(rig, at_start=start)
        _COASTED[case] = (r, before, rig.status()["mocap"])
    return _COASTED[case]


@pytest.mark.parametrize("case", sorted(BENIGN))
def test_mocap_fault_is_coasted(rig: Session, case: str) -> None:
    """Short mocap faults: the UKF coasts, no mode change, the flight succeeds."""
    r, before, after = coasted(rig, case)
    fl = r["flight"]
    assert r["modes"] == ["TRACKING", "LANDED"], mode_story(r)
    assert r["metrics"]["success"], r["metrics"]
    landed_upright(r)
    check_log_complete(r["log"])
    age = r["log"].ticks["mocap_age"][(r["log"].ticks["t"] >= fl.t_fly)
                                      & (r["log"].ticks["t"] <= fl.t_end)]
    assert np.nanmax(age) < 0.1  # never reached the mocap timeout
    if case == "outage_50ms":
        assert np.nanmax(age) > 0.04  # the outage happened
    if case == "delay_spike_20ms":  # the spike happened and its frames were restamped
        assert after["frame_clock"]["late"] > before["frame_clock"]["late"]
        assert after["frame_clock"]["max_lateness_ms"] > 15.0
    if case == "storm":
        assert after["duplicates"] - before["duplicates"] > 500
        assert after["out_of_order"] > before["out_of_order"]


@pytest.mark.timing
@pytest.mark.parametrize("case", sorted(BENIGN))
def test_mocap_fault_keeps_the_accuracy(rig: Session, clean: dict[str, Any],
                                        case: str) -> None:
    """Frames held back 20 ms are stamped at their time by the frame clock, not taken as
    current (which cost 2.3-5.9 cm of RMS error; bench/frame_clock.py, docs/benchmarks.md):
    within 1 cm RMS of the clean flight."""
    r, _, _ = coasted(rig, case)
    assert r["metrics"]["rms_position_cm"] < clean["metrics"]["rms_position_cm"] + 1.0


# --------------------------------------------------------------------------- mocap: watchdogs


T_HOVER_OUTAGE = 1.5
"""s after `fly`: the saccade's hover before its maneuver (1.4-2.07 s, at rest)."""


def test_mocap_outage_400ms_in_hover_recovery_then_lands(rig: Session) -> None:
    """400 ms without poses while the saccade holds its hover: RECOVERY at 100 ms on the
    coasting estimate, upright already, so LANDING; blind descent once the filter gives up
    its coast (300 ms); the poses come back and it lands (docs/operations.md). In a fast
    segment the robot may instead leave the geofence blind and be killed (seen here once at
    the saccade's 2.1 s, where lockstep lands): that case has two documented outcomes and is
    flown in lockstep only."""
    rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
    fl = rig.fly("saccade", at_start=inject(
        rig, {"kind": "mocap_outage", "at": T_HOVER_OUTAGE, "duration": 0.4}))
    r = evaluate(rig, fl)
    log = r["log"]
    assert r["modes"] == ["TRACKING", "RECOVERY", "LANDING", "LANDED"], mode_story(r)
    t_rec = event_t(log, "RECOVERY", fl.t_fly)
    assert 0.09 < t_rec - (fl.t_fly + T_HOVER_OUTAGE) < 0.2  # mocap_timeout 100 ms
    landed_upright(r)
    check_log_complete(log)


def test_mocap_lost_for_good_ends_killed_and_undriven(rig: Session) -> None:
    rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
    fl = rig.fly("saccade", at_start=inject(
        rig, {"kind": "mocap_outage", "at": T_FAULT, "duration": float("inf")}))
    assert fl.final_mode == "KILLED"
    time.sleep(0.5)
    r = evaluate(rig, fl)
    log = r["log"]
    assert r["modes"] == ["TRACKING", "RECOVERY", "LANDING", "KILLED"], mode_story(r)
    t_kill = event_t(log, "KILLED", fl.t_fly)
    assert 1.9 < t_kill - (fl.t_fly + T_FAULT) < 2.3  # mocap_kill_after 2 s
    t = log.ticks["t"]
    after = t >= t_kill
    assert after.sum() > 100
    assert np.all(np.asarray(log.ticks["amps"])[after] == 0.0)
    truth = r["truth"]
    later = truth["t"] > t_kill + 0.01  # FLAG_KILL zeroes at its arrival (next tick)
    assert later.sum() > 100 and np.all(truth["amplitudes"][later] == 0.0)
    check_log_complete(log)


# --------------------------------------------------------------------------- DAC


def test_dac_sync_lost_kills_with_zero_amplitudes(rig: Session) -> None:
    rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
    fl = rig.fly("saccade", at_start=inject(
        rig, {"kind": "dac_sync_lost", "at": T_FAULT, "duration": float("inf")}))
    assert fl.final_mode == "KILLED"
    time.sleep(0.5)
    r = evaluate(rig, fl)
    log = r["log"]
    assert r["modes"] == ["TRACKING", "KILLED"], mode_story(r)
    t_kill = event_t(log, "KILLED", fl.t_fly)
    assert 0.045 < t_kill - (fl.t_fly + T_FAULT) < 0.15  # lost_timeout 50 ms
    after = log.ticks["t"] >= t_kill
    assert np.all(np.asarray(log.ticks["amps"])[after] == 0.0)
    truth = r["truth"]
    later = truth["t"] > t_kill + WATCHDOG + 0.01  # no commands: the DAC watchdog ramps down
    assert later.sum() > 100 and np.all(truth["amplitudes"][later] == 0.0)
    check_log_complete(log)


def test_dac_drift_100ppm_phase_lock_holds(rig: Session) -> None:
    rig.restart_emulator("dac_drift_100ppm", max_log_s=MAX_LOG_S)
    time.sleep(1.0)  # a full fit window on the drifting clock
    t_c0 = time.monotonic()
    c0 = dac_counters(rig)
    fl = rig.fly("saccade")
    st = rig.status()["dac"]
    c1 = dac_counters(rig)
    t_c1 = time.monotonic()
    r = evaluate(rig, fl)
    summary = rig.stop_emulator()
    assert summary is not None and summary["scenario"] == "dac_drift_100ppm"
    assert r["modes"] == ["TRACKING", "LANDED"], r["modes"]
    # the fitted drift itself (st["drift_ppm"]) is not judged: over the 0.8 s fit window
    # the sync delay jitter of this loaded host moves it by +-100 ppm (measured); what
    # matters is that the lock holds and every cycle gets its command
    assert st["locked"] and not st["lost"]
    assert c1["relocks"] == c0["relocks"]
    applied = c1["applied"] - c0["applied"]
    missed = c1["missed"] - c0["missed"]
    # the window holds the flight (4.4 s): every cycle the DAC drove in it took a fresh
    # command (applied) or held the last one (missed); a command the DAC read after its
    # cycle had started ("late") is a repeat of one it already had, on this shared host
    # often: the server sends one every tick and the emulator reads between its spins
    assert applied + missed > 330 * 3.5, (c0, c1)
    # a drift the lock did not follow moves the phase 330 ns per cycle against a 700 us lead:
    # within a few seconds most cycles would be late or missed. Scheduling stalls of this
    # shared host miss a handful of cycles per minute in every flight, drift or not
    # (docs/benchmarks.md, real-time hover: 7 in 60 s), so the test allows the cycles that a
    # stall of either process can explain, and 0.5 % more, instead of requiring none.
    explained = stall_cycles(r["log"].ticks["t"], summary, t_c0, t_c1)
    assert missed <= explained + 0.005 * applied, (c0, c1, explained)
    landed_upright(r)


def test_emulator_restart_in_place_mid_flight_lands(rig: Session) -> None:
    """SIGHUP: the DAC restarts (new epoch, cycle count from 0) while flying: the phase lock
    detects it and relocks, and the core hands over to the fallback, which lands."""
    rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
    c0 = dac_counters(rig)

    def hup(t_fly: float) -> None:
        time.sleep(max(0.0, t_fly + T_FAULT - time.monotonic()))
        assert rig.emulator is not None
        rig.emulator.proc.send_signal(signal.SIGHUP)

    r = fly_once(rig, at_start=hup)
    fl = r["flight"]
    c1 = dac_counters(rig)
    assert c1["relocks"] >= c0["relocks"] + 1
    assert r["modes"] == ["TRACKING", "RECOVERY", "LANDING", "LANDED"], mode_story(r)
    why = [e["detail"].get("why") for e in r["log"].events if e["kind"] == "mode"
           and e["t"] > fl.t_fly and base_mode(e["detail"]["mode"]) == "RECOVERY"]
    assert why and "DAC restarted" in str(why[0])
    landed_upright(r)
    check_log_complete(r["log"])


def test_emulator_process_restarted_mid_flight_is_killed_safely(rig: Session) -> None:
    """The emulator process dies mid-flight and is started again from its truth log: the
    server declares the DAC lost (KILLED) and, once the new DAC is back and relocked, keeps
    it killed (every command carries FLAG_KILL): the robot is never driven again."""
    rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
    old = rig.emulator
    assert old is not None

    def die(t_fly: float) -> float:
        """Kill the emulator at T_FAULT; the time read just before the signal (a read after
        it can come late: this process may lose the CPU on the way)."""
        time.sleep(max(0.0, t_fly + T_FAULT - time.monotonic()))
        t = time.monotonic()
        old.proc.kill()
        return t

    rig.to_armed()
    time.sleep(0.2)
    rig.ctl("fly", {"name": "saccade", "controller": "baseline"})
    t_fly = time.monotonic()
    t_die = die(t_fly)
    old.proc.wait(5.0)
    rig.emulator = None
    rig.wait_mode({"KILLED"}, timeout=2.0, poll=0.02)
    new = rig.start_emulator("nominal", start_state=old.truth)
    rig.wait_ready(30.0)
    assert rig.mode() == "KILLED"
    time.sleep(1.5)
    st = rig.status()
    assert base_mode(st["mode"]) == "KILLED" and st["dac"]["locked"]
    log = read_flight_log(rig.flight_log)
    t_kill = event_t(log, "KILLED", t_fly)
    # lost_timeout 50 ms after the last sync, which left at most a DAC period before death
    assert 0.05 - 1 / 330 - 0.001 < t_kill - t_die < 0.15, t_kill - t_die
    truth = read_truth(new.truth)
    assert truth["t"].size > 300
    assert truth["p"][0, 2] > 0.01  # it came back in the air, from the old truth
    assert np.all(truth["amplitudes"] == 0.0)
    check_log_complete(log)
    rig.ctl("reset")
    assert rig.mode() == "IDLE"


# --------------------------------------------------------------------------- control port


_FLOODED: list[tuple[dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any]]] = []


def flooded(rig: Session) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any],
                                   dict[str, Any]]:
    """The saccade flown once under 10,000 datagrams/s from 16 loopback hosts (cached):
    (control counters before, after, what the flood sent, the flight)."""
    if not _FLOODED:
        rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
        c0 = rig.status()["server"]["control"]
        flood = Flood(rig.address, rig.ctl_cfg.secret, rate=10000.0, seconds=5.5, sources=16)
        fl = rig.fly("saccade", at_start=lambda t: flood.start())
        sent = flood.join()
        c1 = rig.status()["server"]["control"]
        _FLOODED.append((c0, c1, sent, evaluate(rig, fl)))
    return _FLOODED[0]


@pytest.mark.realtime
def test_control_port_flood_from_16_hosts_changes_nothing(rig: Session) -> None:
    """Kept out of `make test` (make test-realtime, a quiet host): in 10 runs of this module
    beside a busy process at the shipped 50 ms DAC-sync timeout, one flooded flight was
    KILLED for a lost DAC sync after a server tick 52 ms late (docs/operations.md); a test
    that fails one run in ten would block every landing. The flood's handling itself is
    tested without the flight in tests/flight_server/test_controlport.py and, flown,
    in tests/system/test_spoofing.py (land under junk from 64 hosts)."""
    c0, c1, sent, r = flooded(rig)
    assert sent["sent"] is not None and sent["sent"] >= 50000, sent
    # the server reads control datagrams only in the slack after a tick, and keeps up
    received = c1["received"] - c0["received"]
    assert received > 0.8 * sent["sent"], (received, sent)
    # over their hosts' buckets, or (bad-MAC and replayed kills) refused at the safety lane
    lane = sum(c1["refused"].get(k, 0) - c0["refused"].get(k, 0)
               for k in ("unauthenticated", "replayed"))
    assert c1["rate_limited"] - c0["rate_limited"] + lane > 0.9 * received, (c0, c1)
    assert r["modes"] == ["TRACKING", "LANDED"], mode_story(r)
    assert r["metrics"]["success"]
    check_log_complete(r["log"])


@pytest.mark.realtime
@pytest.mark.timing
def test_control_port_flood_keeps_schedule_and_accuracy(rig: Session,
                                                       clean: dict[str, Any]) -> None:
    """Within 0.5 cm RMS of the clean flight, and no tick held as long as the 50 ms the DAC
    watchdogs allow. How much the flood adds to the tick lateness is measured side by side
    with clean flights by bench/control_flood.py (docs/benchmarks.md), not asserted here."""
    _, _, _, r = flooded(rig)
    assert r["metrics"]["rms_position_cm"] < clean["metrics"]["rms_position_cm"] + 0.5
    late = np.asarray(r["late_us"])
    assert float(np.nanmax(late)) < 50_000.0, float(np.nanmax(late))


# --------------------------------------------------------------------------- flip


def test_flip_impulse_baseline_lands_upright(rig: Session) -> None:
    """The jerk of fault_flip_impulse while inverted; the baseline (no tube check)."""
    rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
    t_inv = inverted_time(FLIP)
    fl = rig.fly("flip", duration=FLIP.duration, at_start=inject(
        rig, {**IMPULSE, "at": t_inv - 0.02}))
    r = evaluate(rig, fl, FLIP)
    assert fl.final_mode == "LANDED", r["modes"]
    landed_upright(r)
    check_log_complete(r["log"])




@pytest.mark.skipif(not (REPO / "policies" / "flip.npz").exists(),
                    reason="policies/flip.npz not trained yet (rtmpc train flip): the nn "
                           "flip with the tube monitor needs it")
def test_flip_impulse_nn_tube_exit_falls_back_and_lands(rig: Session) -> None:
    rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
    t_inv = inverted_time(FLIP)
    c0 = rig.status()["counters"]
    jerk = {**IMPULSE, "at": t_inv - 0.02,
            "force": [NN_IMPULSE_GAIN * f for f in IMPULSE["force"]],
            "torque": [NN_IMPULSE_GAIN * m for m in IMPULSE["torque"]]}
    fl = rig.fly("flip", controller="nn", duration=FLIP.duration, at_start=inject(rig, jerk))
    c1 = rig.status()["counters"]
    r = evaluate(rig, fl, FLIP)
    assert c1["fallback_engaged"] > c0["fallback_engaged"]
    assert r["modes"][:2] == ["TRACKING", "RECOVERY"] and r["modes"][-1] == "LANDED"
    # the exit is the impulse's doing: the policy flew the flip inside its tube up to then
    t_exit = event_t(r["log"], "RECOVERY", fl.t_fly) - fl.t_fly
    assert t_exit >= t_inv - 0.02 - 0.005, f"tube exit at t = {t_exit:.3f} s, before the impulse"
    landed_upright(r)


# --------------------------------------------------------------------------- SIGKILL (last)


def test_server_sigkill_mid_flight_watchdog_zeroes(rig: Session) -> None:
    """Last: the server dies with SIGKILL while flying. The emulator's DAC watchdog zeroes
    the actuators within its timeout + ramp and its summary records the trip; the
    unfinished flight log reads back with every tick up to at most 1 s before the kill."""
    rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
    rig.to_armed()
    time.sleep(0.2)
    rig.ctl("fly", {"name": "saccade", "controller": "baseline"})
    t_fly = time.monotonic()
    time.sleep(max(0.0, t_fly + T_FAULT - time.monotonic()))
    t_kill = rig.kill_server()
    time.sleep(1.5)
    summary = rig.stop_emulator()
    assert summary is not None
    trips = summary["watchdog"]["events"]
    assert summary["watchdog"]["trips"] >= 1
    trip = [e for e in trips if e["t"] > t_kill]
    assert trip and trip[0]["t"] - t_kill < 0.05 + 2 / 330 + 0.02
    truth = read_truth(rig.emulators[-1].truth)
    later = truth["t"] > t_kill + WATCHDOG + 0.02
    assert later.sum() > 200 and np.all(truth["amplitudes"][later] == 0.0)
    log = read_flight_log(rig.flight_log)
    assert not log.complete
    t = log.ticks["t"]
    assert t[-1] > t_kill - 1.0, t_kill - t[-1]
    assert t[-1] > t_fly  # the flight itself is in the log
    check_log_complete(log, t_until=t_kill)
