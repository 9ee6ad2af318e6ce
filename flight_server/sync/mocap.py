"""Mocap ingest (sans-I/O): one Vicon datagram and its arrival time in, one pose or None out.

Each datagram ends in exactly one outcome, counted in `counters` and kept in `last_outcome`:
"accepted", "duplicate", "out_of_order", "body_missing", "occluded", "jump", "bad_time",
"malformed_<reason>" (the protocol.DecodeError reason: short, truncated, non_finite, ...),
"malformed_type" or "internal_error". Informational counters: "datagrams", "gap" (accepted
frames that follow missing ones), "frames_missed", "resync" (the frame counter restarted),
"relock" (a jump accepted after persisting), "other_bodies" (objects ignored).

Frame numbers are uint32 and wrap: the difference to the newest frame seen is taken modulo
2^32 as a signed number. A frame more than `resync_frames` behind is a Tracker restart, not a
reordering: the stream is re-synchronised on it. So is the `resync_after`-th frame in a row
that is behind the newest and counts up from the one before it: a counter that restarted a
short while after the stream began (fewer than `resync_frames` back), not packets overtaken
on the way (a reordered frame is one late frame among newer ones).

Vicon sends an all-zero pose for an occluded object; an object absent from the packet is
"body_missing". A pose farther from the last accepted one than `max_jump_m + max_speed_ms *
dt` (or rotated more than `max_jump_rad + max_rate_rads * dt`) is a "jump"; after
`relock_after` jumps in a row the new place is believed (the body really moved, or the old
reference was the wrong one).

Every new frame (not a duplicate or reordered one) goes through the stream's frame clock
(`flight_server.frameclock`): a frame that arrives late of the line its number predicts is
stamped at that line (`t_stamp`; counted "late"), any other at its arrival. The plausibility
check and the filter use `t_stamp`; the watchdogs (`age_s`, `rate_hz`) use arrivals.

Units out: p in m (Vicon sends mm), q unit quaternion [w, x, y, z] (w >= 0) from Vicon's
Euler XYZ (robot_model.attitude.euler_xyz_to_quat1), t_arrival and t_stamp in s.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from flight_server.sync.frameclock import FrameClock, FrameClockConfig
from protocol import DecodeError, decode_vicon
from robot_model import euler_xyz_to_quat1

_U32 = 1 << 32
_HALF = 1 << 31

OUTCOMES = ("accepted", "duplicate", "out_of_order", "body_missing", "occluded", "jump",
            "bad_time", "malformed_type", "internal_error")
INFO = ("datagrams", "gap", "frames_missed", "resync", "relock", "other_bodies", "late")


@dataclass(frozen=True, eq=False)
class MocapSample:
    """One accepted pose: Vicon frame number, arrival time (s), p (3,) m world, q (4,)
    unit quaternion body-to-world, gap = frames missing just before this one, t_stamp
    the frame clock's time for it (s, <= t_arrival; nan: the arrival)."""

    frame: int
    t_arrival: float
    p: np.ndarray
    q: np.ndarray
    gap: int = 0
    t_stamp: float = math.nan

    @property
    def t(self) -> float:
        """The time the pose is taken at (s): t_stamp, or the arrival without one."""
        return self.t_arrival if math.isnan(self.t_stamp) else self.t_stamp


def frame_delta(frame: int, ref: int) -> int:
    """frame - ref for uint32 counters that wrap, as a signed int in [-2^31, 2^31)."""
    d = (frame - ref) % _U32
    return d - _U32 if d >= _HALF else d


class MocapIngest:
    """Classify Vicon datagrams for one rigid body. Never raises.

    body: object name to track (others in the packet are ignored). max_speed_ms (m/s) and
    max_jump_m (m): translation plausibility; max_rate_rads (rad/s) and max_jump_rad (rad):
    rotation plausibility (all assumed: the paper's robot peaks at ~2 m/s and 2030 deg/s =
    35 rad/s, so 5 m/s and 60 rad/s plus a floor for noise and one lost frame are generous).
    relock_after: consecutive jumps after which the new pose is believed. resync_frames: a
    frame this far behind the newest is a counter restart; resync_after: so is this many
    frames in a row behind the newest, each one after the last (8 at 400 Hz: 20 ms of a new
    stream). rate_window_s: window of `rate_hz`.
    frame_clock: the stream's frame clock settings (None: the defaults).
    """

    def __init__(self, body: str = "robot", *, max_speed_ms: float = 5.0,
                 max_jump_m: float = 0.02, max_rate_rads: float = 60.0,
                 max_jump_rad: float = 0.5, relock_after: int = 10,
                 resync_frames: int = 1000, resync_after: int = 8,
                 rate_window_s: float = 1.0,
                 frame_clock: FrameClockConfig | None = None) -> None:
        self.body = body
        self.clock = FrameClock(frame_clock)
        self.max_speed_ms = max_speed_ms
        self.max_jump_m = max_jump_m
        self.max_rate_rads = max_rate_rads
        self.max_jump_rad = max_jump_rad
        self.relock_after = relock_after
        self.resync_frames = resync_frames
        if resync_after < 2:
            raise ValueError("mocap: resync_after must be >= 2 (one behind frame is a reorder)")
        self.resync_after = resync_after
        self.rate_window_s = rate_window_s
        self.counters: dict[str, int] = dict.fromkeys(OUTCOMES + INFO, 0)
        self.last_outcome: str | None = None
        self.last_detail = ""
        self.reset()

    def reset(self) -> None:
        """Forget the stream (frame reference, last pose, rate window); counters are kept."""
        self._newest_frame: int | None = None
        self._clock_ref: int | None = None  # frame number at frame-clock offset 0
        self.clock.reset()
        self._last: MocapSample | None = None
        self._jumps_in_row = 0
        self._behind_last: int | None = None  # the last frame behind the newest, in a row
        self._behind_run = 0
        self._accepted_times: deque[float] = deque()
        self._last_time = -math.inf

    @property
    def last_sample(self) -> MocapSample | None:
        return self._last

    # ------------------------------------------------------------------ ingest
    def ingest(self, data: bytes | bytearray | memoryview,
               t_arrival: float) -> MocapSample | None:
        """Decode and classify one datagram received at t_arrival (s)."""
        try:
            return self._ingest(data, t_arrival)
        except Exception as exc:  # the loop must go on whatever arrives
            return self._out("internal_error", f"{type(exc).__name__}: {exc}")

    def _ingest(self, data: bytes | bytearray | memoryview,
                t_arrival: float) -> MocapSample | None:
        self.counters["datagrams"] += 1
        if not isinstance(data, bytes | bytearray | memoryview):
            return self._out("malformed_type", type(data).__name__)
        if isinstance(t_arrival, bool) or not isinstance(t_arrival, int | float) \
                or not math.isfinite(t_arrival) or t_arrival < self._last_time:
            return self._out("bad_time", repr(t_arrival))
        try:
            packet = decode_vicon(bytes(data))
        except DecodeError as exc:
            return self._out(f"malformed_{exc.reason}", exc.detail)
        self._last_time = float(t_arrival)
        # frame classification against the newest frame seen
        frame = packet.frame
        gap = 0
        if self._newest_frame is not None:
            d = frame_delta(frame, self._newest_frame)
            if d == 0:
                return self._out("duplicate", f"frame {frame}")
            if d < 0:
                step = None if self._behind_last is None else \
                    frame_delta(frame, self._behind_last)
                if step == 0:
                    return self._out("duplicate", f"frame {frame}")
                self._behind_run = self._behind_run + 1 if step is not None and step > 0 else 1
                self._behind_last = frame
                if -d <= self.resync_frames and self._behind_run < self.resync_after:
                    return self._out("out_of_order", f"frame {frame} after {self._newest_frame}")
                self.counters["resync"] += 1
                self._last = None
                self._jumps_in_row = 0
                self._clock_ref = None
                self.clock.reset()
            else:
                gap = d - 1
            self._behind_last, self._behind_run = None, 0
        self._newest_frame = frame
        t_arrival = float(t_arrival)
        if self._clock_ref is None:
            self._clock_ref = frame
        t_stamp = self.clock.stamp(frame_delta(frame, self._clock_ref), t_arrival)
        if t_stamp < t_arrival:
            self.counters["late"] += 1
        # body selection
        obj = None
        for o in packet.objects:
            if o.name == self.body and obj is None:
                obj = o
            else:
                self.counters["other_bodies"] += 1
        if obj is None:
            return self._out("body_missing", f"frame {frame}")
        x, y, z = obj.translation_mm
        a, b, c = obj.rotation_rad
        if x == 0.0 and y == 0.0 and z == 0.0 and a == 0.0 and b == 0.0 and c == 0.0:
            return self._out("occluded", f"frame {frame}")
        # scalar arithmetic: a few small NumPy calls cost more than the whole pose
        qt = euler_xyz_to_quat1(a, b, c)
        pt = (x * 1e-3, y * 1e-3, z * 1e-3)
        p = np.array(pt)
        q = np.array(qt)
        sample = MocapSample(frame, t_arrival, p, q, gap, t_stamp)
        # plausibility against the last accepted pose
        last = self._last
        if last is not None:
            dt = max(t_stamp - last.t, 0.0)
            lp = last.p
            dist = math.sqrt((pt[0] - lp[0]) ** 2 + (pt[1] - lp[1]) ** 2 + (pt[2] - lp[2]) ** 2)
            lq = last.q
            cosang = min(1.0, abs(qt[0] * lq[0] + qt[1] * lq[1] + qt[2] * lq[2]
                                  + qt[3] * lq[3]))
            ang = 2.0 * math.acos(cosang)
            if dist > self.max_jump_m + self.max_speed_ms * dt or \
                    ang > self.max_jump_rad + self.max_rate_rads * dt:
                self._jumps_in_row += 1
                if self._jumps_in_row < self.relock_after:
                    return self._out("jump", f"frame {frame}: {dist:.4f} m, {ang:.3f} rad "
                                             f"in {dt * 1e3:.1f} ms")
                self.counters["relock"] += 1
        self._jumps_in_row = 0
        if gap:
            self.counters["gap"] += 1
            self.counters["frames_missed"] += gap
        self._last = sample
        times = self._accepted_times
        times.append(t_arrival)
        while times[0] <= t_arrival - self.rate_window_s:
            times.popleft()
        self._out("accepted", "")
        return sample

    def _out(self, outcome: str, detail: str) -> MocapSample | None:
        self.counters[outcome] = self.counters.get(outcome, 0) + 1
        self.last_outcome = outcome
        self.last_detail = detail
        return None

    # ------------------------------------------------------------------ health
    def rate_hz(self, now: float) -> float:
        """Accepted poses per second over the last `rate_window_s` before `now` (s)."""
        times = self._accepted_times
        lo = now - self.rate_window_s
        while times and times[0] <= lo:
            times.popleft()
        return sum(1 for t in times if t <= now) / self.rate_window_s

    def age_s(self, now: float) -> float:
        """Time since the last accepted pose arrived (s; inf if none)."""
        return math.inf if self._last is None else now - self._last.t_arrival
