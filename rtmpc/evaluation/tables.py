"""Text tables of lockstep evaluation metrics (the output of `rtmpc eval`)."""

from __future__ import annotations

from typing import Any

EVAL_SHOWN = ("success", "rms_lateral_cm", "rms_altitude_cm", "rms_position_cm",
              "max_speed_cms", "mean_speed_cms", "max_accel_ms2", "max_body_angle_deg",
              "max_angular_speed_dps", "tube_exits", "fallback_engaged")
"""The metrics the table shows, in order."""


def format_metrics(m: dict[str, Any]) -> str:
    """The metrics `m` of a lockstep evaluation as a table. Each row holds a metric's mean over
    the flights, then each flight's value. Each flight's emulator events follow."""
    lines = [f"{m['trajectory']} / {m['scenario']} / {m['controller']} "
             f"({m['repeats']} flights)"]
    for k in EVAL_SHOWN:
        v = m.get(k)
        runs = [r.get(k) for r in m.get("runs", [])]
        per = ", ".join(f"{x:.3g}" if isinstance(x, float) else str(x) for x in runs)
        shown = f"{v:.3f}" if isinstance(v, float) else str(v)
        lines.append(f"  {k:<24}{shown:>12}   [{per}]")
    for i, r in enumerate(m.get("runs", [])):
        evs = [format_event(e) for e in r.get("plant_events", [])]
        if evs:
            lines.append(f"  flight {i + 1} events: " + "; ".join(evs))
    return "\n".join(lines)


def format_event(e: dict[str, Any]) -> str:
    """One emulator event (hil.metrics.plant_events) in a line: its kind, its trajectory time
    (s), then its module, duration, fault kind or reason where it has them."""
    t = e.get("t_traj")
    at = "before tracking" if t is None else f"t={t:.3f} s"
    det = [f"module {e['module']}" if "module" in e else "",
           f"{float(e['duration']):.3f} s" if "duration" in e else "",
           str(e.get("fault", "")), str(e.get("reason", ""))]
    extra = ", ".join(d for d in det if d)
    return f"{e.get('kind')} {at}" + (f" ({extra})" if extra else "")
