"""From the logs of one HIL flight to a metrics.FlightRecord (pure functions, no I/O).

Time bases: the server's flight log stamps every /tick row with "t", the server process's
`time.monotonic()`; the emulator's truth log stamps every sample with the plant core's time,
which the emulator shell advances to `time.monotonic()` of its own process. Both are
CLOCK_MONOTONIC of the same host, so the two logs share one clock and need no offset. The
trajectory's t = 0 is the server's TRACKING entry: every TRACKING row carries
t_traj = t - t0, so t0 = t - t_traj exactly. `estimate_lag` checks the shared clock from the
data (the UKF estimate against the truth), and the run reports it as a diagnostic.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.metrics import FlightRecord
from protocol import ReferenceArtifact


@dataclass(frozen=True)
class TrackingWindow:
    """t_start: server time of the trajectory's t = 0 (s). t_end: last TRACKING tick (s).
    exit_mode: the mode after TRACKING ("LANDED", "RECOVERY", ...; None if the log ends in
    TRACKING). modes: the sequence of distinct modes of the whole log."""

    t_start: float
    t_end: float
    exit_mode: str | None
    modes: tuple[str, ...]

    @property
    def duration(self) -> float:
        return self.t_end - self.t_start


def base_mode(mode: str) -> str:
    """'TRACKING(saccade)' -> 'TRACKING'."""
    return str(mode).split("(")[0]


def mode_sequence(modes: Sequence[str]) -> tuple[str, ...]:
    """Distinct consecutive modes: [A, A, B, A] -> (A, B, A)."""
    out: list[str] = []
    for m in modes:
        m = str(m)
        if not out or out[-1] != m:
            out.append(m)
    return tuple(out)


def tracking_window(t: np.ndarray, modes: np.ndarray, t_traj: np.ndarray) -> TrackingWindow:
    """The first TRACKING phase of a flight log's /tick rows (t, mode, t_traj: (N,)).
    Raises ValueError when the log holds no TRACKING row."""
    is_tr = np.array([base_mode(m) == "TRACKING" for m in modes], dtype=bool)
    idx = np.flatnonzero(is_tr)
    if idx.size == 0:
        raise ValueError("the flight log has no TRACKING phase: the trajectory never started")
    i0 = int(idx[0])
    # the end of the first contiguous run of TRACKING rows
    breaks = np.flatnonzero(np.diff(idx) > 1)
    i1 = int(idx[breaks[0]]) if breaks.size else int(idx[-1])
    t_start = float(t[i0] - t_traj[i0])
    exit_mode = base_mode(str(modes[i1 + 1])) if i1 + 1 < len(modes) else None
    return TrackingWindow(t_start, float(t[i1]), exit_mode,
                          mode_sequence([str(m) for m in modes]))


def active_mask(modes: np.ndarray) -> np.ndarray:
    """Rows in which the robot is armed or flying (not IDLE)."""
    return np.array([base_mode(m) != "IDLE" for m in modes], dtype=bool)


def tick_late_p99(late_us: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    """p99 of the tick lateness (us) over the masked rows (NaN rows ignored)."""
    v = np.asarray(late_us, dtype=float)
    if mask is not None:
        v = v[mask]
    v = v[np.isfinite(v)]
    return float(np.percentile(v, 99.0)) if v.size else None


def crash_of(truth: dict[str, np.ndarray], summary: dict[str, Any] | None) -> str | None:
    """The emulator's crash as 'reason at t = ... s' (None: no crash)."""
    if summary is not None and summary.get("crash"):
        c = summary["crash"]
        if isinstance(c, dict):
            return f"{c.get('reason', 'crash')}: {c.get('detail', '')}".strip(": ")
        return str(c)
    kinds = truth.get("event_kind")
    if kinds is not None:
        for kind, text in zip(kinds, truth["event_json"], strict=False):
            if str(kind) == "crash":
                d = json.loads(str(text))
                return f"{d.get('reason', 'crash')}: {d.get('detail', '')}".strip(": ")
    return None


def last_counters(status: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The core counters of the last /status snapshot that has them."""
    for st in reversed(status):
        c = st.get("counters")
        if isinstance(c, dict):
            return c
    return {}


def truth_state(truth: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(t (N,), x (N, 13)) from read_truth's arrays, time-sorted."""
    t = np.asarray(truth["t"], dtype=float)
    x = np.concatenate([truth["p"], truth["v"], truth["q"], truth["omega"]], axis=1)
    order = np.argsort(t, kind="stable")
    return t[order], x[order]


def estimate_lag(t_est: np.ndarray, p_est: np.ndarray, t_true: np.ndarray,
                 p_true: np.ndarray, window: tuple[float, float],
                 max_lag: float = 0.02, step: float = 0.0005) -> tuple[float, float]:
    """Clock check: the shift d (s) minimising the RMS of p_est(t) - p_true(t - d) over the
    window (server times), and that RMS (m). A shared clock gives |d| of a few ms at most
    (what the UKF's latency correction leaves)."""
    sel = (t_est >= window[0]) & (t_est <= window[1]) & np.all(np.isfinite(p_est), axis=1)
    if np.count_nonzero(sel) < 10:
        return float("nan"), float("nan")
    te, pe = t_est[sel], p_est[sel]
    best = (float("nan"), float("inf"))
    for d in np.arange(-max_lag, max_lag + step / 2, step):
        pt = np.stack([np.interp(te - d, t_true, p_true[:, i]) for i in range(3)], axis=1)
        rms = float(np.sqrt(np.mean(np.sum((pe - pt) ** 2, axis=1))))
        if rms < best[1]:
            best = (float(d), rms)
    return best


def flight_record(ticks: dict[str, np.ndarray], status: Sequence[dict[str, Any]],
                  truth: dict[str, np.ndarray], summary: dict[str, Any] | None,
                  ref: ReferenceArtifact) -> tuple[FlightRecord, TrackingWindow]:
    """Everything metrics.flight_metrics needs from one flight's logs.

    completed: TRACKING ran past the end of the last maneuver segment and ended in LANDED
    (a fallback to RECOVERY, an abort or a kill leaves it False).
    """
    win = tracking_window(ticks["t"], ticks["mode"], ticks["t_traj"])
    t, x = truth_state(truth)
    seg_end = max(b for _, b in ref.segments) if ref.segments else ref.duration
    completed = win.exit_mode == "LANDED" and win.duration >= seg_end - 0.01
    counters = last_counters(status)
    late = ticks.get("tick_late_us")
    p99 = tick_late_p99(late, active_mask(ticks["mode"])) if late is not None else None
    if p99 is None:
        for st in reversed(status):
            v = (st.get("tick") or {}).get("late_p99_us")
            if v is not None:
                p99 = float(v)
                break
    missed: int | None = None
    if summary is not None and isinstance(summary.get("dac"), dict):
        missed = int(summary["dac"].get("missed", 0))
    rec = FlightRecord(
        t=t, x=x, t_start=win.t_start, crashed=crash_of(truth, summary), completed=completed,
        tube_exits=int(counters.get("tube_exits", 0)),
        fallback_engaged=int(counters.get("fallback_engaged", 0)) > 0,
        tick_late_p99_us=p99, dac_missed=missed)
    return rec, win
