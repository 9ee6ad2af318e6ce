"""Unmodelled aerodynamics of the flapping modules: lift loss in descent, ground effect, and the
flapping counter-torque (body-rate damping).

Thrust factor k (multiplies every module's lift, so F and both torques):
    k = (1 - loss_dw) * g_ground
- descent through the own downwash: the robot sinks into the wake it shed. The axial descent
  speed s = -(v - v_air) . b3 (m/s, positive sinking along the thrust axis) is lagged by a
  first-order filter of time constant `downwash_tau` (the wake needs time to build), then
  loss_dw = downwash_loss * clip(s_lag / downwash_speed, 0, 1);
- ground effect (Cheeseman-Bennett, used as a stand-in for flapping wings):
  g_ground = min(ground_max_gain, 1 / (1 - (R / (4 z_w))^2)) with z_w = max(z, 0) +
  wing_height the height of the wings above the floor and R = `ground_radius`.
Flapping counter-torque, two parts:
- per-module lift sensitivity to inflow: a body rate w moves module i (at r_i) vertically at
  v_i = (w x r_i)_z; the inflow lowers the wings' effective angle of attack and the module's
  lift by df_i = -rate_lift_sensitivity * f_i * v_i (relative lift change per m/s). With the
  allocation's torque arms a_i (tau_x) and b_i (tau_y), r_i = (-b_i, a_i), v_i = a_i w_x +
  b_i w_y, so tau -= kappa [[sum a^2 f, sum a b f], [sum a b f, sum b^2 f]] w and
  F -= kappa [sum a f, sum b f] . w (held over a substep, from the filtered forces);
- the stroke of wings above the centre of mass (and yaw): -rate_damping * w (body, per axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class AeroScenario:
    """See the module docstring. downwash_loss (fraction), downwash_speed (m/s),
    downwash_tau (s), ground_radius (m, 0 = off), wing_height (m), ground_max_gain (>= 1),
    rate_damping (N m s/rad, body x, y, z), rate_lift_sensitivity (s/m, relative lift change
    per m/s of inflow)."""

    downwash_loss: float
    downwash_speed: float
    downwash_tau: float
    ground_radius: float
    wing_height: float
    ground_max_gain: float
    rate_damping: tuple[float, float, float]
    rate_lift_sensitivity: float


def ground_gain(z: float, sc: AeroScenario) -> float:
    """Thrust gain (>= 1) at CoM height z (m)."""
    if sc.ground_radius <= 0.0:
        return 1.0
    zw = max(z, 0.0) + sc.wing_height
    r = sc.ground_radius / (4.0 * zw)
    r2 = r * r
    if r2 >= 1.0:
        return sc.ground_max_gain
    return min(sc.ground_max_gain, 1.0 / (1.0 - r2))


class AeroModel:
    """Holds the lagged descent speed; `thrust_factor(x, v_air, dt)` once per substep."""

    def __init__(self, sc: AeroScenario) -> None:
        self.sc = sc
        self.s_lag = 0.0
        self.loss = 0.0
        self.gain = 1.0
        self.factor = 1.0
        self._dt = -1.0
        self._a = 0.0
        self.active = sc.downwash_loss > 0.0 or sc.ground_radius > 0.0

    def thrust_factor(self, x: list[float], v_air: list[float], dt: float) -> float:
        """Thrust factor for the substep of length dt (s) starting in state x (13)."""
        if not self.active:
            return 1.0
        sc = self.sc
        if sc.downwash_loss > 0.0:
            qw, qx, qy, qz = x[6], x[7], x[8], x[9]
            b3x = 2.0 * (qx * qz + qw * qy)
            b3y = 2.0 * (qy * qz - qw * qx)
            b3z = 1.0 - 2.0 * (qx * qx + qy * qy)
            s = -((x[3] - v_air[0]) * b3x + (x[4] - v_air[1]) * b3y + (x[5] - v_air[2]) * b3z)
            if dt != self._dt:
                self._dt = dt
                self._a = 1.0 - math.exp(-dt / sc.downwash_tau) if sc.downwash_tau > 0 else 1.0
            self.s_lag += self._a * (s - self.s_lag)
            self.loss = sc.downwash_loss * min(1.0, max(0.0, self.s_lag / sc.downwash_speed))
        self.gain = ground_gain(x[2], sc)
        self.factor = (1.0 - self.loss) * self.gain
        return self.factor
