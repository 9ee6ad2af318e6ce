"""Loopback integration: the real `flight-server` and `plant-emulator` as separate processes.

Flown through the control port as an operator would (bench/hover_rig.py's `Rig`):
a hover with every tick in the flight log, the status fields of `flightctl status --json`,
the ground truth of the emulator; then the watchdogs and signals: a mocap outage, the DAC
sync lost (both through UDP relays that can cut a stream), SIGINT while flying and a second
SIGINT. Everything binds to 127.0.0.1 on free ports. The processes request SCHED_FIFO (the
lab setting; ignored where the OS refuses), since this machine is shared with other jobs.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from protocol import REPO

sys.path.insert(0, str(REPO / "bench"))

from figures import hover_point
from host_witness import HostWitness
from hover_rig import Rig

from plant_emulator import read_truth
from protocol import FlightLog, read_flight_log

# a tick gap the server may cause itself (start-up aside): well below the DAC watchdogs' 50 ms
GAP_ALLOWANCE = 0.020


def host_froze(summary: dict[str, Any], t0: float, t1: float) -> bool:
    """The emulator (the other real-time process) stalled for at least half of the server's
    tick gap [t0, t1] (host monotonic s): its sends over that span were held back too."""
    for t_stall, late in summary["stalls"]["episodes"]:
        overlap = min(t1, t_stall + late) - max(t0, t_stall)
        if overlap >= 0.5 * (t1 - t0):
            return True
    return False


def kept_off(summary: dict[str, Any], witness: HostWitness, t0: float, t1: float,
             allowance: float = GAP_ALLOWANCE) -> str | None:
    """Why the server's tick gap [t0, t1] (s) is the host's doing, or None where it is not:
    the whole VM froze (the emulator stalled too), or the kernel's accounting of the server's
    tick thread (run-queue wait, the hypervisor's steal) or the witness's own lapse (its
    SCHED_FIFO thread kept off every CPU while the server did not hold them all: bench/
    host_witness.py) covers all of it but `allowance`."""
    if host_froze(summary, t0, t1):
        return "emulator stalled too"
    e = witness.explained(t0, t1)
    if e is not None and e.unexplained < allowance:
        return (f"wait {1e3 * e.wait:.1f} ms, steal {1e3 * e.steal:.0f} ms, "
                f"witness lapse {1e3 * e.lapse:.1f} ms")
    return None


pytestmark = pytest.mark.integration
FIFO = 20  # requested SCHED_FIFO priority (server; the emulator gets one less)

STATUS_FIELDS: dict[str, tuple[str, ...]] = {
    "tick": ("count", "late_p50_us", "late_p99_us", "late_p999_us", "late_max_us", "overruns"),
    "compute_us": ("p50", "p99", "max"),
    "mocap": ("received", "accepted", "rejected", "duplicates", "out_of_order", "gaps",
              "resyncs", "rate_hz"),
    "dac": ("sent", "late", "missed", "phase_err_p99_us"),
    "latency_us": ("mocap_to_dac_p50", "mocap_to_dac_p99"),
    "estimate": ("p", "v", "q", "omega", "tau_ext"),
}


def mode_events(log: FlightLog) -> list[str]:
    return [str(e["detail"]["mode"]).split("(")[0] for e in log.events if e["kind"] == "mode"]


def event_time(log: FlightLog, mode: str, after: float = -np.inf) -> float:
    for e in log.events:
        if e["kind"] == "mode" and e["detail"]["mode"] == mode and e["t"] > after:
            return float(e["t"])
    raise AssertionError(f"no mode event {mode} after {after}: {mode_events(log)}")


def tilt_deg(q: np.ndarray) -> np.ndarray:
    """Angle between body z and world z (deg) of quaternions (..., 4) [w, x, y, z]."""
    b3z = 1.0 - 2.0 * (q[..., 1] ** 2 + q[..., 2] ** 2)
    return np.degrees(np.arccos(np.clip(b3z, -1.0, 1.0)))


def takeoff_to_hover(rig: Rig) -> tuple[float, float]:
    """arm + takeoff; (operator time of takeoff, time HOVER was seen)."""
    rig.ctl("arm")
    t0 = time.monotonic()
    rig.ctl("takeoff")
    _, t_hover = rig.wait_mode("HOVER", timeout=10.0, poll=0.05)
    return t0, t_hover


def check_status_fields(st: dict[str, Any]) -> None:
    assert isinstance(st["mode"], str) and "trajectory" in st
    for block, keys in STATUS_FIELDS.items():
        missing = [k for k in keys if k not in st[block]]
        assert not missing, f"status.{block} lacks {missing}"
    for k in ("p", "v", "omega", "tau_ext"):
        assert len(st["estimate"][k]) == 3
    assert len(st["estimate"]["q"]) == 4


def _settled_index(truth: dict[str, Any], t_landed: float, settle: float = 0.3) -> int:
    """Truth sample `settle` s after LANDED (or the last one; it must follow LANDED)."""
    t = truth["t"]
    i = min(int(np.searchsorted(t, t_landed + settle)), len(t) - 1)
    assert t[i] > t_landed, "no ground truth after LANDED"
    return i


@pytest.mark.timeout(120)
def test_hover_through_the_control_port(tmp_path: Path) -> None:
    """The hover judged on function: the tick gaps are judged on a quiet host only (below)."""
    _hover(tmp_path, judge_gaps=False)


@pytest.mark.realtime
@pytest.mark.timing
@pytest.mark.timeout(120)
def test_hover_tick_gaps_are_the_hosts(tmp_path: Path) -> None:
    """The same hover with every tick gap of 20 ms or more attributed to the host. On this VM
    a gap of 20-30 ms has come with no trace in steal, run-queue wait or a witness on the other
    CPU, which nothing the guest reads can tell from the server blocking itself
    (docs/benchmarks.md, "Tick gaps"), so this runs with `make test-realtime` on a quiet host,
    not in `make test`."""
    _hover(tmp_path, judge_gaps=True)


def _hover(tmp_path: Path, judge_gaps: bool) -> None:
    rig = Rig(tmp_path, sched_fifo=FIFO)
    try:
        st0 = rig.start()
        assert rig.server is not None
        witness = HostWitness(rig.server.pid, sched_fifo=FIFO).start()
        assert st0["mode"] == "IDLE" and st0["estimate"]["healthy"]
        with pytest.raises(Exception, match="mode"):
            rig.ctl("takeoff")  # refused: not armed, and the reply names the mode
        t_takeoff, t_hover = takeoff_to_hover(rig)
        time.sleep(max(0.0, t_hover + 20.0 - time.monotonic()))
        cli = subprocess.run([sys.executable, "-m", "flight_server.client.flightctl", "--config",
                              str(rig.server_config), "--json", "status"],
                             cwd=REPO, capture_output=True, text=True, timeout=20)
        assert cli.returncode == 0, cli.stderr
        st = json.loads(cli.stdout.strip().splitlines()[-1])
        t_land = time.monotonic()
        rig.ctl("land")
        rig.wait_mode("LANDED", timeout=15.0, poll=0.05)
        rig.ctl("disarm")
        assert rig.mode() == "IDLE"
        time.sleep(0.5)  # resting on the ground in the truth log
        witness.stop()
        codes = rig.stop()
    finally:
        rig.close()
    assert codes == (0, 0), rig.output("server")[-2000:]
    assert witness.error is None and witness.samples > 1000, witness.error

    # -- status ---------------------------------------------------------------------------
    check_status_fields(st)
    assert st["mode"] == "HOVER"
    assert st["tick"]["count"] > 20000 and st["mocap"]["accepted"] > 0.9 * 400 * 20
    assert 300.0 < st["mocap"]["rate_hz"] < 500.0
    fc = st["mocap"]["frame_clock"]  # the frame clock found the cameras' 400 Hz
    assert fc["fitted"] and abs(fc["rate_hz"] - 400.0) < 0.5, fc
    assert st["dac"]["sent"] > 0 or st["server"]["dac_sent"] > 0
    assert st["latency_us"]["mocap_to_dac_p99"] is not None
    assert np.linalg.norm(np.array(st["estimate"]["p"]) - [0, 0, 0.1]) < 0.02

    # -- flight log: every tick, the modes in order ----------------------------------------
    log = read_flight_log(rig.log_path)
    assert log.complete
    t = log.ticks["t"]
    final = log.status[-1]
    assert t.size == final["tick"]["count"] == final["server"]["log"]["rows"]
    # the tick grid spans from the first tick's deadline to the last one's (a tick runs late
    # of its deadline by tick_late_us; the very first one after start-up often by many ms)
    deadline = t - log.ticks["tick_late_us"] * 1e-6
    span_ticks = (deadline[-1] - deadline[0]) * 1000.0 + 1
    skipped = final["tick"]["skipped"]
    # every tick run is logged, and the others are the ones the scheduler counted skipped
    # (how many it skips is a timing figure of this shared host: bench/realtime_hover.py)
    assert t.size + skipped == pytest.approx(span_ticks, abs=2)
    gaps = np.diff(t)
    assert np.all(gaps > 0)
    # after the first 0.5 s (first calls of the start-up): no tick gap near the 50 ms the
    # DAC watchdogs allow (how often the VM's host stalls delay a tick by a few ms is a
    # timing figure: bench/realtime_hover.py measures it, docs/benchmarks.md); a longer gap is
    # accepted only where the host kept the server off its CPU (the kernel's accounting of
    # its tick thread, or the emulator frozen at the same moment), which no server code can
    # cause or prevent: on this VM the hypervisor takes a vCPU away for ~35 ms at a time
    summary = json.loads(rig.summary_path.read_text())
    in_flight = t[1:] > t[0] + 0.5
    long_gaps = (np.flatnonzero(in_flight & (gaps >= GAP_ALLOWANCE)) if judge_gaps
                 else np.zeros(0, dtype=int))
    for i in long_gaps:
        assert kept_off(summary, witness, t[i], t[i + 1]), \
            f"tick gap {gaps[i]:.4f} s at t = {t[i]:.3f}, not the host's: " \
            f"{witness.explained(t[i], t[i + 1])}"
    # the operator's sequence; a mocap watchdog detour (RECOVERY, then LANDING again) is
    # accepted only where the log shows the stream really was silent past mocap_timeout (a
    # stall of the emulator on this shared machine)
    modes: list[str] = []
    for e in (e for e in log.events if e["kind"] == "mode"):
        m = str(e["detail"]["mode"])
        if e["detail"].get("event") == "mocap_lost":
            near = np.abs(t - e["t"]) < 0.005
            assert np.nanmax(log.ticks["mocap_age"][near]) > 0.1
            continue
        if not modes or modes[-1] != m:
            modes.append(m)
    assert modes == ["IDLE", "ARMED", "TAKEOFF", "HOVER", "LANDING", "LANDED", "IDLE"], \
        mode_events(log)
    requests = [e["detail"]["cmd"] for e in log.events if e["kind"] == "request"]
    assert requests == ["takeoff", "arm", "takeoff", "land", "disarm"]
    t_hover_log = event_time(log, "HOVER")
    assert abs(t_hover_log - t_hover) < 0.2

    # -- ground truth: held the hover point, landed upright, no crash -----------------------
    truth = read_truth(rig.truth_path)
    summary = json.loads(rig.summary_path.read_text())
    assert summary["crash"] is None
    p_hold = hover_point(truth, t_takeoff)
    tt = truth["t"]
    hov = (tt > t_hover_log + 2.0) & (tt < t_land)
    assert hov.sum() > 500 * 15
    # held it, rather than drifted off or oscillated: how precisely is an accuracy figure of
    # the real-time loop on this shared host (bench/realtime_hover.py: RMS 0.36-0.42 cm, max
    # 0.75-1.06 cm over 20 s; one fresh-clone run reached 1.34 cm), not a test assertion
    # a DAC watchdog trip while the host kept the server away (the emulator stalled too, or
    # steal and run-queue wait leave less than the 20 ms a server's own gap may take, too little
    # to trip a 50 ms watchdog) lets the robot sag: that second is not the controller's doing,
    # the rest of the hover is judged
    stalls = summary["stalls"]["episodes"]

    def host_trip(t_ev: float) -> bool:
        """A DAC watchdog trip at t_ev (s) while the host kept the server away: the emulator
        stalled just before, or the server's longest tick gap in the 0.1 s before was the
        host's."""
        if any(t_ev - 0.1 <= a <= t_ev and late >= 0.01 for a, late in stalls):
            return True
        before = np.flatnonzero((t > t_ev - 0.1) & (t <= t_ev))
        if before.size < 2:
            return False
        k = int(before[np.argmax(np.diff(t[before]))])
        return kept_off(summary, witness, t[k], t[k + 1]) is not None

    host_trips = [t_ev for t_ev, kind in zip(truth["event_t"], truth["event_kind"], strict=True)
                  if kind == "watchdog_trip" and host_trip(float(t_ev))]
    for t_ev in host_trips:
        hov &= ~((tt >= t_ev - 0.1) & (tt < t_ev + 1.0))
    err = np.linalg.norm(truth["p"][hov] - p_hold, axis=1)
    rms = float(np.sqrt(np.mean(err ** 2)))
    assert rms < 0.01, f"RMS hover error {100 * rms:.2f} cm"
    assert err.max() < 0.03, f"max hover error {100 * err.max():.2f} cm"
    end = tt > tt[-1] - 0.2
    assert np.all(truth["contact"][end])
    assert np.all(np.linalg.norm(truth["v"][end], axis=1) < 0.01)
    assert np.all(tilt_deg(truth["q"][end]) < 10.0)
    assert np.linalg.norm(truth["p"][-1, :2] - p_hold[:2]) < 0.02
    assert summary["touchdowns"] >= 1 and summary["takeoffs"] >= 1
    # DAC: missed and late cycles are counted by the emulator and reported by the server
    for k in ("missed", "late", "applied"):
        assert isinstance(summary["dac"][k], int) and summary["dac"][k] >= 0
        assert final["dac"][k] <= summary["dac"][k]
    assert summary["dac"]["applied"] > 0.9 * 330 * (t_land - t_takeoff)
    # the DAC watchdog only trips once the server has stopped sending (or the host kept it away)
    t_stop = max(e["t"] for e in log.events if e["kind"] == "stop")
    assert all(ev["t"] > t_land or any(abs(ev["t"] - h) < 1e-3 for h in host_trips)
               for ev in summary["watchdog"]["events"])
    assert t_stop > t_land


@pytest.mark.timeout(120)
def test_mocap_outage_then_dac_sync_lost(tmp_path: Path) -> None:
    """Mocap silent 300 ms while hovering -> RECOVERY, then (pose back, upright) LANDING and
    LANDED. Then a second takeoff and the DAC sync cut -> KILLED, amplitudes zero."""
    rig = Rig(tmp_path, sched_fifo=FIFO, relay=("mocap", "dac_sync"))
    try:
        rig.start()
        takeoff_to_hover(rig)
        time.sleep(1.0)
        t_cut = time.monotonic()
        rig.relays["mocap"].cut()
        time.sleep(0.3)
        rig.relays["mocap"].restore()
        rig.wait_mode("LANDED", timeout=15.0, poll=0.05)
        time.sleep(0.5)  # the drive is cut a few mm up: let it drop onto its legs first
        # second flight: the sync stream stops
        rig.ctl("takeoff")
        rig.wait_mode("HOVER", timeout=10.0, poll=0.05)
        time.sleep(0.5)
        t_sync_cut = time.monotonic()
        rig.relays["dac_sync"].cut()
        rig.wait_mode("KILLED", timeout=3.0, poll=0.02)
        time.sleep(0.5)
        codes = rig.stop()
    finally:
        rig.close()
    assert codes == (0, 0), rig.output("server")[-2000:]
    log = read_flight_log(rig.log_path)
    modes = mode_events(log)
    assert modes == ["IDLE", "ARMED", "TAKEOFF", "HOVER", "RECOVERY", "LANDING", "LANDED",
                     "TAKEOFF", "HOVER", "KILLED"], modes
    t_rec = event_time(log, "RECOVERY")
    # mocap_timeout is 100 ms; the relay drops frames already on their way
    assert 0.08 < t_rec - t_cut < 0.25
    t_kill = event_time(log, "KILLED")
    assert 0.045 < t_kill - t_sync_cut < 0.15  # lost_timeout 50 ms
    st = log.status[-1]
    assert st["dac"]["lost"] and any(e["why"] == "DAC sync lost" for e in st["events"])
    ticks = log.ticks
    killed = ticks["t"] >= t_kill
    assert np.all(np.asarray(ticks["amps"])[killed] == 0.0)
    assert np.all(np.asarray(ticks["u"])[killed] == 0.0)
    truth = read_truth(rig.truth_path)
    later = truth["t"] > t_kill + 0.2  # no commands once lost: DAC watchdog 50 ms + ramp 100 ms
    assert later.sum() > 50 and np.all(truth["amplitudes"][later] == 0.0)
    # the first flight (outage) ended on the floor, upright, before the second takeoff (the
    # drive is cut at touchdown detection a few mm up: the robot drops onto its legs)
    t_landed = event_time(log, "LANDED")
    t_next = event_time(log, "TAKEOFF", after=t_landed)
    rest = (truth["t"] > t_landed) & (truth["t"] < t_next)
    assert np.any(truth["contact"][rest] & (tilt_deg(truth["q"][rest]) < 10.0))


@pytest.mark.timeout(90)
def test_sigint_while_flying_lands_and_exits_0(tmp_path: Path) -> None:
    rig = Rig(tmp_path, sched_fifo=FIFO)
    try:
        rig.start()
        takeoff_to_hover(rig)
        time.sleep(1.0)
        t_sig = time.monotonic()
        rig.signal("server", signal.SIGINT)
        code = rig.wait("server", timeout=20.0)
        t_exit = time.monotonic()
        rig.signal("emulator", signal.SIGINT)
        code_emu = rig.wait("emulator", timeout=20.0)
    finally:
        rig.close()
    assert (code, code_emu) == (0, 0)
    log = read_flight_log(rig.log_path)
    assert log.complete
    assert mode_events(log)[-3:] == ["HOVER", "LANDING", "LANDED"]
    sig = [e for e in log.events if e["kind"] == "signal"]
    assert len(sig) == 1 and sig[0]["detail"]["signal"] == "SIGINT"
    assert sig[0]["detail"]["mode"] == "HOVER"
    assert t_exit - t_sig < 10.0
    truth = read_truth(rig.truth_path)
    summary = json.loads(rig.summary_path.read_text())
    assert summary["crash"] is None and summary["touchdowns"] >= 1
    i = _settled_index(truth, event_time(log, "LANDED"))
    assert truth["contact"][i] and tilt_deg(truth["q"][i]) < 10.0


@pytest.mark.timeout(90)
def test_second_sigint_kills(tmp_path: Path) -> None:
    rig = Rig(tmp_path, sched_fifo=FIFO)
    try:
        rig.start()
        takeoff_to_hover(rig)
        time.sleep(0.5)
        rig.signal("server", signal.SIGINT)
        time.sleep(0.3)
        assert rig.mode() == "LANDING"
        rig.signal("server", signal.SIGINT)
        code = rig.wait("server", timeout=10.0)
        rig.signal("emulator", signal.SIGINT)
        code_emu = rig.wait("emulator", timeout=20.0)
    finally:
        rig.close()
    assert (code, code_emu) == (0, 0)
    log = read_flight_log(rig.log_path)
    assert mode_events(log)[-3:] == ["HOVER", "LANDING", "KILLED"]
    sig = [e["detail"]["count"] for e in log.events if e["kind"] == "signal"]
    assert sig == [1, 2]
    t_kill = event_time(log, "KILLED")
    killed = log.ticks["t"] >= t_kill
    assert killed.sum() >= 1 and np.all(np.asarray(log.ticks["amps"])[killed] == 0.0)
