"""Flapping-cycle vibration: the within-cycle force ripple the time-averaged model leaves out.

Each module's lift peaks twice per wingbeat (stroke reversals): a ripple of relative amplitude
`lift_2f` at 2 f along body z. The two wings of a module cancel each other's stroke-direction
inertial and drag forces only up to their mismatch: a residual of relative amplitude
`lateral_1f` (per newton of mean lift) at f, along a fixed random horizontal body direction per
module, acting at the module (arm r_i, `wing_height` above the centre of mass), so it also
makes a torque. The phase follows the drive waveform on the DAC clock.

At 330-660 Hz the body is a pure inertia (drag time 0.4 s, gravity coupling negligible), so
its response to a zero-mean sinusoidal force A cos(wt + phi) is the periodic solution
dp = -A / (m w^2) cos(wt + phi), dv = A / (m w) sin(wt + phi) (and likewise J^-1 tau for the
attitude). The vibration is therefore superposed on the integrated mean motion (exactly, to
first order, and free of aliasing on the 1 ms grid): positions, velocities, attitude and body
rates seen by the Vicon capture and the truth log include it; the mean motion does not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RippleScenario:
    """lift_2f, lateral_1f: relative amplitudes (per newton of mean module lift);
    wing_height (m): height of the wings' force centre above the centre of mass."""

    lift_2f: float
    lateral_1f: float
    wing_height: float


Vec3 = tuple[float, float, float]


class RippleModel:
    """Vibration offsets of the body for given module forces and flapping phase."""

    def __init__(self, sc: RippleScenario, mass: float, inertia: tuple[float, float, float],
                 arm_x: float, arm_y: float, freq: float, rng: np.random.Generator) -> None:
        self.sc = sc
        self.m = mass
        self.inertia = np.asarray(inertia, dtype=float)
        self.w = 2.0 * math.pi * freq
        self.active = sc.lift_2f > 0.0 or sc.lateral_1f > 0.0
        ang = rng.uniform(0.0, 2.0 * math.pi, 4)
        self.dirs = np.stack([np.cos(ang), np.sin(ang), np.zeros(4)], axis=1)  # (4, 3) body
        # module positions (Supplement's standard allocation signs), wings above the CoM
        sx = np.array([-1.0, 1.0, 1.0, -1.0]) * arm_x
        sy = np.array([-1.0, -1.0, 1.0, 1.0]) * arm_y
        self.r = np.stack([sx, sy, np.full(4, sc.wing_height)], axis=1)
        # per newton of module lift: lateral force and torque amplitudes (body frame)
        self.lat_force = sc.lateral_1f * self.dirs  # (4, 3)
        self.lat_torque = sc.lateral_1f * np.cross(self.r, self.dirs)  # (4, 3)
        self._lf = self.lat_force.tolist()  # (4, 3): per module, per axis
        self._lt = self.lat_torque.tolist()
        self._j = (float(inertia[0]), float(inertia[1]), float(inertia[2]))

    def offsets(self, phase: float, forces: list[float] | np.ndarray
                ) -> tuple[Vec3, Vec3, Vec3, Vec3]:
        """Body-frame offsets (dp m, dv m/s, dtheta rad, domega rad/s), 3 floats each, at
        flapping phase `phase` (rad, 2 pi f t on the DAC clock) for module lifts `forces`
        (4,) N."""
        w = self.w
        f0, f1, f2, f3 = forces
        f0, f1 = (0.0 if f0 < 0.0 else f0), (0.0 if f1 < 0.0 else f1)
        f2, f3 = (0.0 if f2 < 0.0 else f2), (0.0 if f3 < 0.0 else f3)
        c1, s1 = math.cos(phase), math.sin(phase)
        c2, s2 = math.cos(2.0 * phase), math.sin(2.0 * phase)
        m = self.m
        a2 = self.sc.lift_2f * (f0 + f1 + f2 + f3) / m  # m/s^2 at 2f along body z
        # m/s^2 and rad/s^2 at f: f @ lat_force / m and f @ lat_torque / J, summed in pairs
        (l0x, l0y, l0z), (l1x, l1y, l1z), (l2x, l2y, l2z), (l3x, l3y, l3z) = self._lf
        ax = (f0 * l0x + f1 * l1x + (f2 * l2x + f3 * l3x)) / m
        ay = (f0 * l0y + f1 * l1y + (f2 * l2y + f3 * l3y)) / m
        az = (f0 * l0z + f1 * l1z + (f2 * l2z + f3 * l3z)) / m
        (l0x, l0y, l0z), (l1x, l1y, l1z), (l2x, l2y, l2z), (l3x, l3y, l3z) = self._lt
        jx, jy, jz = self._j
        bx = (f0 * l0x + f1 * l1x + (f2 * l2x + f3 * l3x)) / jx
        by = (f0 * l0y + f1 * l1y + (f2 * l2y + f3 * l3y)) / jy
        bz = (f0 * l0z + f1 * l1z + (f2 * l2z + f3 * l3z)) / jz
        kc = c1 / (w * w)
        ks = s1 / w
        dp = (-ax * kc, -ay * kc, -az * kc - a2 * c2 / (4.0 * w * w))
        dv = (ax * ks, ay * ks, az * ks + a2 * s2 / (2.0 * w))
        return dp, dv, (-bx * kc, -by * kc, -bz * kc), (bx * ks, by * ks, bz * ks)
