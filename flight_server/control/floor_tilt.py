"""Floor tilt limit: near the floor the policy may not tip the robot over on its legs.

On its legs a robot at hover thrust is nearly weightless: friction is gone and the legs hold
almost no torque (the emulator's ground: |tau| <= N r_foot, N -> 0). A policy braking a slide
on the floor (in a wind it slides 10-18 cm before liftoff) tilts the body as it would in the
air, and the legs do not stop it: over the held-out rigs the lean before liftoff in the
160 cm/s wind reached 26-59 deg in lockstep and through the real processes, and two flights of
forty tipped past the 60 deg the robot recovers from (docs/results/findings.md).

`FloorTiltLimit` bounds the tilt while the estimated height is below `height_m`:

- the tilt theta (rad) is the angle of the body z-axis b3 from world z, taken from the mocap
  poses (on the floor the UKF's attitude is 2-15 deg off: its model has no legs); it grows
  by rotation about a = e3 x b3 / |e3 x b3|, whose body-frame form a_b = R^T a is horizontal
  in the body (a is normal to b3); the tilt rate theta' is the change between two poses;
- a torque acts `delay_s` after it is commanded (the loop's delay, actuator lag and latch).
  From the newest pose (taken at t_p) the tilt and its rate are run on to now + delay_s
  under the torques along a_b commanded since t_p - delay_s (kept for that), with the
  inertia I_a = a_bx^2 I_xx + a_by^2 I_yy: the tilt the torque commanded now starts from;
- that torque is held to the largest that keeps the tilt `lookahead_s` = T further on within
  `max_tilt_deg` (a barrier on the tilt): theta + theta' T + tau_a T^2 / (2 I_a) <= cap,
  so tau_a <= 2 I_a (cap - theta - theta' T) / T^2, a PD on the predicted tilt with damping
  ratio 1/sqrt(2);
- the torque across a_b (the heading of the lean) and the thrust are the policy's.

A torque that already lowers the tilt faster is never changed; off the floor nothing is.
Torques N m body frame, angles rad unless named _deg, times s.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

MAX_POSE_GAP_S = 0.05
"""s: poses farther apart (or older) than this give no tilt rate (no limit)."""


@dataclass(frozen=True)
class FloorTiltConfig:
    """max_tilt_deg: deg, the largest tilt allowed near the floor (0 < . < 90).
    lookahead_s: s, the horizon of the tilt's prediction (> 0).
    height_m: m, the limit acts while the estimated height is below this (> 0).
    delay_s: s, from a torque command to its effect on the body (>= 0): the tilt goes on at
    its rate that long whatever is commanded now."""

    max_tilt_deg: float = 35.0
    lookahead_s: float = 0.02
    height_m: float = 0.02
    delay_s: float = 0.01

    def __post_init__(self) -> None:
        if not (0.0 < self.max_tilt_deg < 90.0 and self.lookahead_s > 0.0
                and self.height_m > 0.0 and self.delay_s >= 0.0):
            raise ValueError(f"floor tilt: need 0 < max_tilt_deg < 90, lookahead_s > 0, "
                             f"height_m > 0, delay_s >= 0: {self}")


class FloorTiltLimit:
    """The limit of one robot of diagonal inertia (3,) kg m^2.

    `observe(t, q)` with every accepted mocap pose (t: s, the time it was taken; q (4,)
    [w, x, y, z]); `limit(now, z, u)` with every commanded wrench u = [F, tau_x, tau_y] (3,)
    at host time now (s), estimated height z (m): it changes u in place below height_m and
    returns whether it did. `engaged` counts the updates it changed.
    """

    def __init__(self, cfg: FloorTiltConfig, inertia: np.ndarray | tuple[float, ...]) -> None:
        self.cfg = cfg
        self._cap = math.radians(cfg.max_tilt_deg)
        self._ixx, self._iyy = float(inertia[0]), float(inertia[1])
        self.engaged = 0
        self._t = math.nan          # s, time of the newest pose
        self._theta = 0.0           # rad, its tilt
        self._rate = 0.0            # rad/s, tilt rate between the last two poses
        self._ab = (0.0, 0.0)       # a_b of the newest pose (body x, y)
        self._sent: deque[tuple[float, float]] = deque()   # (t, torque along a_b) commanded

    def reset(self) -> None:
        """Zero the counter (at the start of a flight)."""
        self.engaged = 0

    def observe(self, t: float, q: np.ndarray) -> None:
        """A pose taken at t (s) with attitude q (4,)."""
        w, x, y, zq = (float(v) for v in q)
        b3x, b3y = 2.0 * (x * zq + w * y), 2.0 * (y * zq - w * x)
        s = math.hypot(b3x, b3y)
        theta = math.atan2(s, 1.0 - 2.0 * (x * x + y * y))
        dt = t - self._t
        self._rate = (theta - self._theta) / dt if 0.0 < dt <= MAX_POSE_GAP_S else 0.0
        self._t, self._theta = float(t), theta
        if s < 1e-9:
            self._ab = (0.0, 0.0)
            return
        ax, ay = -b3y / s, b3x / s            # a = e3 x b3 / |.|, world, horizontal
        # a_b = R^T a (body frame; its z part is 0 since a is normal to b3)
        self._ab = ((1.0 - 2.0 * (y * y + zq * zq)) * ax + 2.0 * (x * y + w * zq) * ay,
                    2.0 * (x * y - w * zq) * ax + (1.0 - 2.0 * (x * x + zq * zq)) * ay)

    def _predicted(self, now: float, i_a: float) -> tuple[float, float]:
        """Tilt (rad) and tilt rate (rad/s) at now + delay_s, run on from the newest pose
        under the torques already commanded (sent[0] acts at the pose, the rest later)."""
        d = self.cfg.delay_s
        sent = self._sent
        theta, rate = self._theta, self._rate
        s, end = self._t, now + d
        n = len(sent)
        for k in range(n):
            t_cmd, tau = sent[k]
            start = max(s, t_cmd + d)
            if start >= end:
                break
            theta += rate * (start - s)          # coast until this torque acts
            h = min(sent[k + 1][0] + d if k + 1 < n else end, end) - start
            if h > 0.0:
                acc = tau / i_a
                theta += rate * h + 0.5 * acc * h * h
                rate += acc * h
            s = start + max(h, 0.0)
        if end > s:                              # nothing commanded acts yet: coast
            theta += rate * (end - s)
        return theta, rate

    def limit(self, now: float, z: float, u: np.ndarray) -> bool:
        """Bound u's torque at host time now (s) for estimated height z (m); True if u was
        changed. Every call is kept (the torques in the loop's delay)."""
        sent = self._sent
        if not now - self._t <= MAX_POSE_GAP_S:
            sent.clear()
            return False
        while len(sent) > 1 and sent[1][0] <= self._t - self.cfg.delay_s:
            sent.popleft()                       # acting before the newest pose: not needed
        abx, aby = self._ab
        tx, ty = float(u[1]), float(u[2])
        along = tx * abx + ty * aby
        changed = False
        if z < self.cfg.height_m and (abx != 0.0 or aby != 0.0):
            i_a = abx * abx * self._ixx + aby * aby * self._iyy
            theta, rate = self._predicted(now, i_a)
            look = self.cfg.lookahead_s
            tau_max = 2.0 * i_a * (self._cap - theta - rate * look) / (look * look)
            if along > tau_max:
                d = tau_max - along
                u[1] = tx + d * abx
                u[2] = ty + d * aby
                along = tau_max
                self.engaged += 1
                changed = True
        sent.append((now, along))
        return changed
