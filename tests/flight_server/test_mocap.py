"""Mocap ingest: every frame classification, plausibility check and malformed input path."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flight_server.sync import MocapIngest, MocapSample, frame_delta
from protocol import ViconObject, ViconPacket, encode_vicon
from robot_model import euler_xyz_to_quat


def pkt(frame: int, *objs: tuple[str, tuple[float, float, float], tuple[float, float, float]],
        pad: int | None = 1024) -> bytes:
    return encode_vicon(ViconPacket(frame, tuple(ViconObject(n, t, r) for n, t, r in objs)),
                        pad_to=pad)


def robot(frame: int, t_mm: tuple[float, float, float] = (10.0, -20.0, 100.0),
          r: tuple[float, float, float] = (0.1, -0.2, 0.3), name: str = "robot") -> bytes:
    return pkt(frame, (name, t_mm, r))


def test_accepts_and_converts_units() -> None:
    m = MocapIngest()
    s = m.ingest(robot(7), 1.5)
    assert isinstance(s, MocapSample)
    assert s.frame == 7 and s.t_arrival == 1.5 and s.gap == 0
    np.testing.assert_allclose(s.p, [0.010, -0.020, 0.100])
    np.testing.assert_allclose(s.q, euler_xyz_to_quat(np.array([0.1, -0.2, 0.3])))
    assert abs(float(np.linalg.norm(s.q)) - 1.0) < 1e-12 and s.q[0] >= 0
    assert m.counters["accepted"] == 1 and m.last_outcome == "accepted"
    assert m.last_sample is s


def test_selects_the_configured_body_and_ignores_others() -> None:
    m = MocapIngest(body="bee")
    data = pkt(1, ("robot", (1.0, 1.0, 1.0), (0, 0, 0.1)), ("bee", (5.0, 6.0, 7.0), (0, 0, 0.2)),
               ("wand", (9.0, 9.0, 9.0), (0, 0, 0)))
    s = m.ingest(data, 0.0)
    assert s is not None
    np.testing.assert_allclose(s.p, [0.005, 0.006, 0.007])
    assert m.counters["other_bodies"] == 2
    assert MocapIngest().ingest(data, 0.0) is not None      # default "robot"


def test_consecutive_duplicate_and_out_of_order_frames() -> None:
    m = MocapIngest()
    assert m.ingest(robot(100), 0.0000) is not None
    assert m.ingest(robot(101), 0.0025) is not None
    assert m.ingest(robot(101), 0.0026) is None and m.last_outcome == "duplicate"
    assert m.ingest(robot(99), 0.0027) is None and m.last_outcome == "out_of_order"
    s = m.ingest(robot(102), 0.0050)
    assert s is not None and s.gap == 0
    assert m.counters["duplicate"] == 1 and m.counters["out_of_order"] == 1
    assert m.counters["accepted"] == 3 and m.counters["gap"] == 0


def test_gap_is_sized() -> None:
    m = MocapIngest()
    m.ingest(robot(10), 0.0)
    s = m.ingest(robot(14), 0.010)
    assert s is not None and s.gap == 3
    s = m.ingest(robot(16), 0.015)
    assert s is not None and s.gap == 1
    assert m.counters["gap"] == 2 and m.counters["frames_missed"] == 4


def test_uint32_wrap() -> None:
    top = 0xFFFFFFFF
    assert frame_delta(0, top) == 1 and frame_delta(top, 0) == -1
    assert frame_delta(2, top - 1) == 4
    m = MocapIngest()
    assert m.ingest(robot(top - 1), 0.0) is not None
    assert m.ingest(robot(top), 0.0025) is not None
    s = m.ingest(robot(1), 0.0075)
    assert s is not None and s.gap == 1                       # frame 0 was lost
    assert m.ingest(robot(top), 0.008) is None and m.last_outcome == "out_of_order"
    assert m.ingest(robot(1), 0.009) is None and m.last_outcome == "duplicate"


def test_counter_restart_resynchronises() -> None:
    m = MocapIngest(resync_frames=1000)
    m.ingest(robot(50_000), 0.0)
    assert m.ingest(robot(49_500), 0.0025) is None              # a late packet
    s = m.ingest(robot(3), 0.005)                               # Tracker restarted
    assert s is not None and s.frame == 3
    assert m.counters["resync"] == 1
    assert m.ingest(robot(4), 0.0075) is not None


def test_counter_restart_soon_after_start_resynchronises_on_a_run() -> None:
    """A Tracker that restarts 500 frames (1.25 s) into its stream sends frames fewer than
    resync_frames behind: the resync_after-th of them in a row, counting up, is the new
    stream; the ones before it are rejected as reordered (and a repeat of one is a
    duplicate, not a break of the run)."""
    m = MocapIngest(resync_frames=1000, resync_after=4)
    t = 0.0
    for f in range(1, 501):
        t += 0.0025
        assert m.ingest(robot(f), t) is not None
    outcomes = []
    for f in (1, 2, 2, 3, 4, 5):
        t += 0.0025
        s = m.ingest(robot(f), t)
        outcomes.append(m.last_outcome)
    assert outcomes == ["out_of_order", "out_of_order", "duplicate", "out_of_order",
                        "accepted", "accepted"]
    assert s is not None and s.frame == 5 and s.gap == 0 and m.counters["resync"] == 1


def test_reordered_frames_do_not_resynchronise() -> None:
    """Late frames among newer ones (each followed by a frame ahead of them, or not counting
    up) never make a run, however many there are."""
    m = MocapIngest(resync_frames=1000, resync_after=3)
    t = 0.0
    for f in range(1, 101):
        t += 0.0025
        m.ingest(robot(f), t)
    newest = 100
    for _ in range(20):          # one late frame, then the stream goes on
        t += 0.0025
        assert m.ingest(robot(newest - 3), t) is None and m.last_outcome == "out_of_order"
        newest += 1
        assert m.ingest(robot(newest), t + 0.0001) is not None
    for f in (newest - 2, newest - 4, newest - 6, newest - 8):   # a burst, counting down
        t += 0.0001
        assert m.ingest(robot(f), t) is None and m.last_outcome == "out_of_order"
    assert m.counters["resync"] == 0
    with pytest.raises(ValueError):
        MocapIngest(resync_after=1)


def test_body_missing_and_occluded() -> None:
    m = MocapIngest()
    assert m.ingest(pkt(1, ("other", (1.0, 2.0, 3.0), (0, 0, 0))), 0.0) is None
    assert m.last_outcome == "body_missing"
    assert m.ingest(pkt(2), 0.001) is None and m.last_outcome == "body_missing"  # no items
    assert m.ingest(robot(3, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), 0.002) is None
    assert m.last_outcome == "occluded"
    s = m.ingest(robot(4), 0.003)
    assert s is not None and s.gap == 0      # frames 1-3 arrived: no gap, just no pose
    assert m.counters["body_missing"] == 2 and m.counters["occluded"] == 1


def test_jump_rejected_then_relocked() -> None:
    m = MocapIngest(max_speed_ms=5.0, max_jump_m=0.02, relock_after=3)
    assert m.ingest(robot(1, (0.0, 0.0, 100.0)), 0.0) is not None
    # 3 mm in 2.5 ms is 1.2 m/s: fine; 10 cm in 2.5 ms is not
    assert m.ingest(robot(2, (3.0, 0.0, 100.0)), 0.0025) is not None
    assert m.ingest(robot(3, (103.0, 0.0, 100.0)), 0.0050) is None
    assert m.last_outcome == "jump" and "m" in m.last_detail
    assert m.ingest(robot(4, (103.0, 0.0, 100.0)), 0.0075) is None
    s = m.ingest(robot(5, (103.0, 0.0, 100.0)), 0.0100)        # third in a row: believed
    assert s is not None and m.counters["relock"] == 1 and m.counters["jump"] == 2
    assert s.gap == 0


def test_rotation_jump_and_allowance_growing_with_time() -> None:
    m = MocapIngest(max_rate_rads=60.0, max_jump_rad=0.5)
    assert m.ingest(robot(1, r=(0.0, 0.0, 0.0)), 0.0) is not None
    assert m.ingest(robot(2, r=(1.5, 0.0, 0.0)), 0.0025) is None
    assert m.last_outcome == "jump"
    # the same rotation 50 ms later is within 0.5 + 60 * 0.05 rad
    assert m.ingest(robot(3, r=(1.5, 0.0, 0.0)), 0.050) is not None
    # a fast flip: 2000 deg/s for 2.5 ms is 5 deg a frame
    step = math.radians(2000.0) * 0.0025
    for k in range(4, 200):
        ang = 1.5 + (k - 3) * step
        a = math.remainder(ang, 2 * math.pi)
        assert m.ingest(robot(k, r=(a, 0.0, 0.0)), 0.050 + (k - 3) * 0.0025) is not None


def test_far_move_after_a_long_occlusion_is_accepted() -> None:
    m = MocapIngest()
    m.ingest(robot(1, (0.0, 0.0, 0.0 + 1.0)), 0.0)
    assert m.ingest(robot(400, (300.0, 0.0, 1.0)), 1.0) is not None   # 30 cm in 1 s


@pytest.mark.parametrize("data,reason", [
    (b"", "malformed_short"),
    (b"\x01\x00", "malformed_short"),
    (struct.pack("<IB", 1, 1), "malformed_truncated"),
    (struct.pack("<IBBH", 1, 1, 0, 72) + b"\0" * 10, "malformed_truncated"),
    (struct.pack("<IBBH", 1, 1, 0, 40) + b"\0" * 40, "malformed_bad_item_size"),
    (struct.pack("<IB", 1, 0) + b"\x01\x02", "malformed_trailing_garbage"),
    (bytes(70000), "malformed_oversized"),
])
def test_malformed_datagrams_are_counted_by_reason(data: bytes, reason: str) -> None:
    m = MocapIngest()
    assert m.ingest(data, 0.0) is None
    assert m.last_outcome == reason and m.counters[reason] == 1
    assert m.counters["datagrams"] == 1 and m.counters["accepted"] == 0


def _raw_object(frame: int, name: bytes, vals: tuple[float, ...]) -> bytes:
    return struct.pack("<IBBH", frame, 1, 0, 72) + struct.pack("<24s6d", name, *vals)


def test_non_finite_out_of_range_and_bad_name() -> None:
    m = MocapIngest()
    assert m.ingest(_raw_object(1, b"robot", (math.nan, 0, 0, 0, 0, 0)), 0.0) is None
    assert m.last_outcome == "malformed_non_finite"
    assert m.ingest(_raw_object(2, b"robot", (1e9, 0, 0, 0, 0, 0)), 0.0) is None
    assert m.last_outcome == "malformed_out_of_range"
    assert m.ingest(_raw_object(3, b"rob\xffot", (1, 0, 0, 0, 0, 0)), 0.0) is None
    assert m.last_outcome == "malformed_bad_name"
    # a malformed datagram does not move the frame reference
    assert m.ingest(robot(1), 0.001) is not None


def test_unknown_items_skipped_and_unpadded_packets() -> None:
    m = MocapIngest()
    body = struct.pack("<24s6d", b"robot", 1.0, 2.0, 3.0, 0.0, 0.0, 0.0)
    data = struct.pack("<IB", 5, 2) + struct.pack("<BH", 9, 4) + b"abcd" + \
        struct.pack("<BH", 0, 72) + body
    s = m.ingest(data, 0.0)
    assert s is not None and s.frame == 5
    assert m.ingest(pkt(6, ("robot", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0)), pad=None), 0.001) \
        is not None


def test_wrong_types_and_bad_times_never_raise() -> None:
    m = MocapIngest()
    assert m.ingest("not bytes", 0.0) is None  # type: ignore[arg-type]
    assert m.last_outcome == "malformed_type"
    assert m.ingest(None, 0.0) is None  # type: ignore[arg-type]
    assert m.ingest(robot(1), math.nan) is None and m.last_outcome == "bad_time"
    assert m.ingest(robot(1), "soon") is None and m.last_outcome == "bad_time"  # type: ignore[arg-type]
    assert m.ingest(bytearray(robot(1)), 1.0) is not None
    assert m.ingest(memoryview(robot(2)), 1.001) is not None
    assert m.ingest(robot(3), 0.5) is None and m.last_outcome == "bad_time"   # time backwards
    assert m.counters["malformed_type"] == 2 and m.counters["bad_time"] == 3


def test_rate_and_age() -> None:
    m = MocapIngest(rate_window_s=1.0)
    assert m.rate_hz(0.0) == 0.0 and math.isinf(m.age_s(0.0))
    t = 0.0
    for k in range(1, 2001):
        t = k * 0.0025
        m.ingest(robot(k, t_mm=(0.0, 0.0, 100.0)), t)
    assert m.rate_hz(t) == pytest.approx(400.0, abs=1.0)
    assert m.rate_hz(t + 0.5) == pytest.approx(200.0, abs=1.0)
    assert m.rate_hz(t + 2.0) == 0.0
    assert m.age_s(t + 0.01) == pytest.approx(0.01)


def test_every_datagram_has_exactly_one_outcome() -> None:
    rng = np.random.default_rng(5)
    m = MocapIngest()
    outcomes = ("accepted", "duplicate", "out_of_order", "body_missing", "occluded", "jump",
                "bad_time", "malformed_type", "internal_error")
    frames = [1, 2, 2, 5, 3, 6, 7, 9, 8, 10]
    for i, f in enumerate(frames):
        m.ingest(robot(f, t_mm=(float(rng.normal()), 0.0, 100.0)), 0.0025 * i)
    m.ingest(b"\x00", 0.1)
    total = sum(v for k, v in m.counters.items() if k in outcomes or k.startswith("malformed_"))
    assert total == m.counters["datagrams"] == len(frames) + 1


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=300), st.floats(allow_nan=True, allow_infinity=True))
def test_arbitrary_bytes_never_raise(data: bytes, t: float) -> None:
    m = MocapIngest()
    s = m.ingest(data, t)
    assert s is None or isinstance(s, MocapSample)
    assert m.last_outcome is not None
    assert m.counters["internal_error"] == 0
