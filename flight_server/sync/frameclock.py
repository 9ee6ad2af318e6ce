"""Frame clock of the mocap stream (sans-I/O): a frame's time from its number, not its arrival.

Vicon frames carry a frame number but no time stamp. The cameras capture on their own steady
clock, so the arrival of frame n on time is a line, t(n) = a + b n (b the frame period, a
the capture phase plus the usual latency), plus a little jitter; a frame held back on the way
(a Tracker or network stall, a delay spike) arrives late of that line. Stamping such a frame
with its arrival would hand the filter an old pose as a current one (20 ms late at 1.3 m/s:
a 2.6 cm jump). `FrameClock` fits the line to the last `window` arrivals (least squares with
MAD outlier rejection, `flight_server.phaselock.robust_line`, refitted every `fit_every`
frames) and stamps a frame arriving later than the line by more than max(`reject_sigmas`
sigma, `reject_floor_s`) at the line (never earlier than `max_correction_s` before its
arrival), a frame on time or early at its arrival: a stamp is never later than the arrival.

A lasting change of the delay (a new network path) looks like a run of late frames that
agree on one lateness: after `relock_after` of them in a row the clock starts over (stamps
are arrivals until `min_frames` frames are fitted again), as after a frame-counter restart
(`reset`). Frames are given as signed offsets from a reference frame (wrap handled by the
caller, `flight_server.mocap.frame_delta`). Times in s (host monotonic).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from flight_server.sync.phaselock import MAD_TO_SIGMA, robust_line
from protocol import Section


@dataclass(frozen=True)
class FrameClockConfig:
    """window / fit_every / min_frames: frames (fit window, refit interval, frames before
    the first fit). reject_sigmas, reject_floor_s (s): a frame later than the line by more
    than max(reject_sigmas * sigma, reject_floor_s) is late. max_correction_s (s): most a
    stamp is moved before its arrival. relock_after: late frames in a row that agree on one
    lateness (spread under the threshold) before the clock starts over. min_period_s /
    max_period_s: plausible frame periods (s); a fit outside is refused. enabled: False
    stamps every frame at its arrival."""

    enabled: bool = True
    window: int = 400
    fit_every: int = 40
    min_frames: int = 40
    reject_sigmas: float = 5.0
    reject_floor_s: float = 0.0005
    max_correction_s: float = 0.05
    relock_after: int = 20
    min_period_s: float = 1.0 / 2000.0
    max_period_s: float = 1.0 / 50.0

    def __post_init__(self) -> None:
        if not 8 <= self.min_frames <= self.window:
            raise ValueError("frame clock: need 8 <= min_frames <= window")
        if self.fit_every < 1 or self.relock_after < 2:
            raise ValueError("frame clock: fit_every >= 1 and relock_after >= 2")
        if not 0.0 < self.min_period_s < self.max_period_s:
            raise ValueError("frame clock: need 0 < min_period_s < max_period_s")

    @classmethod
    def from_section(cls, s: Section) -> FrameClockConfig:
        return cls(
            enabled=s.bool("frame_clock", True),
            window=s.int("frame_clock_window", 400, lo=8, hi=100_000),
            fit_every=s.int("frame_clock_fit_every", 40, lo=1, hi=100_000),
            min_frames=s.int("frame_clock_min_frames", 40, lo=8, hi=100_000),
            reject_sigmas=s.float("frame_clock_reject_sigmas", 5.0, lo=1.0, hi=100.0),
            reject_floor_s=s.float("frame_clock_reject_floor_ms", 0.5, lo=0.01, hi=100.0) * 1e-3,
            max_correction_s=s.float("frame_clock_max_correction_ms", 50.0, lo=0.1,
                                     hi=10_000.0) * 1e-3,
            relock_after=s.int("frame_clock_relock_after", 20, lo=2, hi=100_000),
        )


class FrameClock:
    """Stamps frames by the fitted arrival line of their numbers (see module docstring)."""

    def __init__(self, cfg: FrameClockConfig | None = None) -> None:
        self.cfg = cfg or FrameClockConfig()
        n = self.cfg.window
        self._k = np.zeros(n)
        self._t = np.zeros(n)
        self.late = 0          # frames stamped before their arrival
        self.relocks = 0       # starts over after a lasting delay change
        self.refused_fits = 0  # fits with an implausible period
        self.max_lateness_s = 0.0
        self.reset()

    def reset(self) -> None:
        """Forget the line (a frame-counter restart, a new stream); counters are kept."""
        self._i = 0
        self._n = 0
        self._since_fit = 0
        self._fitted = False
        self._a = 0.0  # s: arrival line at frame offset kref
        self._b = 0.0  # s per frame
        self._kref = 0.0
        self._thr = math.inf
        self._run: list[float] = []

    @property
    def fitted(self) -> bool:
        return self._fitted

    @property
    def rate_hz(self) -> float | None:
        """The fitted frame rate (Hz), None before the first fit."""
        return 1.0 / self._b if self._fitted else None

    def expected(self, k: float) -> float:
        """Arrival on time of frame offset k (s); nan before the first fit."""
        return self._a + self._b * (k - self._kref) if self._fitted else math.nan

    def stamp(self, k: int, t_arrival: float) -> float:
        """The time to stamp frame offset k that arrived at t_arrival (s): <= t_arrival."""
        cfg = self.cfg
        if not cfg.enabled:
            return t_arrival
        out = t_arrival
        if self._fitted:
            lateness = t_arrival - (self._a + self._b * (k - self._kref))
            if lateness > self._thr:
                run = self._run
                run.append(lateness)
                if len(run) >= cfg.relock_after and max(run) - min(run) <= self._thr:
                    self.relocks += 1
                    self.reset()
                else:
                    self.late += 1
                    self.max_lateness_s = max(self.max_lateness_s, lateness)
                    out = t_arrival - min(lateness, cfg.max_correction_s)
                    if len(run) >= cfg.relock_after:
                        del run[0]
            else:
                self._run.clear()
        i = self._i
        self._k[i] = float(k)
        self._t[i] = t_arrival
        self._i = (i + 1) % cfg.window
        self._n = min(self._n + 1, cfg.window)
        self._since_fit += 1
        if self._n >= cfg.min_frames and (not self._fitted or self._since_fit >= cfg.fit_every):
            self._fit(float(k), t_arrival)
        return out

    def _fit(self, kref: float, tref: float) -> None:
        cfg = self.cfg
        n = self._n
        k = self._k[:n] - kref
        t = self._t[:n] - tref
        a, b, mask = robust_line(k, t, cfg.reject_sigmas, cfg.reject_floor_s)
        self._since_fit = 0
        if not (math.isfinite(b) and cfg.min_period_s <= b <= cfg.max_period_s):
            self.refused_fits += 1
            return
        r = t[mask] - (a + b * k[mask])
        mad = float(np.median(np.abs(r - float(np.median(r))))) if r.size else 0.0
        self._thr = max(cfg.reject_sigmas * MAD_TO_SIGMA * mad, cfg.reject_floor_s)
        self._kref = kref
        self._a = tref + a
        self._b = b
        self._fitted = True

    def status(self) -> dict[str, Any]:
        """Counters and the fit, for /status (rate Hz, threshold and largest lateness ms)."""
        rate = self.rate_hz
        return {"enabled": self.cfg.enabled, "fitted": self._fitted,
                "rate_hz": None if rate is None else round(rate, 3),
                "late": self.late, "relocks": self.relocks, "refused_fits": self.refused_fits,
                "late_threshold_ms": round(self._thr * 1e3, 3) if self._fitted else None,
                "max_lateness_ms": round(self.max_lateness_s * 1e3, 3)}
