"""The external-force estimate put to use by a policy: a steady push as a tilted gravity.

A policy is trained on a plant whose only steady force is gravity. A steady horizontal force
F_h (world, N; a wind's drag, a tether's pull) adds to it: the robot hovers with its thrust
along n = (-F_h, m g) / |(-F_h, m g)|, at a thrust |(F_h, m g)|. Shown the attitude relative
to the rotation R_w that takes e3 to n (q' = q_w* ⊗ q) and with its thrust scaled by
s = |(F_h, m g)| / (m g), the policy flies as on its own plant:

    a = R(q) e3 s F_nn / m - g e3 + F_h / m = s R_w (R(q') e3 F_nn / m - g e3),

the acceleration it expects from its nominal plant, turned by R_w and scaled by s. At the
trim this is exact; around it the position feedback acts along a direction turned by the
tilt angle atan(|F_h| / (m g)) (23 deg for the paper's 160 cm/s wind) with gain s. Body rates
and torques are unchanged (a constant world rotation does not enter the rotational dynamics).
The tube monitor is shown the same attitude: it bounds the states the policy was trained on.
The tilt is capped at max_tilt (the horizontal force beyond it is not compensated).

The vertical part F_z of the estimate is, along the thrust, mostly a thrust-mapping error:
the robot heavier or lighter than the model, its modules' lift off their calibration, lift
lost in descent. Scaling every thrust command by it changes the loop gain of the maneuvers
(lockstep figure-8, seeds 0, 2, 3: 1.53, 3.27 with a tube exit, 2.50 cm with it; 1.35, 1.60,
1.47 cm without it, as without any compensation). With `vertical` the thrust is offset
instead, F = s F_nn - F_z R33 (R33 the world z of the body z-axis): the push is cancelled
along the thrust where the robot is upright, the loop gain is kept, and a robot upside down in
a flip gets the offset's sign turned with its thrust.
"""

from __future__ import annotations

import math

import numpy as np


class ForceCompensation:
    """Perceived attitude and thrust scale for an external force; preallocated, ~us a call.

    mass (kg), gravity (m/s^2), max_tilt (rad, in (0, pi/2)). `update(f_ext)` with the
    force (3,) N world (its horizontal part is used); then `perceive(q)` returns q' (4,)
    [w, x, y, z] (a live buffer) and `scale` is s. With no horizontal force q' = q, s = 1.
    `thrust(f_nn, q)` is the thrust (N) to command for the policy's f_nn: s f_nn, less the
    vertical force along the thrust when `vertical`.
    """

    def __init__(self, mass: float, gravity: float, max_tilt: float,
                 vertical: bool = False) -> None:
        if not 0.0 < max_tilt < 0.5 * math.pi:
            raise ValueError(f"max_tilt must be in (0, pi/2) rad, got {max_tilt!r}")
        self.mg = float(mass) * float(gravity)
        self.max_tan = math.tan(max_tilt)
        self.vertical = bool(vertical)
        self.scale = 1.0
        self.fz = 0.0                         # N, the vertical force of the last update
        self.tilt = 0.0                       # rad, of the last update
        self._qw = (1.0, 0.0, 0.0)            # q_w = [w, x, y, 0]
        self._out = np.zeros(4)

    def update(self, f_ext: np.ndarray) -> None:
        """Set the force (3,) N world the robot must cancel (its vertical part only with
        `vertical`, in `thrust`)."""
        fx, fy, fz = f_ext.tolist()
        self.fz = fz
        nx, ny, nz = -fx, -fy, self.mg       # the thrust vector that cancels gravity and F_h
        h = math.sqrt(nx * nx + ny * ny)
        if h > self.max_tan * nz:
            r = self.max_tan * nz / h
            nx, ny = nx * r, ny * r
            h *= r
        norm = math.sqrt(h * h + nz * nz)
        self.scale = norm / self.mg
        self.tilt = math.atan2(h, nz)
        # rotation taking e3 to n/|n|: the half-way quaternion [1 + cos, e3 x n/|n|]
        cx, cy, cz = nx / norm, ny / norm, nz / norm
        w, x, y = 1.0 + cz, -cy, cx
        k = 1.0 / math.sqrt(w * w + x * x + y * y)
        self._qw = (w * k, x * k, y * k)

    def thrust(self, f_nn: float, q: np.ndarray) -> float:
        """Thrust (N) for the policy's f_nn (N) at body attitude q (4,): s f_nn, and with
        `vertical` less F_z R33 (R33 = 1 - 2 (x^2 + y^2), the body z-axis's world z)."""
        f = self.scale * f_nn
        if self.vertical:
            _, x, y, _ = q.tolist()
            f -= self.fz * (1.0 - 2.0 * (x * x + y * y))
        return f

    def perceive(self, q: np.ndarray) -> np.ndarray:
        """q' = q_w* ⊗ q (4,) for the body attitude q (4,) [w, x, y, z], body-to-world."""
        a0, a1, a2 = self._qw                 # conj(q_w) = [a0, -a1, -a2, 0]
        b0, b1, b2, b3 = q.tolist()
        o = self._out
        o[0] = a0 * b0 + a1 * b1 + a2 * b2
        o[1] = a0 * b1 - a1 * b0 - a2 * b3
        o[2] = a0 * b2 + a1 * b3 - a2 * b0
        o[3] = a0 * b3 - a1 * b2 + a2 * b1
        return o
