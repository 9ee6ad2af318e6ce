"""The Vicon feed: frame timing, stalls, loss, duplicates, reordering, noise and encoding.

Frame n is captured at t_start + n / rate_hz (the cameras' own steady clock). It leaves at
capture + latency + N(0, jitter), never before capture. A stall (Poisson, `burst_rate` per
second, exponential duration) holds back every frame captured during it; they leave together
at its end, `burst_spacing` apart. Each frame is then dropped, or duplicated, or held back by
`reorder_delay` (so its successor overtakes it), with the configured probabilities. The
measured pose is the true pose at capture plus white Gaussian noise (position per axis in m,
attitude as a small body-frame rotation per axis in rad), sent in mm and Euler XYZ (rad).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from protocol import ViconObject, ViconPacket, encode_vicon
from robot_model import quat_mul_exp1, quat_to_euler_xyz1


@dataclass(frozen=True)
class ViconScenario:
    """The motion-capture feed.

    rate_hz: camera frame rate. latency (s): capture to datagram departure; jitter (s, std)
    added per frame. burst_rate (1/s): rate of communication stalls; burst_duration (s, mean of
    an exponential): frames captured during a stall leave together at its end, burst_spacing
    (s) apart. drop, duplicate, reorder: per-frame probabilities; a duplicate follows its
    original after duplicate_delay (s); a reordered frame is held back by reorder_delay (s).
    position_noise (m) and attitude_noise (rad): white Gaussian, per axis. object_name: the
    robot's rigid body. second_body: name of a second, static rigid body ("" for none) at
    second_body_position (m), placed before the robot in the packet if second_body_first.
    frame_start: first frame number.
    """

    rate_hz: float
    latency: float
    jitter: float
    burst_rate: float
    burst_duration: float
    burst_spacing: float
    drop: float
    duplicate: float
    duplicate_delay: float
    reorder: float
    reorder_delay: float
    position_noise: float
    attitude_noise: float
    object_name: str
    second_body: str
    second_body_position: tuple[float, float, float]
    second_body_first: bool
    frame_start: int


@dataclass
class ViconCounters:
    frames: int = 0  # captured
    sent: int = 0  # datagrams scheduled (duplicates included)
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    stalls: int = 0
    stalled_frames: int = 0


class ViconModel:
    """Frame schedule and packet generation. `capture` is called at each capture time."""

    def __init__(self, sc: ViconScenario, t0: float, rng: np.random.Generator) -> None:
        self.sc = sc
        self.period = 1.0 / sc.rate_hz
        self.t_start = t0 + rng.uniform(0.0, self.period)
        self.n = 0
        self.frame = sc.frame_start
        self.counters = ViconCounters()
        self.stall_until = -np.inf
        self.stall_count = 0
        self._next_stall = self._draw_next_stall(self.t_start, rng)
        self._second: ViconObject | None = None
        if sc.second_body:
            p = sc.second_body_position
            self._second = ViconObject(sc.second_body, (p[0] * 1e3, p[1] * 1e3, p[2] * 1e3),
                                       (0.0, 0.0, 0.0))
        self.extra: ViconObject | None = None  # a body added by a fault, listed first

    def _draw_next_stall(self, after: float, rng: np.random.Generator) -> float:
        if self.sc.burst_rate <= 0.0 or self.sc.burst_duration <= 0.0:
            return np.inf
        return after + float(rng.exponential(1.0 / self.sc.burst_rate))

    @property
    def next_capture_time(self) -> float:
        return self.t_start + self.n * self.period

    def encode(self, frame: int, p: Sequence[float], q: Sequence[float]) -> bytes:
        """One datagram for the robot at position p (3, m) and attitude q (4, already
        noisy)."""
        robot = ViconObject(self.sc.object_name,
                            (float(p[0]) * 1e3, float(p[1]) * 1e3, float(p[2]) * 1e3),
                            quat_to_euler_xyz1(float(q[0]), float(q[1]), float(q[2]),
                                              float(q[3])))
        objs: tuple[ViconObject, ...] = (robot,)
        if self._second is not None:
            objs = (self._second, robot) if self.sc.second_body_first else (robot, self._second)
        if self.extra is not None:
            objs = (self.extra, *objs)
        return encode_vicon(ViconPacket(frame, objs))

    def capture(self, p: Sequence[float], q: Sequence[float],
                rng: np.random.Generator) -> list[tuple[float, bytes, int]]:
        """Capture the current frame of the true pose (p (3,) in m, q (4,)).

        Returns (deliver_at, data, frame) for each datagram it causes (none if dropped)."""
        sc = self.sc
        t_c = self.next_capture_time
        self.n += 1
        frame = self.frame
        self.frame = (self.frame + 1) & 0xFFFFFFFF
        c = self.counters
        c.frames += 1
        # stalls of the camera-to-Tracker link
        while t_c >= self._next_stall:
            start = self._next_stall
            self.stall_until = max(self.stall_until,
                                   start + float(rng.exponential(sc.burst_duration)))
            c.stalls += 1
            self.stall_count = 0
            self._next_stall = self._draw_next_stall(start, rng)
        u = rng.random(3).tolist()
        noise = rng.standard_normal(7).tolist()  # jitter, position (3), attitude (3)
        depart = max(t_c + sc.latency + sc.jitter * noise[0], t_c)
        if t_c < self.stall_until:
            c.stalled_frames += 1
            depart = max(depart, self.stall_until + sc.latency
                         + self.stall_count * sc.burst_spacing)
            self.stall_count += 1
        if u[0] < sc.drop:
            c.dropped += 1
            return []
        sp, sa = sc.position_noise, sc.attitude_noise
        p_meas = (p[0] + sp * noise[1], p[1] + sp * noise[2], p[2] + sp * noise[3])
        q_meas = quat_mul_exp1(q, sa * noise[4], sa * noise[5], sa * noise[6])
        data = self.encode(frame, p_meas, q_meas)
        out = []
        if u[1] < sc.reorder:
            c.reordered += 1
            depart += sc.reorder_delay
        out.append((depart, data, frame))
        if u[2] < sc.duplicate:
            c.duplicated += 1
            out.append((depart + sc.duplicate_delay, data, frame))
        c.sent += len(out)
        return out
