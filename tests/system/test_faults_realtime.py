"""Faults against the real processes on loopback: each fault of docs/operations.md, flown.

These flights are judged on flight quality and timing, which a shared host under load cannot
give: all but the last (the server killed mid-flight, whose flight log must read back) are
marked `realtime` and left out of `make test`; `make test-realtime` runs them (on a quiet
host). `make test` flies the same faults in lockstep (tests/hil/test_faults_lockstep.py), which
judges the mode logic, estimator, frame clock and phase lock on a virtual clock.

One flight server runs for the whole module (bench/session.py's `Session`); the plant emulator
is restarted per case (a fresh robot resting at the start point, its own truth log and
summary) and faults are injected through its control socket during a saccade (at 2.1 s
after `fly`, inside the maneuver segment 2.07-2.54 s) or by signals. After every case the
server's flight log is read back (unfinished, while the server runs) and must hold every
tick the scheduler ran up to the fault or the kill. 127.0.0.1 only; the processes request
SCHED_FIFO and one core each (the lab setting; refused quietly elsewhere). As in
tests/system/test_flight_server.py, the DAC-sync timeout is 200 ms instead of 50 ms: this
VM is shared and stalls the emulator for tens of ms now and then; the tests judge the
behaviour, bench/soak.py the timing with the shipped values.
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
from tests.support.faultcases import BENIGN, IMPULSE, T_FAULT, inverted_time

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]
LENIENT = {("server.phaselock", "lost_timeout_ms"): 200.0}
SACCADE = load_reference(REPO / "references" / "saccade.npz")
FLIP = load_reference(REPO / "references" / "flip.npz")
MAX_LOG_S = 45.0  # a new server (and flight log) after this long: logs read back quickly
WATCHDOG = 0.05 + 0.1  # emulator DAC watchdog timeout + ramp (configs/scenarios/nominal.toml)


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Session]:
    s = Session(tmp_path_factory.mktemp("faults"), overrides=LENIENT)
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
    return fly_expect(rig, ["TRACKING", "LANDED"], None)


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
    scheduler skipped (overruns), up to the last snapshot."""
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
    upto = t <= t_last + 0.0005
    cont = tick_continuity(t[upto], log.ticks["tick_late_us"][upto])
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


HOST_EVENTS = frozenset({"mocap_lost", "dac_lost"})
"""Watchdog events the short mocap faults cannot raise (none reaches the 100 ms mocap
timeout, none touches the DAC): raised during them, they are a stall of this shared host."""


def first_deviation(log: FlightLog, fl: Flight, expected: list[str],
                    host: frozenset[str] = frozenset()) -> float | None:
    """Host time of the first mode change of the flight that departs from `expected`
    (-1.0 when that change was raised by one of the `host` events, or is the abort of a
    DAC relock)."""
    seq: list[str] = []
    for e in log.events:
        if e["kind"] != "mode" or not fl.t_fly - 0.1 <= e["t"] <= fl.t_end + 0.01:
            continue
        m = base_mode(str(e["detail"]["mode"]))
        if seq and seq[-1] == m:
            continue
        seq.append(m)
        if len(seq) > len(expected) or seq[-1] != expected[len(seq) - 1]:
            ev = str(e["detail"].get("event"))
            if ev in host or "DAC restarted" in str(e["detail"].get("why")):
                return -1.0
            return float(e["t"])
    return None


def fly_expect(rig: Session, expected: list[str], window: tuple[float, float] | None,
               at_start: Any = None, attempts: int = 3, ref: Any = SACCADE,
               host: frozenset[str] = HOST_EVENTS, **kw: Any) -> dict[str, Any]:
    """Fly until the modes are `expected`, at most `attempts` times, repeating only when
    the first departure from them cannot be the injected fault's: it happened outside
    `window` (s after `fly`, widened by 0.3 s; None: no fault, any departure), or it was
    raised by one of the `host` events. Such a departure is this shared host stalling a
    process past a watchdog (the watchdog then did its job); the attempts made are in
    r["attempts"]."""
    r: dict[str, Any] = {}
    for k in range(attempts):
        if k:
            rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)  # the robot at the start
        fl = rig.fly(at_start=at_start, **kw)
        r = evaluate(rig, fl, ref)
        r["attempts"] = k + 1
        t_dev = first_deviation(r["log"], fl, expected, host)
        if t_dev is None:
            return r
        if window is not None and t_dev > 0 \
                and window[0] - 0.05 <= t_dev - fl.t_fly <= window[1] + 0.3:
            return r  # the fault's doing: report it
    return r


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


@pytest.mark.realtime
def test_clean_saccade_reference(clean: dict[str, Any]) -> None:
    assert clean["modes"] == ["TRACKING", "LANDED"], clean["modes"]
    assert clean["metrics"]["success"], clean["metrics"]
    assert clean["metrics"]["rms_position_cm"] < 3.0
    landed_upright(clean)
    check_log_complete(clean["log"])


# --------------------------------------------------------------------------- mocap: coasted


@pytest.mark.realtime
@pytest.mark.parametrize("case", sorted(BENIGN))
def test_mocap_fault_is_coasted(rig: Session, clean: dict[str, Any], case: str) -> None:
    """Short mocap faults: the UKF coasts, no mode change, the flight keeps its accuracy."""
    rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
    before = rig.status()["mocap"]

    def start(t_fly: float) -> None:
        for f in BENIGN[case]:
            rig.emu({"inject": f})

    lo = min(float(f["at"]) for f in BENIGN[case])
    hi = max(float(f["at"]) + float(f["duration"]) for f in BENIGN[case])
    r = fly_expect(rig, ["TRACKING", "LANDED"], (lo, hi), at_start=start)
    fl = r["flight"]
    after = rig.status()["mocap"]
    assert r["modes"] == ["TRACKING", "LANDED"], r["modes"]
    assert r["metrics"]["success"], r["metrics"]
    # frames held back 20 ms are stamped at their time by the frame clock, not taken as
    # current (which cost 2.3-5.9 cm of RMS error; bench/frame_clock.py, docs/benchmarks.md)
    assert r["metrics"]["rms_position_cm"] < clean["metrics"]["rms_position_cm"] + 1.0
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


# --------------------------------------------------------------------------- mocap: watchdogs


@pytest.mark.realtime
def test_mocap_outage_500ms_recovery_then_lands_or_is_killed(rig: Session) -> None:
    """500 ms without poses in the fastest part of the saccade: RECOVERY at 100 ms on the
    coasting estimate, blind descent from 500 ms; the poses come back and the fallback
    lands, or, when the coasting estimate has let the robot drift off (no onboard sensing:
    at 1 m/s the estimate is worthless within a few hundred ms), the geofence or the
    recovery timeout kills it. Either way it ends on the ground, undriven or landed."""
    rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
    fl = rig.fly("saccade", at_start=inject(
        rig, {"kind": "mocap_outage", "at": T_FAULT, "duration": 0.5}))
    r = evaluate(rig, fl)
    log = r["log"]
    assert r["modes"][:2] == ["TRACKING", "RECOVERY"], r["modes"]
    t_rec = event_t(log, "RECOVERY", fl.t_fly)
    assert 0.09 < t_rec - (fl.t_fly + T_FAULT) < 0.2  # mocap_timeout 100 ms
    assert r["modes"][-1] in ("LANDED", "KILLED"), r["modes"]
    if r["modes"][-1] == "LANDED":
        landed_upright(r)
    else:
        t_kill = event_t(log, "KILLED", fl.t_fly)
        assert t_kill - t_rec < 3.0 + 0.1  # recovery_timeout
        truth = r["truth"]
        later = truth["t"] > t_kill + 0.01
        assert later.sum() > 50 and np.all(truth["amplitudes"][later] == 0.0)
    check_log_complete(log)


@pytest.mark.realtime
def test_mocap_lost_for_good_ends_killed_and_undriven(rig: Session) -> None:
    rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
    fl = rig.fly("saccade", at_start=inject(
        rig, {"kind": "mocap_outage", "at": T_FAULT, "duration": float("inf")}))
    assert fl.final_mode == "KILLED"
    time.sleep(0.5)
    r = evaluate(rig, fl)
    log = r["log"]
    assert r["modes"][:2] == ["TRACKING", "RECOVERY"] and r["modes"][-1] == "KILLED"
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


@pytest.mark.realtime
def test_dac_sync_lost_kills_with_zero_amplitudes(rig: Session) -> None:
    rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
    fl = rig.fly("saccade", at_start=inject(
        rig, {"kind": "dac_sync_lost", "at": T_FAULT, "duration": float("inf")}))
    assert fl.final_mode == "KILLED"
    time.sleep(0.5)
    r = evaluate(rig, fl)
    log = r["log"]
    assert r["modes"] == ["TRACKING", "KILLED"], r["modes"]
    t_kill = event_t(log, "KILLED", fl.t_fly)
    assert 0.19 < t_kill - (fl.t_fly + T_FAULT) < 0.4  # lost_timeout 200 ms (LENIENT)
    after = log.ticks["t"] >= t_kill
    assert np.all(np.asarray(log.ticks["amps"])[after] == 0.0)
    truth = r["truth"]
    later = truth["t"] > t_kill + WATCHDOG + 0.01  # no commands: the DAC watchdog ramps down
    assert later.sum() > 100 and np.all(truth["amplitudes"][later] == 0.0)
    check_log_complete(log)


@pytest.mark.realtime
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


@pytest.mark.realtime
def test_emulator_restart_in_place_mid_flight_lands(rig: Session) -> None:
    """SIGHUP: the DAC restarts (new epoch, cycle count from 0) while flying: the phase lock
    detects it and relocks, and the core hands over to the fallback, which lands."""
    rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
    c0 = dac_counters(rig)

    def hup(t_fly: float) -> None:
        time.sleep(max(0.0, t_fly + T_FAULT - time.monotonic()))
        assert rig.emulator is not None
        rig.emulator.proc.send_signal(signal.SIGHUP)

    r = fly_expect(rig, ["TRACKING", "RECOVERY", "LANDING", "LANDED"], (T_FAULT, T_FAULT),
                   at_start=hup)
    fl = r["flight"]
    c1 = dac_counters(rig)
    assert c1["relocks"] >= c0["relocks"] + 1 or r["attempts"] > 1
    assert r["modes"] == ["TRACKING", "RECOVERY", "LANDING", "LANDED"], \
        "; ".join(f"{e['t'] - fl.t_fly:.3f} s {e['detail']}" for e in r["log"].events
                  if e["kind"] == "mode" and e["t"] > fl.t_fly)
    why = [e["detail"].get("why") for e in r["log"].events if e["kind"] == "mode"
           and e["t"] > fl.t_fly and base_mode(e["detail"]["mode"]) == "RECOVERY"]
    assert why and "DAC restarted" in str(why[0])
    landed_upright(r)
    check_log_complete(r["log"])


@pytest.mark.realtime
def test_emulator_process_restarted_mid_flight_is_killed_safely(rig: Session) -> None:
    """The emulator process dies mid-flight and is started again from its truth log: the
    server declares the DAC lost (KILLED) and, once the new DAC is back and relocked, keeps
    it killed (every command carries FLAG_KILL): the robot is never driven again."""
    rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
    old = rig.emulator
    assert old is not None

    def die(t_fly: float) -> None:
        time.sleep(max(0.0, t_fly + T_FAULT - time.monotonic()))
        old.proc.kill()

    rig.to_armed()
    time.sleep(0.2)
    rig.ctl("fly", {"name": "saccade", "controller": "baseline"})
    t_fly = time.monotonic()
    die(t_fly)
    t_die = time.monotonic()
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
    assert 0.15 < t_kill - t_die < 0.5
    truth = read_truth(new.truth)
    assert truth["t"].size > 300
    assert truth["p"][0, 2] > 0.01  # it came back in the air, from the old truth
    assert np.all(truth["amplitudes"] == 0.0)
    check_log_complete(log)
    rig.ctl("reset")
    assert rig.mode() == "IDLE"


# --------------------------------------------------------------------------- control port


@pytest.mark.realtime
def test_control_port_flood_keeps_schedule_and_accuracy(rig: Session,
                                                       clean: dict[str, Any]) -> None:
    def flooded_flight() -> tuple[dict[str, Any], dict[str, Any], dict[str, Any], Flight,
                                  dict[str, Any]]:
        rig.restart_emulator("nominal", max_log_s=MAX_LOG_S)
        c0 = rig.status()["server"]["control"]
        flood = Flood(rig.address, rig.ctl_cfg.secret, rate=10000.0, seconds=5.5, sources=4)
        fl = rig.fly("saccade", at_start=lambda t: flood.start())
        sent = flood.join()
        c1 = rig.status()["server"]["control"]
        return c0, c1, sent, fl, evaluate(rig, fl)

    c0, c1, sent, fl, r = flooded_flight()
    if first_deviation(r["log"], fl, ["TRACKING", "LANDED"], HOST_EVENTS) == -1.0:
        # a watchdog detour: repeat once to tell a host stall from the flood's doing
        c0, c1, sent, fl, r = flooded_flight()
    assert sent["sent"] is not None and sent["sent"] >= 50000, sent
    # the server reads control datagrams only in the slack after a tick, and keeps up
    received = c1["received"] - c0["received"]
    assert received > 0.8 * sent["sent"], (received, sent)
    assert c1["rate_limited"] - c0["rate_limited"] > 0.9 * received
    assert r["modes"] == ["TRACKING", "LANDED"], r["modes"]
    assert r["metrics"]["success"]
    assert r["metrics"]["rms_position_cm"] < clean["metrics"]["rms_position_cm"] + 0.5
    # no tick was held as long as the 50 ms the DAC watchdogs allow. How much the flood adds
    # to the tick lateness is a timing figure of this shared host, measured side by side
    # with clean flights by bench/control_flood.py (docs/benchmarks.md), not asserted here.
    late = np.asarray(r["late_us"])
    assert float(np.nanmax(late)) < 50_000.0, float(np.nanmax(late))
    check_log_complete(r["log"])


# --------------------------------------------------------------------------- flip


@pytest.mark.realtime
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


NN_IMPULSE_GAIN = 1.5
"""The nn flip's jerk is IMPULSE times this. With IMPULSE itself the policy rode the jerk
out in 2 of ~35 real-time flights: back inside its tube before exit_after_s (50 ms), so no
hand-over to test; at 1.5x all of 12 measured flights left the tube for good (deepest margin
-1.6 to -3.3, against -0.6 to -1.7) and landed on the fallback."""


@pytest.mark.realtime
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
