"""Takeoff anchoring: the policy's horizontal reference starts where the robot lifts off.

On the floor a robot cannot correct a horizontal position error: it rests on its legs and,
light on them at hover thrust, slides in a wind (or was set down off the start). A policy
shown that error on the floor commands torques the floor resists; once airborne it rushes
back at speeds its tube does not contain. `TakeoffAnchor` shows the policy (and its tube) the
robot's horizontal position relative to an offset o(t) (world, m), and its velocity less o':

- on the floor (estimated height below `lift_height`; at most until `max_wait_s` after the
  reference reached that height: a robot that has not lifted by then is shown its error) o
  follows the robot's position error, so the policy sees its reference's horizontal
  position, and o' = 0: it still sees the robot's own velocity and brakes a slide (shown the
  reference's velocity too, it let the robot slide 30 cm in the 160 cm/s wind:
  docs/results/findings.md);
- from the robot's liftoff o goes to zero along the quintic o0 (1 - 10 s^3 + 15 s^4 - 6 s^5),
  s = (t - t_lift) / T, T = `blend_s` (shortened so it ends END_MARGIN_S before the first
  maneuver segment at the latest), zero rate and acceleration at both ends;
- after that o = 0 and nothing is shifted.

Height, attitude and rates are never shifted. All vectors are world frame, SI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flight_server.control.reference import ReferenceTrack

FLOOR, BLEND, DONE = 0, 1, 2
END_MARGIN_S = 0.2   # s between the end of the return and the first maneuver segment


@dataclass(frozen=True)
class AnchorConfig:
    """lift_height: m, the robot counts as airborne from this estimated height.
    blend_s: s, duration of the offset's return to zero after liftoff (> 0).
    min_blend_s: s, shortest return when `end_before` leaves less.
    max_wait_s: s, how long after the reference reaches lift_height the robot may stay on
    the floor before the return starts anyway."""

    lift_height: float = 0.01
    blend_s: float = 0.8
    min_blend_s: float = 0.2
    max_wait_s: float = 0.3

    def __post_init__(self) -> None:
        if not (self.lift_height > 0.0 and self.blend_s > 0.0 and 0.0 < self.min_blend_s
                and self.max_wait_s >= 0.0):
            raise ValueError(f"anchor: lift_height, blend_s, min_blend_s must be > 0 and "
                             f"max_wait_s >= 0: {self}")


class TakeoffAnchor:
    """The horizontal offset of one takeoff. `start(track)` (or `reset`) at the start of a
    flight, then `shift(t, p, v, p_ref)` every control update until `active` is False."""

    def __init__(self, cfg: AnchorConfig) -> None:
        self.cfg = cfg
        self.phase = DONE
        self.dp = np.zeros(3)   # m, current offset (z always 0)
        self.dv = np.zeros(3)   # m/s, its rate
        self._end_before = 0.0
        self._floor_until = 0.0
        self._t_lift = 0.0
        self._T = 1.0
        self.lifted_at: float | None = None
        self.offset_at_lift = np.zeros(2)

    @property
    def active(self) -> bool:
        return self.phase != DONE

    def start(self, track: ReferenceTrack) -> None:
        """Start the takeoff of `track`: the return ends END_MARGIN_S before its first
        maneuver segment (its end when it has none) and waits for the robot at most until
        max_wait_s after the reference reaches lift_height."""
        seg0 = min((a for a, _ in track.segments), default=track.duration)
        self.reset(seg0 - END_MARGIN_S, track.liftoff_time(self.cfg.lift_height))

    def reset(self, end_before: float, ref_liftoff: float = math.inf) -> None:
        """Start a takeoff: the blend ends by trajectory time end_before (s) at the latest and
        starts by ref_liftoff + max_wait_s (ref_liftoff: s, when the reference reaches
        lift_height) even if the robot is still on the floor."""
        self.phase = FLOOR
        self.dp[:] = 0.0
        self.dv[:] = 0.0
        self._end_before = float(end_before)
        self._floor_until = float(ref_liftoff) + self.cfg.max_wait_s
        self.lifted_at = None
        self.offset_at_lift[:] = 0.0

    def cancel(self) -> None:
        """No shift from now on (the flight ended or was handed to another controller)."""
        self.phase = DONE
        self.dp[:] = 0.0
        self.dv[:] = 0.0

    def shift(self, t: float, p: np.ndarray, v: np.ndarray,
              p_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p - o, v - o') at trajectory time t (s) for estimate p, v (3,) and the reference's
        position p_ref (3,); copies, the inputs are not modified."""
        if self.phase == FLOOR:
            if float(p[2]) < self.cfg.lift_height and t < self._floor_until:
                self.dp[0:2] = p[0:2] - p_ref[0:2]
            else:
                self._start_blend(t)
        if self.phase == BLEND:
            s = (t - self._t_lift) / self._T
            if s >= 1.0:
                self.cancel()
            else:
                o0 = self.offset_at_lift
                self.dp[0:2] = o0 * (1.0 - s * s * s * (10.0 - s * (15.0 - 6.0 * s)))
                self.dv[0:2] = o0 * (-30.0 * s * s * (1.0 - s) ** 2 / self._T)
        return p - self.dp, v - self.dv

    def _start_blend(self, t: float) -> None:
        cfg = self.cfg
        self._T = max(cfg.min_blend_s, min(cfg.blend_s, self._end_before - t))
        self._t_lift = t
        self.lifted_at = t
        self.offset_at_lift[:] = self.dp[0:2]
        self.phase = BLEND
