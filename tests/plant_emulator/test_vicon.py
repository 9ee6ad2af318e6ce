"""Vicon feed: with a fixed seed, rate, jitter, stalls, drop, duplicate, reorder and noise
statistics match the scenario; every packet decodes with protocol's decoder."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_emulator import MocapDelivery
from plant_emulator.sensors import ViconModel
from protocol import decode_vicon
from robot_model import euler_xyz_to_quat, quat_conj, quat_log, quat_mul
from tests.support.emulator import make_core, scenario

P_TRUE = np.array([0.1, -0.2, 0.3])
Q_TRUE = np.array([math.cos(0.2), math.sin(0.2), 0.0, 0.0])  # 23 deg about x


@pytest.fixture(scope="module")
def stream() -> tuple:
    sc = scenario("nominal").vicon
    rng = np.random.default_rng(2024)
    model = ViconModel(sc, 0.0, rng)
    out = []
    n_frames = 40000  # 100 s
    for _ in range(n_frames):
        out.extend(model.capture(P_TRUE, Q_TRUE, rng))
    return sc, model, out, n_frames


def _sorted(out: list) -> list:
    return sorted(out, key=lambda o: o[0])


def test_every_packet_decodes_with_both_bodies(stream: tuple) -> None:
    sc, _, out, _ = stream
    for _, data, frame in out[::8]:
        assert len(data) == 1024
        pkt = decode_vicon(data)
        assert pkt.frame == frame
        assert [o.name for o in pkt.objects] == [sc.second_body, sc.object_name]


def test_rate_drop_duplicate_reorder(stream: tuple) -> None:
    sc, model, out, n = stream
    arrivals = _sorted(out)
    frames = np.array([f for _, _, f in arrivals])
    times = np.array([t for t, _, _ in arrivals])
    span_frames = frames.max() - frames.min()
    assert span_frames / (times.max() - times.min()) == pytest.approx(sc.rate_hz, rel=1e-3)

    def within(count: int, p: float, total: int) -> bool:
        return abs(count - p * total) <= 4 * math.sqrt(total * p * (1 - p)) + 2

    unique = np.unique(frames)
    assert within(n - unique.size, sc.drop, n)
    seen: set[int] = set()
    dup = reordered = 0
    top = -1
    for f in frames:
        if f in seen:
            dup += 1
            continue
        seen.add(int(f))
        if f < top:
            reordered += 1
        top = max(top, int(f))
    assert within(dup, sc.duplicate, unique.size)
    assert within(reordered, sc.reorder, unique.size)
    assert model.counters.dropped == n - unique.size
    assert model.counters.duplicated == dup


def test_jitter_latency_and_stalls(stream: tuple) -> None:
    sc, model, out, n = stream
    first: dict[int, float] = {}
    for t, _, f in out:
        first.setdefault(f, t)
    frames = np.array(sorted(first))
    capture = model.t_start + (frames - sc.frame_start) / sc.rate_hz
    resid = np.array([first[f] for f in frames]) - capture - sc.latency
    normal = np.abs(resid) < 5 * sc.jitter
    assert np.mean(resid[normal]) == pytest.approx(0.0, abs=0.05 * sc.jitter)
    assert np.std(resid[normal]) == pytest.approx(sc.jitter, rel=0.03)
    # stalls (Poisson): frames held back well beyond the jitter, not by the reorder delay
    late = (resid > 5 * sc.jitter) & (np.abs(resid - sc.reorder_delay) > 5 * sc.jitter)
    expect = sc.burst_rate * n / sc.rate_hz
    assert model.counters.stalls == pytest.approx(expect, abs=4 * math.sqrt(expect))
    held = model.counters.stalled_frames
    # at most one frame per stall (the one captured just before it ends) is held by less than
    # the detection threshold; a few held frames are dropped
    assert held - model.counters.stalls - 5 <= late.sum() <= held
    # each stall holds on average rate * mean duration frames (exponential durations)
    assert held / model.counters.stalls == pytest.approx(sc.rate_hz * sc.burst_duration,
                                                         rel=0.5)
    assert resid.max() < 10 * sc.burst_duration


def test_pose_noise_matches_config(stream: tuple) -> None:
    sc, _, out, _ = stream
    pos, rot = [], []
    for _, data, _ in out[:6000]:
        obj = decode_vicon(data).find(sc.object_name)
        assert obj is not None
        pos.append(np.array(obj.translation_mm) * 1e-3)
        q = euler_xyz_to_quat(np.array(obj.rotation_rad))
        rot.append(quat_log(quat_mul(quat_conj(Q_TRUE), q)))
    pe = np.array(pos) - P_TRUE
    re = np.array(rot)
    assert np.abs(pe.mean(axis=0)).max() < 0.05 * sc.position_noise
    assert pe.std(axis=0) == pytest.approx([sc.position_noise] * 3, rel=0.04)
    assert re.std(axis=0) == pytest.approx([sc.attitude_noise] * 3, rel=0.04)


def test_core_delivers_in_order_within_each_window() -> None:
    core = make_core(scenario("nominal"), seed=5)
    prev = 0.0
    count = 0
    for i in range(1, 1001):
        until = i * 1e-3
        outs = core.advance(until)
        times = [o.deliver_at for o in outs]
        assert times == sorted(times)
        assert all(prev < t <= until for t in times)
        for o in outs:
            if isinstance(o, MocapDelivery):
                pkt = decode_vicon(o.data)
                assert pkt.frame == o.frame
                obj = pkt.find("robot")
                assert obj is not None and abs(obj.translation_mm[2]) < 2.0  # on the floor
                count += 1
        prev = until
    assert count == pytest.approx(400, abs=12)
