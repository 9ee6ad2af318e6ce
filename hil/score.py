"""Score a flight from its server log alone: the paper's metrics from the mocap poses.

A lab has no ground truth: it has the poses its Vicon sent and the server accepted (/mocap,
docs/protocol.md). `score_log` turns them into the state samples hil.metrics.flight_metrics
takes, so the figures follow the same definitions and maneuver segments as `hil run`'s:

- pose times: Vicon frames are evenly spaced, so the arrivals are fitted to a line in the
  frame number (`frame_line`: t = a + T n, least squares on the frames within 3 MAD, then the
  median residual as offset), which removes jitter and stalls; the lab's measured Vicon
  latency (configs/estimator.toml `latency_s`) is taken off, placing each pose at its capture;
- positions and attitudes on the frame grid (missing frames interpolated), low-passed without
  phase (SMOOTH_HZ, above the flights' content, below the noise); velocity, acceleration and
  body rates are their derivatives; EDGE_S at both ends is left out;
- the trajectory's t = 0, completion, tube exits and fallback come from the same log's /tick
  rows and last /status, as `hil run` takes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.collect import active_mask, last_counters, tick_late_p99, tracking_window
from hil.metrics import FlightRecord, flight_metrics
from hil.plots import FlownRun
from protocol import FlightLog, ReferenceArtifact, read_flight_log

SMOOTH_HZ = 30.0
"""Hz: zero-phase low-pass of the poses (4th order). The library's fastest content (flips,
~2000 deg/s over ~0.3 s) stays below it; 0.25 mm of noise at 400 Hz differentiates to
~0.7 m/s^2 at 30 Hz."""
EDGE_S = 0.1
"""s left out at both ends of the pose record: the zero-phase filter's transients there
would read as motion (a robot at rest on the floor judged moving)."""


def frame_line(frames: np.ndarray, t: np.ndarray) -> tuple[float, float, np.ndarray]:
    """(a, T, inliers): arrivals t (N,) s against frame numbers (N,), t = a + T n."""
    n = frames.astype(float) - float(frames[0])
    keep = np.ones(n.shape, dtype=bool)
    a, slope = 0.0, 0.0
    for _ in range(4):
        slope, a = np.polyfit(n[keep], t[keep], 1)
        r = t - (a + slope * n)
        mad = float(np.median(np.abs(r[keep] - np.median(r[keep])))) + 1e-9
        keep = np.abs(r - np.median(r[keep])) < 3.0 * 1.4826 * mad
    a += float(np.median((t - (a + slope * n))[keep]))
    return float(a - slope * float(frames[0])), float(slope), keep


def _longest_counting(frames: np.ndarray) -> slice:
    """The longest stretch over which the frame numbers increase (a Vicon restart cuts)."""
    cuts = np.flatnonzero(np.diff(frames) <= 0)
    bounds = np.r_[0, cuts + 1, frames.size]
    k = int(np.argmax(np.diff(bounds)))
    return slice(int(bounds[k]), int(bounds[k + 1]))


def mocap_states(log: FlightLog, latency: float) -> tuple[np.ndarray, np.ndarray]:
    """(t (N,) s at capture, x (N, 13) [p, v, q, omega]) from the log's /mocap poses.

    Raises ValueError for a log without poses."""
    from scipy.signal import butter, filtfilt  # scipy: only scoring needs it

    m = log.mocap
    if not m or len(m.get("t", ())) < 50:
        raise ValueError("the flight log has no /mocap poses (a server that did not record "
                         "them, docs/protocol.md): it cannot be scored without truth")
    frames = m["frame"].astype(np.int64)
    order = np.argsort(frames, kind="stable")
    frames, t, p, q = frames[order], m["t"][order], m["p"][order], m["q"][order]
    s = _longest_counting(frames)
    frames, t, p, q = frames[s], t[s], p[s], q[s]
    a, period, _ = frame_line(frames, t)
    q = q.copy()
    for k in range(1, len(q)):  # sign continuity before interpolating
        if float(q[k] @ q[k - 1]) < 0.0:
            q[k] = -q[k]
    grid = np.arange(frames[0], frames[-1] + 1)
    tg = a + period * grid.astype(float) - latency
    pg = np.stack([np.interp(grid, frames, p[:, i]) for i in range(3)], axis=1)
    qg = np.stack([np.interp(grid, frames, q[:, i]) for i in range(4)], axis=1)
    b, c = butter(4, min(SMOOTH_HZ, 0.4 / period), fs=1.0 / period)
    pg = filtfilt(b, c, pg, axis=0)
    qg = filtfilt(b, c, qg, axis=0)
    qg /= np.linalg.norm(qg, axis=1, keepdims=True)
    v = np.gradient(pg, tg, axis=0)
    qd = np.gradient(qg, tg, axis=0)
    w, x, y, z = qg.T
    om = np.stack([2.0 * (w * qd[:, 1] - x * qd[:, 0] - y * qd[:, 3] + z * qd[:, 2]),
                   2.0 * (w * qd[:, 2] + x * qd[:, 3] - y * qd[:, 0] - z * qd[:, 1]),
                   2.0 * (w * qd[:, 3] - x * qd[:, 2] + y * qd[:, 1] - z * qd[:, 0])], axis=1)
    keep = slice(round(EDGE_S / period), len(tg) - round(EDGE_S / period))
    return tg[keep], np.concatenate([pg, v, qg, om], axis=1)[keep]


@dataclass(frozen=True)
class Scored:
    """A scored flight: metrics (hil.metrics keys, `crash` None: mocap cannot tell), the
    flown run for the plots (trajectory time, mocap states), and t_start (server s)."""

    metrics: dict[str, Any]
    run: FlownRun
    t_start: float


def score_log(path: str | Path, ref: ReferenceArtifact, latency: float) -> Scored:
    """The flight metrics of one server log from its mocap poses (module docstring)."""
    log = read_flight_log(path)
    ticks = log.ticks
    win = tracking_window(ticks["t"], ticks["mode"], ticks["t_traj"])
    t, x = mocap_states(log, latency)
    seg_end = max(b for _, b in ref.segments) if ref.segments else ref.duration
    counters = last_counters(log.status)
    late = ticks.get("tick_late_us")
    missed = None
    for st in reversed(log.status):
        dac = st.get("dac")
        if isinstance(dac, dict) and dac.get("missed") is not None:
            missed = int(dac["missed"])
            break
    rec = FlightRecord(
        t=t, x=x, t_start=win.t_start, crashed=None,
        completed=win.exit_mode == "LANDED" and win.duration >= seg_end - 0.01,
        tube_exits=int(counters.get("tube_exits", 0)),
        fallback_engaged=int(counters.get("fallback_engaged", 0)) > 0,
        tick_late_p99_us=(tick_late_p99(late, active_mask(ticks["mode"]))
                          if late is not None else None),
        dac_missed=missed)
    m = flight_metrics(rec, ref)
    m["source"] = "mocap"
    return Scored(m, FlownRun(t - win.t_start, x), win.t_start)


def controller_of(path: str | Path) -> str:
    """The controller a log's TRACKING was flown with (its /status), or "unknown"."""
    for st in read_flight_log(path).status:
        c = st.get("controller")
        if isinstance(c, str) and c:
            return c
    return "unknown"


def rms_difference(a: dict[str, Any], b: dict[str, Any],
                   keys: tuple[str, ...] = ("rms_lateral_cm", "rms_altitude_cm",
                                            "rms_position_cm")) -> dict[str, float]:
    """|a[k] - b[k]| per key (cm): how far a mocap score is from a truth score."""
    return {k: abs(float(a[k]) - float(b[k])) for k in keys
            if a.get(k) is not None and b.get(k) is not None
            and math.isfinite(float(a[k])) and math.isfinite(float(b[k]))}
