"""Frame clock: frames stamped by the fitted arrival line of their numbers, late ones moved
back onto it, lasting delay changes relocked, and the ingest and filter using the stamps."""

from __future__ import annotations

import numpy as np
import pytest

from flight_server.sync import FrameClock, FrameClockConfig, MocapIngest
from protocol import ViconObject, ViconPacket, encode_vicon

PERIOD = 1.0 / 400.0
LATENCY = 0.003


def arrivals(rng: np.random.Generator, n: int, drift_ppm: float = 0.0,
             jitter: float = 1e-4, t0: float = 100.0) -> np.ndarray:
    """Arrival times (s) of frames 0..n-1: capture on a (drifting) camera clock, latency,
    non-negative jitter beyond the latency floor."""
    k = np.arange(n)
    return t0 + k * PERIOD * (1.0 + drift_ppm * 1e-6) + LATENCY + np.abs(
        rng.normal(0.0, jitter, n))


def test_on_time_frames_are_stamped_at_arrival_and_the_rate_is_fitted(
        rng: np.random.Generator) -> None:
    t = arrivals(rng, 2000, drift_ppm=150.0)
    fc = FrameClock()
    stamps = np.array([fc.stamp(k, float(x)) for k, x in enumerate(t)])
    assert fc.fitted and fc.late == 0 and fc.relocks == 0
    np.testing.assert_array_equal(stamps, t)
    assert fc.rate_hz == pytest.approx(400.0 / (1.0 + 150e-6), rel=2e-5)


def test_a_delayed_frame_is_stamped_on_the_line(rng: np.random.Generator) -> None:
    t = arrivals(rng, 1000)
    t[600] += 0.020       # a delay spike
    t[700:704] += np.array([0.008, 0.0055, 0.003, 0.0005]) + 0.0008  # a stall released
    fc = FrameClock()
    stamps = np.array([fc.stamp(k, float(x)) for k, x in enumerate(t)])
    on_line = 100.0 + np.arange(1000) * PERIOD + LATENCY
    assert stamps[600] < t[600] - 0.019
    assert abs(stamps[600] - on_line[600]) < 5e-4
    assert np.all(np.abs(stamps[700:704] - on_line[700:704]) < 6e-4)
    assert np.all(stamps <= t)
    assert fc.late == 5 and 19.5 < fc.status()["max_lateness_ms"] < 20.5
    others = np.ones(1000, dtype=bool)
    others[[600, 700, 701, 702, 703]] = False
    np.testing.assert_array_equal(stamps[others], t[others])


def test_corrections_are_bounded(rng: np.random.Generator) -> None:
    t = arrivals(rng, 500)
    t[450] += 0.5
    fc = FrameClock(FrameClockConfig(max_correction_s=0.05))
    stamps = [fc.stamp(k, float(x)) for k, x in enumerate(t)]
    assert stamps[450] == pytest.approx(t[450] - 0.05)


def test_a_lasting_delay_step_relocks(rng: np.random.Generator) -> None:
    t = arrivals(rng, 2000)
    t[1000:] += 0.005      # a new, slower path from the Tracker
    cfg = FrameClockConfig(relock_after=20)
    fc = FrameClock(cfg)
    stamps = np.array([fc.stamp(k, float(x)) for k, x in enumerate(t)])
    assert fc.relocks == 1
    # 19 frames moved back before the relock; after it, arrivals again, then a new line
    assert fc.late == cfg.relock_after - 1
    np.testing.assert_array_equal(stamps[1019:], t[1019:])
    assert fc.fitted  # the new line carries the new delay
    assert abs(fc.expected(1999) - (100.0 + 1999 * PERIOD + LATENCY + 0.005)) < 3e-4


def test_before_the_first_fit_and_disabled_stamps_are_arrivals(
        rng: np.random.Generator) -> None:
    t = arrivals(rng, 300)
    t[20] += 0.02
    fc = FrameClock(FrameClockConfig(min_frames=40))
    assert [fc.stamp(k, float(x)) for k, x in enumerate(t[:40])] == list(t[:40])
    off = FrameClock(FrameClockConfig(enabled=False))
    t[200] += 0.02
    assert [off.stamp(k, float(x)) for k, x in enumerate(t)] == list(t)
    assert not off.fitted


def test_implausible_rates_are_refused() -> None:
    fc = FrameClock(FrameClockConfig(min_frames=10, window=20))
    for k in range(30):
        fc.stamp(k, 10.0 + 0.1 * k)  # 10 Hz: slower than max_period_s allows
    assert not fc.fitted and fc.refused_fits > 0


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="min_frames"):
        FrameClockConfig(min_frames=500, window=400)
    with pytest.raises(ValueError, match="relock_after"):
        FrameClockConfig(relock_after=1)


def _pkt(frame: int, x_mm: float) -> bytes:
    return encode_vicon(ViconPacket(frame, (ViconObject("robot", (x_mm, 0.0, 100.0),
                                                         (0.0, 0.0, 0.0)),)))


def test_ingest_stamps_late_frames_and_restarts_the_clock_on_resync(
        rng: np.random.Generator) -> None:
    t = arrivals(rng, 600)
    t[500] += 0.02  # frame 500 held back 20 ms, 501-507 lost: it arrives just before 508
    keep = [k for k in range(600) if not 501 <= k <= 507]
    out = {}
    m = MocapIngest()
    for k in keep:
        out[k] = m.ingest(_pkt(1000 + k, 0.01 * k), float(t[k]))
    assert all(s is not None for s in out.values())
    s500, s499, s508 = out[500], out[499], out[508]
    assert s500 is not None and s500.t < s500.t_arrival - 0.019
    assert s499 is not None and s499.t == s499.t_arrival
    assert s508 is not None and s508.t == s508.t_arrival and s508.gap == 7
    assert m.counters["late"] == 1 and m.counters["accepted"] == len(keep)
    # the age watchdog reads arrivals, not stamps
    assert m.age_s(float(t[-1])) == 0.0
    # the Tracker restarts its counter: a new line is fitted from scratch
    s = m.ingest(_pkt(3, 6.0), float(t[-1]) + PERIOD)
    assert s is not None and m.counters["resync"] == 1 and not m.clock.fitted


def test_mocap_section_of_the_server_config() -> None:
    from flight_server.core import core_config_from
    from protocol import ConfigError, Section

    def cfg(table: dict[str, object]) -> FrameClockConfig:
        return core_config_from(Section({"mocap": table}, "lab.toml"), 1000).frame_clock

    assert cfg({}) == FrameClockConfig()
    assert cfg({"frame_clock": False, "frame_clock_window": 200}) == FrameClockConfig(
        enabled=False, window=200)
    with pytest.raises(ConfigError, match="frame_clok"):
        cfg({"frame_clok": True})
    with pytest.raises(ConfigError, match=r"lab\.toml\.mocap: .*min_frames"):
        cfg({"frame_clock_window": 20})


def test_kernel_receive_stamps_are_monotonic_arrival_times() -> None:
    import socket
    import time

    from realtime import rxstamp

    rx_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx_sock.bind(("127.0.0.1", 0))
        assert rxstamp.enable(rx_sock)
        rx = rxstamp.RxStamper()
        # Linux turns receive stamping on through a deferred work item when no socket had it
        # (net_enable_timestamp); a datagram that arrives before is stamped when read (the
        # kernel's own fallback). So the first datagrams may carry read times: up to 2 s of
        # tries for one stamped on arrival. The send is bracketed by clock readings on both
        # sides: a stall of this process between the first reading and the send moves both.
        give_up = time.monotonic() + 2.0
        while True:
            t_send0 = time.monotonic()
            tx.sendto(b"x", rx_sock.getsockname())
            t_send1 = time.monotonic()
            time.sleep(0.05)  # read well after the arrival
            t_read = time.monotonic()
            data, t = rx.recv(rx_sock, 64)
            if t < t_read - 0.02 or time.monotonic() > give_up:
                break
        assert data == b"x" and rx.kernel_stamps >= 1
        assert t < t_read - 0.02  # the arrival, not the read
        assert t_send0 - 1e-3 < t < t_send1 + 0.02  # loopback: stamped during the send
    finally:
        rx_sock.close()
        tx.close()
