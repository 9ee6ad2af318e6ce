"""A DAC target in the core's place of its DAC: amplitude reports, their clock, the latch path.

The core fed a target's reports must fly the robot exactly as its own DAC model does when
that model latches the same amplitudes at the same cycle starts (bit-identical states and
mocap); stale, missing, bad and late reports, watchdog trips, kills and the "enable" faults
are counted and reported as with the emulator's own DAC.
"""

from __future__ import annotations

import array
import math

import numpy as np
import pytest

from plant_emulator import Fault, MocapDelivery, PlantCore, Scenario, SyncDelivery
from plant_emulator.actuation.target import (
    AmplitudeReport,
    TargetClock,
    TargetDac,
    decode_amplitude_report,
    encode_amplitude_report,
)
from protocol import FLAG_ENABLE, DacCommand, DecodeError, encode_dac_command
from tests.support.emulator import BANK, DACP, ROBOT, airborne, scenario, volts_for

PERIOD = DACP.period
LATENCY = 3e-5  # s, a report's path on loopback


def _amps(k: int) -> tuple[float, float, float, float]:
    """Amplitudes (V) of cycle k: a little more than hover, varying by module and cycle."""
    f = ROBOT.mass * ROBOT.gravity / 4.0 * (1.06 + 0.04 * np.sin(k / 25.0 + np.arange(4)))
    v = volts_for(f)
    return (float(v[0]), float(v[1]), float(v[2]), float(v[3]))


def _report(k: int, amps: tuple[float, float, float, float] | None = None,
            state: str = "active", flags: int = FLAG_ENABLE, watchdog: int = 0) -> bytes:
    a = _amps(k) if amps is None else amps
    return encode_amplitude_report(AmplitudeReport(k, k * PERIOD, a, state, flags, k, 0, 0,
                                                   watchdog))


def _target(epoch: float | None = 0.0) -> TargetDac:
    return TargetDac(PERIOD, DACP.v_limit, TargetClock(epoch))


def make_core(sc: Scenario, x0: np.ndarray, seed: int = 0, t0: float = 0.0,
              dac_target: TargetDac | None = None) -> PlantCore:
    return PlantCore(ROBOT, BANK, DACP, sc, np.random.default_rng(seed), x0=x0, t0=t0,
                     dac_target=dac_target)


def test_report_round_trip_and_rejects() -> None:
    r = AmplitudeReport(12, 12 * PERIOD, (1.0, 2.0, 3.0, 4.0), "tripped", 5, 9, 1, 2, 3)
    assert decode_amplitude_report(encode_amplitude_report(r)) == r
    good = encode_amplitude_report(r)
    bad = {b"": "short", good[:-1]: "malformed", b"\x00" * 300: "oversized",
           encode_dac_command(DacCommand(1, 2, (0.0,) * 4)): "wrong_type",
           _report(1, state="broken"): "bad_field",
           _report(1, amps=(1.0, -1.0, 0.0, 0.0)): "out_of_range",
           _report(1, amps=(1.0, 2600.0, 0.0, 0.0)): "out_of_range",
           _report(1, amps=(1.0, math.nan, 0.0, 0.0)): "non_finite"}
    for data, reason in bad.items():
        with pytest.raises(DecodeError) as exc:
            decode_amplitude_report(data)
        assert exc.value.reason == reason


def test_clock_known_or_fitted_on_the_early_edge() -> None:
    known = TargetClock(50.0)
    known.observe(1.0, 60.0)  # a known epoch is never refitted
    assert known.host_time(1.0) == 51.0 and known.dac_time(51.0) == 1.0
    fit = TargetClock(None, window=4)
    delays = [3e-4, 1e-4, 5e-4, 2e-4, 4e-4, 6e-4, 7e-4]
    for i, d in enumerate(delays):
        fit.observe(i * PERIOD, 20.0 + i * PERIOD + d)
        assert fit.epoch == pytest.approx(20.0 + min(delays[max(0, i - 3):i + 1]), abs=1e-12)


def _fly(target: bool, until: float = 0.6) -> tuple[list[np.ndarray], list[bytes], PlantCore]:
    """Drive one core to `until` (s): its own DAC on commands sent 0.5 ms before each cycle,
    or a target's reports arriving LATENCY after each cycle start. Returns the mean states
    every 5 ms, the mocap datagrams and the core."""
    sc = scenario("nominal", dac={"clock_offset": 0.0, "drift_ppm": 0.0})
    core = make_core(sc, x0=airborne(0.2), seed=3, dac_target=_target() if target else None)
    states: list[np.ndarray] = []
    mocap: list[bytes] = []
    events: list[tuple[float, int]] = []
    for k in range(1, math.ceil(until / PERIOD)):
        events.append(((k * PERIOD + LATENCY) if target else (k * PERIOD - 5e-4), k))
    if target:
        events.insert(0, (LATENCY, 0))
    sample = 0.005
    for t, k in events:
        while sample <= t:
            mocap += [o.data for o in core.advance(sample) if isinstance(o, MocapDelivery)]
            states.append(core.x_mean)
            sample += 0.005
        mocap += [o.data for o in core.advance(t) if isinstance(o, MocapDelivery)]
        if target:
            core.receive_amplitudes(_report(k, (0.0,) * 4, "idle", 0) if k == 0
                                    else _report(k), t)
        else:
            core.receive_command(encode_dac_command(DacCommand(k, k, _amps(k))), t)
    mocap += [o.data for o in core.advance(until) if isinstance(o, MocapDelivery)]
    states.append(core.x_mean)
    return states, mocap, core


def test_reports_fly_the_robot_as_the_own_dac_does() -> None:
    own_x, own_m, own = _fly(False)
    tgt_x, tgt_m, tgt = _fly(True)
    assert len(own_x) == len(tgt_x) > 100 and own_m == tgt_m
    for a, b in zip(own_x, tgt_x, strict=True):
        assert np.array_equal(a, b)
    assert own.wrench[0] > 0.95 * ROBOT.mass * ROBOT.gravity  # the amplitudes drive it
    assert own_x[-1][2] > 0.05 and own.crash is None
    link = tgt.summary()["dac_target"]
    assert isinstance(link, dict) and link["applied"] == link["received"] == len(events_of(tgt))
    assert link["late_for_physics"] == 0 and link["stale"] == link["gaps"] == 0
    assert link["latency_us"]["max"] == pytest.approx(1e6 * LATENCY, abs=1e-3)
    assert "dac_target" not in own.summary()


def events_of(core: PlantCore) -> array.array[float]:
    """The latencies (s) of the reports a core's target received."""
    assert isinstance(core.dac, TargetDac)
    return core.dac.latencies


def test_no_commands_no_syncs_and_a_late_report_acts_from_now() -> None:
    core = make_core(scenario("nominal"), x0=airborne(0.3), dac_target=_target(10.0),
                     t0=10.0)
    outs = core.advance(10.1)
    assert outs and not any(isinstance(o, SyncDelivery) for o in outs)
    k = round(0.1 / PERIOD) - 3
    core.receive_amplitudes(_report(k), core.t)  # ~9 ms after its cycle started, changed
    core.advance(10.11)
    assert isinstance(core.dac, TargetDac)
    link = core.dac.link
    assert link.late_for_physics == 1 and link.max_late_for_physics > 0.0
    assert core.amplitudes.tolist() == list(_amps(k))
    assert core.dac.dac_time(10.5) == pytest.approx(0.5)


def test_stale_gaps_bad_trip_kill_and_enable() -> None:
    core = make_core(scenario("nominal"), x0=airborne(0.3), dac_target=_target())
    t = 0.0

    def send(data: bytes, k: int) -> None:
        nonlocal t
        t = max(t, k * PERIOD + LATENCY)
        core.advance(t)
        core.receive_amplitudes(data, t)

    send(_report(1, flags=0), 1)
    send(_report(2), 2)
    send(_report(2), 2)                                  # stale: the same cycle again
    send(_report(5), 5)                                  # cycles 3, 4 never arrived
    send(b"\x01", 5)                                     # not a report
    send(_report(6, (100.0,) * 4, "tripped", watchdog=1), 6)
    send(_report(7, (50.0,) * 4, "tripped", watchdog=1), 7)
    send(_report(8), 8)                                  # recovered
    send(_report(9, (0.0,) * 4, "killed"), 9)
    core.advance(t + 0.01)
    assert isinstance(core.dac, TargetDac)
    link = core.dac.link
    assert (link.stale, link.gaps, link.bad) == (1, 2, 1)
    assert core.dac.counters.bad == {"malformed": 1}
    kinds = [e["kind"] for e in core.drain_events()]
    assert kinds.count("watchdog_trip") == 1 and kinds.count("kill") == 1
    trip = core.dac.trips[0]
    assert trip.cycle == 6 and trip.recovered_at == pytest.approx(8 * PERIOD)
    assert core.dac.state == "killed" and core.dac.counters.kills == 1
    assert core.faults.enable_time == pytest.approx(2 * PERIOD)  # the first enabled report
    s = core.summary()
    assert s["watchdog"]["trips"] == 1 and s["dac"]["state"] == "killed"


def test_restart_keeps_the_target() -> None:
    tdac = _target()
    core = make_core(scenario("nominal"), x0=airborne(0.3), dac_target=tdac)
    core.inject(Fault("emulator_restart", duration=0.05), 0.01)
    core.advance(0.02)
    core.receive_amplitudes(_report(7), 0.02)  # while down: zero, as the emulator's DAC is
    core.advance(0.03)
    assert core.dac is tdac and core.amplitudes.tolist() == [0.0] * 4
    core.advance(0.07)
    core.receive_amplitudes(_report(23), 0.07)
    core.advance(0.08)
    assert core.dac is tdac and core.amplitudes.tolist() == list(_amps(23))
    assert len(core.restarts) == 1
