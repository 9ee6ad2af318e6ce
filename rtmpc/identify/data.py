"""What identification reads from a server flight log: poses on the Vicon frame grid, the
amplitudes the DAC latched per cycle, the airborne stretches. Nothing else is read.

Pose times. Vicon sends no time stamp; a frame's arrival is its capture plus the Tracker's
latency plus jitter, with stalls that hold frames back. The arrivals are fitted to a line in
the frame number (hil.score.frame_line, as scoring does), so each pose is placed at capture +
latency without jitter or stall: the latency itself stays in the loop's total delay.

Latched amplitudes. The DAC applies, at the start of cycle k, the newest command for k that
arrived before that start. Per cycle the last command sent at least TRANSIT before the
phase lock's start time (`t_cycle`) is taken.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.score import frame_line
from protocol import FLAG_KILL, read_flight_log

TRANSIT = 2.0e-4
"""s: a command sent later than this before its cycle's start is taken to miss it."""
MIN_HEIGHT = 0.06
"""m: poses lower than this are left out (ground contact and ground effect)."""
MIN_RUN_S = 1.0
"""s: airborne stretches shorter than this are left out."""


class IdentifyError(ValueError):
    """A log that cannot be used for identification, with the reason."""


@dataclass(frozen=True)
class Run:
    """One airborne stretch of poses on the frame grid.

    t: (N,) s, pose times (capture + latency, from the frame line). p: (N, 3) m. q: (N, 4)
    unit quaternions, sign-continuous. Missing frames are interpolated.
    """

    t: np.ndarray
    p: np.ndarray
    q: np.ndarray


@dataclass(frozen=True)
class FlightData:
    """One log's identification data.

    period: Vicon frame period (s). runs: the airborne stretches. t_cycle: (K,) s, cycle
    starts. amps: (K, 4) V latched at them. jitter: std of the arrivals about the frame
    line (s, stalls excluded). source: the log's path. trajectory: the library trajectory
    flown (None: no TRACKING phase). t_start: server time of its t = 0 (s).
    """

    period: float
    runs: tuple[Run, ...]
    t_cycle: np.ndarray
    amps: np.ndarray
    jitter: float
    source: str
    trajectory: str | None = None
    t_start: float = float("nan")


def tracking_start(ticks: dict[str, np.ndarray]) -> tuple[str | None, float]:
    """(trajectory, server time of its t = 0) of the first TRACKING rows of /tick."""
    modes = ticks.get("mode")
    if modes is None:
        return None, float("nan")
    for i, m in enumerate(modes):
        m = str(m)
        if m.startswith("TRACKING(") and m.endswith(")"):
            return m[len("TRACKING("):-1], float(ticks["t"][i] - ticks["t_traj"][i])
    return None, float("nan")


def _runs(frames: np.ndarray, tl: np.ndarray, p: np.ndarray, q: np.ndarray) -> list[Run]:
    """Airborne stretches of consecutive frames (gaps interpolated) above MIN_HEIGHT."""
    high = p[:, 2] > MIN_HEIGHT
    out: list[Run] = []
    idx = np.flatnonzero(high)
    if idx.size == 0:
        return out
    # stretches: consecutive accepted poses, frame gaps of at most 10 frames
    breaks = np.flatnonzero((np.diff(idx) > 1) | (np.diff(frames[idx]) > 10))
    starts = np.r_[0, breaks + 1]
    ends = np.r_[breaks, idx.size - 1]
    for s, e in zip(starts, ends, strict=True):
        sel = idx[s:e + 1]
        f = frames[sel]
        grid = np.arange(f[0], f[-1] + 1)
        tg = np.interp(grid, f, tl[sel])
        if tg[-1] - tg[0] < MIN_RUN_S:
            continue
        pg = np.stack([np.interp(grid, f, p[sel, i]) for i in range(3)], axis=1)
        qs = q[sel].copy()
        for k in range(1, len(qs)):  # sign continuity
            if float(qs[k] @ qs[k - 1]) < 0.0:
                qs[k] = -qs[k]
        qg = np.stack([np.interp(grid, f, qs[:, i]) for i in range(4)], axis=1)
        qg /= np.linalg.norm(qg, axis=1, keepdims=True)
        out.append(Run(tg, pg, qg))
    return out


def latched(t_send: np.ndarray, cycles: np.ndarray, t_cycle: np.ndarray, amps: np.ndarray,
            flags: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t_cycle (K,), amps (K, 4)): per cycle, the last command sent TRANSIT before it."""
    ok = (t_send <= t_cycle - TRANSIT) & np.all(np.isfinite(amps), axis=1)
    c, tc, a, fl = cycles[ok], t_cycle[ok], amps[ok], flags[ok]
    order = np.lexsort((t_send[ok], c))
    c, tc, a, fl = c[order], tc[order], a[order], fl[order]
    last = np.r_[c[1:] != c[:-1], True]
    a = a[last].copy()
    a[(fl[last].astype(int) & FLAG_KILL) != 0] = 0.0
    return tc[last], a


def load_flight(path: str | Path) -> FlightData:
    """A server flight log's identification data. Raises IdentifyError with the reason."""
    log = read_flight_log(path)
    m, d = log.mocap, log.dac
    if not m or not d or len(m.get("t", ())) < 100 or len(d.get("t", ())) < 100:
        raise IdentifyError(f"{path}: no /mocap and /dac channels (a log of a server that "
                            "did not record poses and commands, docs/protocol.md)")
    frames = m["frame"].astype(np.int64)
    order = np.argsort(frames, kind="stable")
    frames, t = frames[order], m["t"][order]
    p, q = m["p"][order], m["q"][order]
    if np.any(np.diff(frames) <= 0):  # a Vicon restart: keep the longest counting stretch
        cuts = np.flatnonzero(np.diff(frames) <= 0)
        bounds = np.r_[0, cuts + 1, frames.size]
        k = int(np.argmax(np.diff(bounds)))
        s = slice(bounds[k], bounds[k + 1])
        frames, t, p, q = frames[s], t[s], p[s], q[s]
    a, period, keep = frame_line(frames, t)
    tl = a + period * frames.astype(float)
    jitter = float(np.std((t - tl)[keep]))
    runs = _runs(frames, tl, p, q)
    if not runs:
        raise IdentifyError(f"{path}: no airborne stretch of {MIN_RUN_S:g} s above "
                            f"{100 * MIN_HEIGHT:g} cm")
    tc, amps = latched(d["t"], d["cycle"].astype(np.int64), d["t_cycle"], d["amps"],
                       d["flags"])
    name, t_start = tracking_start(log.ticks)
    return FlightData(period, tuple(runs), tc, amps, jitter, str(path), name, t_start)
