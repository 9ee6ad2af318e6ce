"""The hover flown through the control port: arm, take off, hover, land, disarm.

`fly_hover` flies it on a started `Rig` and returns the phases' times as the operator saw
them, with each process's CPU use over the hover. Used by bench/realtime_hover.py and
bench/tick_gaps.py.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from typing import Any

from hover_rig import ControlError, Rig


@dataclass
class HoverTimeline:
    """Monotonic times (s) of the flight's phases, seen by the operator. failure: why the
    hover did not complete as flown (a watchdog's mode), or None."""

    takeoff: float
    hover: float
    hover_end: float
    landed: float
    cpu_hover: dict[str, float]
    status_hover_end: dict[str, Any]
    failure: str | None = None


def fly_hover(rig: Rig, seconds: float) -> HoverTimeline:
    """arm, takeoff, hover `seconds`, land, disarm through the control port. A watchdog that
    ends the hover early is recorded in `failure` (the figures still cover the flight)."""
    rig.ctl("arm")
    t_takeoff = time.monotonic()
    rig.ctl("takeoff")
    _, t_hover = rig.wait_mode("HOVER", timeout=15.0, poll=0.05)
    cpu0 = rig.cpu_times()
    w0 = time.monotonic()
    failure = None
    while time.monotonic() < t_hover + seconds:
        time.sleep(min(0.5, max(0.0, t_hover + seconds - time.monotonic())))
        m = rig.mode()
        if m != "HOVER":
            st = rig.ctl("status")
            last = (st.get("events") or [{}])[-1]
            failure = (f"left HOVER after {time.monotonic() - t_hover:.1f} s: "
                       f"{last.get('event')} -> {st.get('mode')} ({last.get('why')})")
            break
    cpu1 = rig.cpu_times()
    w1 = time.monotonic()
    st = rig.ctl("status")
    t_end = time.monotonic()
    if failure is None:
        rig.ctl("land")
        _, t_landed = rig.wait_mode("LANDED", timeout=20.0, poll=0.05)
        rig.ctl("disarm")
    else:
        with contextlib.suppress(ControlError, TimeoutError):
            rig.wait_mode(("LANDED", "KILLED", "IDLE"), timeout=20.0, poll=0.05)
        t_landed = time.monotonic()
    cpu = {k: (cpu1[k] - cpu0[k]) / (w1 - w0) for k in cpu1 if k in cpu0}
    return HoverTimeline(t_takeoff, t_hover, t_end, t_landed, cpu, st, failure)


__all__ = ["HoverTimeline", "fly_hover"]
