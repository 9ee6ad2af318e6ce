"""The robot's thrust gain learnt in flight: produced over commanded thrust, a slow estimate.

A policy is trained on a plant whose modules make exactly the thrust it asks for. A real
robot makes eta times it: its mass, its modules' lift per volt and its amplifiers are a few
percent off the model, together a gain on the collective thrust (training rigs of the
nominal family: eta 0.91-1.04, bench/thrust_gain_ablation.py). The NMPC expert, and the
network that imitates it, has no integral action, so under eta < 1 it sags below the
reference, most where the thrust peaks (figure 8: 0.85 cm mean sag, 1.7 cm at the peaks, on
a rig whose eta is ~0.96, where the baseline's integral holds 0.24 cm).

The UKF's external force (world, N) already holds the thrust it was not told of, (eta - 1) F
b3 with F the thrust the UKF was told acts (N) and b3 the body z-axis, beside a wind's drag,
which is horizontal. Its vertical part is the thrust's alone, f_z = (eta - 1) F b3_z
(projected on b3 instead, a steady wind's drag on the robot tilted against it would read as
a thrust deficit of sin^2 of the tilt). Both sides are low-passed with time constant tau
(s), so the maneuver's transients (the force estimate's own 0.17 s lag behind a thrust step)
average out, and

    eta = 1 + lp(f_z / b3_z) / lp(F),    clipped to [1 - limit, 1 + limit].

The policy's thrust command is divided by eta. The force it explains, (eta - 1) F b3, is
taken out of the force the compensation sees (`residual`): the UKF keeps holding it (it is
told the divided command), and its horizontal part, in a tilted robot, is no push to cancel
once the thrust is corrected (kept in, dividing alone takes the figure 8's lateral error on
training rigs from 0.97 to 1.10 cm while its altitude error falls). The estimate is open
loop (its inputs are the UKF's, which sees the divided command as applied), so it does not
fight the policy's own altitude feedback. It is frozen where f_z / b3_z is not a thrust
error: at a thrust below min_thrust of the weight (the spin-up, the inverted phase of a
flip), with b3 tilted more than acos(min_upright) from the vertical, below min_height (m)
where the floor may carry the robot (a library trajectory starts its tracking on the ground
and spins up there), and with an unhealthy estimate (the caller updates it in flight only).
"""

from __future__ import annotations

import math

import numpy as np


class ThrustGain:
    """Slow estimate of eta (dimensionless), updated once per tick (dt).

    tau (s, > 0): the low-pass time constant; dt (s, > 0): the update period; weight (N):
    m g of the model; min_thrust (fraction of the weight) and min_upright (b3's world z) gate
    the updates, as does min_height (m, the estimated height); limit (fraction) bounds
    |eta - 1|. `update(f_ext, q, f_applied, height)` with the UKF's force (3,) N world,
    attitude q (4,) [w, x, y, z], the thrust (N) it was told acts and the height (m); `eta`
    is the estimate (1.0 until a gated update). `residual(f_ext, q, f_applied)`: the force
    (3,) N world less the part eta explains.
    """

    def __init__(self, tau: float, dt: float, weight: float, *, min_thrust: float = 0.5,
                 min_upright: float = 0.5, min_height: float = 0.03,
                 limit: float = 0.2) -> None:
        for name, v in (("tau", tau), ("dt", dt), ("weight", weight)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be > 0, got {v!r}")
        if not 0.0 < limit < 1.0:
            raise ValueError(f"limit must be in (0, 1), got {limit!r}")
        self.alpha = 1.0 - math.exp(-dt / tau)
        self.weight = float(weight)
        self.min_thrust = float(min_thrust) * self.weight
        self.min_upright = float(min_upright)
        self.min_height = float(min_height)
        self.limit = float(limit)
        self._resid = np.zeros(3)
        self.reset()

    def reset(self) -> None:
        """Forget what was learnt (eta = 1)."""
        self._num = 0.0                   # N, lp(f_z / b3_z)
        self._den = self.weight           # N, lp(F)
        self.eta = 1.0
        self.updates = 0

    def update(self, f_ext: np.ndarray, q: np.ndarray, f_applied: float,
               height: float) -> None:
        """One gated low-pass step (see the module docstring)."""
        if not (math.isfinite(f_applied) and f_applied >= self.min_thrust
                and height >= self.min_height):
            return
        _, x, y, _ = q.tolist()
        b3z = 1.0 - 2.0 * (x * x + y * y)
        if not b3z >= self.min_upright:
            return
        along = float(f_ext[2]) / b3z     # N, the thrust error along b3
        if not math.isfinite(along):
            return
        a = self.alpha
        self._num += a * (along - self._num)
        self._den += a * (f_applied - self._den)
        eta = 1.0 + self._num / self._den
        self.eta = min(max(eta, 1.0 - self.limit), 1.0 + self.limit)
        self.updates += 1

    def residual(self, f_ext: np.ndarray, q: np.ndarray, f_applied: float) -> np.ndarray:
        """f_ext - (eta - 1) f_applied b3 (3,) N world, a live buffer: the force the thrust
        gain does not explain, for f_ext (3,) N world, attitude q (4,) and the thrust f_applied
        (N) the UKF was told acts."""
        w, x, y, z = q.tolist()
        k = (self.eta - 1.0) * f_applied
        r = self._resid
        r[0] = f_ext[0] - k * 2.0 * (x * z + w * y)
        r[1] = f_ext[1] - k * 2.0 * (y * z - w * x)
        r[2] = f_ext[2] - k * (1.0 - 2.0 * (x * x + y * y))
        return r
