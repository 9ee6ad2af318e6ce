"""Flight metrics: one definition for `hil run` and `rtmpc eval`.

docs/architecture.md, "Flight metrics", defines them.

Errors are ground truth against the reference over the maneuver segments. Inputs are in SI;
the reported figures are in cm, cm/s, m/s^2 and degrees as the paper reports them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol import ReferenceArtifact
from robot_model import body_z

METRIC_KEYS = (
    "trajectory", "scenario", "controller", "rate_hz", "repeats", "success",
    "rms_lateral_cm", "rms_altitude_cm", "rms_position_cm", "max_speed_cms", "mean_speed_cms",
    "max_accel_ms2", "max_body_angle_deg", "max_angular_speed_dps", "tube_exits",
    "fallback_engaged", "tick_late_p99_us", "dac_missed",
)
UPRIGHT_DEG = 30.0
REST_SPEED = 0.05  # m/s


@dataclass(frozen=True)
class FlightRecord:
    """What one flight produced, in SI.

    t: (N,) s, truth sample times on the plant clock. x: (N, 13) true states.
    t_start: plant time at which the trajectory's t = 0 was flown (TRACKING began).
    crashed: crash reason or None. completed: the trajectory ran to its end (no abort).
    tube_exits, fallback_engaged: from the server. tick_late_p99_us, dac_missed: real-time
    health (None in lockstep).
    """

    t: np.ndarray
    x: np.ndarray
    t_start: float
    crashed: str | None
    completed: bool
    tube_exits: int = 0
    fallback_engaged: bool = False
    tick_late_p99_us: float | None = None
    dac_missed: int | None = None


def sample_reference(ref: ReferenceArtifact, tau: np.ndarray) -> np.ndarray:
    """Reference positions (M, 3) at trajectory times tau (s), linear interpolation."""
    return np.stack([np.interp(tau, ref.t, ref.x[:, i]) for i in range(3)], axis=-1)


def count_flips(q: np.ndarray) -> int:
    """Complete flips: passes from upright (R33 > 0.5) through inverted (R33 < -0.5) and back."""
    c = body_z(q)[:, 2]
    flips, state = 0, "up"
    for v in c:
        if state == "up" and v < -0.5:
            state = "inverted"
        elif state == "inverted" and v > 0.5:
            flips += 1
            state = "up"
    return flips


def flight_metrics(rec: FlightRecord, ref: ReferenceArtifact) -> dict[str, Any]:
    """The per-run metric keys of docs/architecture.md, "Flight metrics".

    The what-was-flown keys are left out."""
    tau = rec.t - rec.t_start
    mask = np.zeros(tau.shape, dtype=bool)
    for a, b in ref.segments:
        mask |= (tau >= a) & (tau <= b)
    if not np.any(mask):
        raise ValueError("no truth samples inside the maneuver segment: flight too short")
    x = rec.x
    err = x[mask, 0:3] - sample_reference(ref, tau[mask])
    lat2 = err[:, 0] ** 2 + err[:, 1] ** 2
    alt2 = err[:, 2] ** 2
    speed = np.linalg.norm(x[:, 3:6], axis=1)
    dt = np.gradient(rec.t)
    acc = np.gradient(x[:, 3:6], axis=0) / np.maximum(dt, 1e-9)[:, None]
    accn = np.linalg.norm(acc, axis=1)
    angle = np.degrees(np.arccos(np.clip(body_z(x[:, 6:10])[:, 2], -1.0, 1.0)))
    wn = np.degrees(np.linalg.norm(x[:, 10:13], axis=1))
    final_up = float(angle[-1]) < UPRIGHT_DEG
    at_rest = float(speed[-1]) < REST_SPEED and float(x[-1, 2]) < 0.01
    flips_ok = count_flips(x[:, 6:10]) >= ref.flips
    success = rec.crashed is None and final_up and at_rest and flips_ok and rec.completed
    return {
        "success": bool(success),
        "rms_lateral_cm": 100.0 * math.sqrt(float(np.mean(lat2))),
        "rms_altitude_cm": 100.0 * math.sqrt(float(np.mean(alt2))),
        "rms_position_cm": 100.0 * math.sqrt(float(np.mean(lat2 + alt2))),
        "max_speed_cms": 100.0 * float(np.max(speed[mask])),
        "mean_speed_cms": 100.0 * float(np.mean(speed[mask])),
        "max_accel_ms2": float(np.max(accn[mask])),
        "max_body_angle_deg": float(np.max(angle[mask])),
        "max_angular_speed_dps": float(np.max(wn[mask])),
        "tube_exits": int(rec.tube_exits),
        "fallback_engaged": bool(rec.fallback_engaged),
        "tick_late_p99_us": rec.tick_late_p99_us,
        "dac_missed": rec.dac_missed,
        "flips_completed": count_flips(x[:, 6:10]),
        "crash": rec.crashed,
    }


def aggregate(runs: list[dict[str, Any]], *, trajectory: str, scenario: str, controller: str,
              rate_hz: float) -> dict[str, Any]:
    """Top level = mean over repeats (success only if every run succeeded), plus `runs`."""
    if not runs:
        raise ValueError("no runs to aggregate")
    out: dict[str, Any] = {"trajectory": trajectory, "scenario": scenario,
                           "controller": controller, "rate_hz": rate_hz, "repeats": len(runs)}
    out["success"] = all(r["success"] for r in runs)
    for key in METRIC_KEYS[6:]:
        vals = [r[key] for r in runs if r.get(key) is not None]
        if key == "fallback_engaged":
            out[key] = any(bool(v) for v in vals)
        else:
            out[key] = float(np.mean(vals)) if vals else None
    out["runs"] = runs
    return out


PLANT_EVENTS = ("tether_wrap", "tether_snag", "fault", "crash")
"""Emulator event kinds listed in a flight's metrics (`plant_events`): the disturbances a
controller is not told about, and the crash."""


def plant_events(events: list[dict[str, Any]], t_start: float | None) -> list[dict[str, Any]]:
    """The emulator events of PLANT_EVENTS kinds, with `t_traj` (s, trajectory time: host time
    minus the start of tracking; None before tracking began) in place of host time."""
    out = []
    for e in events:
        if e.get("kind") not in PLANT_EVENTS:
            continue
        d = {k: v for k, v in e.items() if k != "t"}
        t = float(e["t"])
        d["t_traj"] = None if t_start is None or t < t_start else round(t - t_start, 4)
        out.append(d)
    return out
