"""Figures from a flight's logs: the ticks' continuity and the hover's accuracy and timing.

`tick_continuity` is used by bench/soak.py, bench/control_flood.py and
tests/system/test_faults_realtime.py. `analyse` gives the figures of bench/realtime_hover.py.
`hover_point` is also used by tests/system/test_flight_server.py.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from hover_flight import HoverTimeline

from flight_server.control import load_controller_config
from protocol import CONFIG_DIR, FlightLog


def tick_continuity(t: np.ndarray, late_us: np.ndarray | None = None,
                    period: float = 1e-3) -> dict[str, Any]:
    """Continuity of the ticks of a flight log. t: tick times (s); late_us: each tick's
    lateness (us), so t - late is its deadline, which lies on the scheduler's grid
    t0 + n period: then `missing` is exactly the number of grid ticks absent from the rows
    (the scheduler's skipped ticks, if the log lost nothing). Without late_us the gaps
    between the times are rounded. Also: rows, span (ticks), largest gap (s), and
    non-increasing steps."""
    if t.size < 2:
        return {"rows": int(t.size), "span": int(t.size), "missing": 0, "max_gap": 0.0,
                "backwards": 0}
    d = np.diff(t)
    if late_us is not None:
        dl = t - 1e-6 * np.nan_to_num(np.asarray(late_us, dtype=float))
        n = np.round((dl - dl[0]) / period).astype(np.int64)
        steps = np.diff(n)
        missing = int(np.sum(np.maximum(steps - 1, 0)))
        span = int(n[-1]) + 1
    else:
        missing = int(np.sum(np.maximum(np.round(d / period) - 1, 0)))
        span = round((t[-1] - t[0]) / period) + 1
    return {"rows": int(t.size), "span": span, "missing": missing, "max_gap": float(d.max()),
            "backwards": int(np.sum(d <= 0))}


def hover_point(truth: dict[str, np.ndarray], t_takeoff: float) -> np.ndarray:
    """Where the server holds the hover: the resting position at takeoff plus the
    configured takeoff height (configs/controller.toml [reference])."""
    rc = load_controller_config(CONFIG_DIR / "controller.toml").reference
    i = int(np.searchsorted(truth["t"], t_takeoff))
    p0 = truth["p"][max(0, min(i, truth["t"].size - 1))]
    return p0 + np.array([0.0, 0.0, rc.takeoff_height])


def percentiles(x: np.ndarray, qs: tuple[float, ...]) -> list[float]:
    """The percentiles `qs` (0-100) of `x`, NaN each when `x` is empty."""
    return [float(v) for v in np.percentile(x, qs)] if x.size else [float("nan")] * len(qs)


def analyse(log: FlightLog, truth: dict[str, np.ndarray], summary: dict[str, Any],
            tl: HoverTimeline, settle: float = 2.0) -> dict[str, Any]:
    """The benchmark figures (us, cm, fractions of one core)."""
    t = log.ticks["t"]
    w = (t >= tl.hover) & (t <= tl.hover_end)
    late = log.ticks["tick_late_us"][w]
    comp = log.ticks["tick_compute_us"][w]
    dt = np.diff(t[w]) * 1e6
    period_us = 1000.0
    lp50, lp99, lp999 = percentiles(late, (50.0, 99.0, 99.9))
    c50, c99 = percentiles(comp, (50.0, 99.0))
    st = tl.status_hover_end
    tw = (truth["t"] >= tl.hover + settle) & (truth["t"] <= tl.hover_end)
    p_hold = hover_point(truth, tl.takeoff)
    err = truth["p"][tw] - p_hold
    dist = np.linalg.norm(err, axis=1)
    dac_sum = summary.get("dac", {})
    return {
        "seconds": round(tl.hover_end - tl.hover, 2),
        "ticks": int(w.sum()),
        "tick_late_p50_us": round(lp50, 1),
        "tick_late_p99_us": round(lp99, 1),
        "tick_late_p999_us": round(lp999, 1),
        "tick_late_max_us": round(float(late.max()), 1) if late.size else None,
        "overruns": int(np.sum(dt > 1.5 * period_us)),
        "ticks_skipped": int(np.sum(np.maximum(np.round(dt / period_us) - 1, 0))),
        "compute_us_p50": round(c50, 1),
        "compute_us_p99": round(c99, 1),
        "compute_us_max": round(float(comp.max()), 1) if comp.size else None,
        "dac_missed": int(dac_sum.get("missed", -1)),
        "dac_late": int(dac_sum.get("late", -1)),
        "dac_applied": int(dac_sum.get("applied", -1)),
        "dac_phase_err_p99_us": st.get("dac", {}).get("phase_err_p99_us"),
        "mocap_to_dac_p50_us": st.get("latency_us", {}).get("mocap_to_dac_p50"),
        "mocap_to_dac_p99_us": st.get("latency_us", {}).get("mocap_to_dac_p99"),
        "rms_position_cm": round(100 * float(np.sqrt(np.mean(dist**2))), 3),
        "max_position_cm": round(100 * float(dist.max()), 3),
        "cpu_server": round(tl.cpu_hover.get("server", float("nan")), 3),
        "cpu_emulator": round(tl.cpu_hover.get("emulator", float("nan")), 3),
        "server_tick_overruns_all": st.get("tick", {}).get("overruns"),
        "server_gc_collections": st.get("tick", {}).get("gc_collections"),
        "server_realtime": st.get("server", {}).get("realtime"),
        "emulator_send_late_p99_us": summary.get("send_lateness_us", {}).get("p99"),
        "crash": summary.get("crash"),
        "failure": tl.failure,
        "t_hover": tl.hover,
    }


__all__ = ["analyse", "hover_point", "percentiles", "tick_continuity"]
