"""External disturbances: bounded random-walk F_ext (world, N) and tau_ext (body, N m), and
wind v_air (world, m/s) as a steady flow plus Ornstein-Uhlenbeck gusts (exact discretization).
"""

from __future__ import annotations

import math

import numpy as np

from plant_emulator.scenario import DisturbanceScenario, WindScenario

_BLOCK = 2048


def _reflect(x: np.ndarray, bound: np.ndarray) -> np.ndarray:
    """Fold x back into [-bound, bound] (reflecting walls); zero where bound is zero."""
    if np.all(np.abs(x) <= bound):
        return x
    b = np.where(bound > 0.0, bound, 1.0)
    period = 4.0 * b
    y = np.mod(x + b, period)
    y = np.where(y > 2.0 * b, period - y, y) - b
    return np.where(bound > 0.0, y, 0.0)


class DisturbanceProcess:
    """State f_ext (3,), tau_ext (3,), gust (3,); `step(dt)` advances by dt (s)."""

    def __init__(self, dist: DisturbanceScenario, wind: WindScenario,
                 rng: np.random.Generator) -> None:
        self.rng = rng
        self.f_sigma = np.asarray(dist.force_sigma)
        self.f_max = np.asarray(dist.force_max)
        self.t_sigma = np.asarray(dist.torque_sigma)
        self.t_max = np.asarray(dist.torque_max)
        self.wind = wind
        az = math.radians(wind.azimuth_deg)
        el = math.radians(wind.elevation_deg)
        self.v_steady = wind.speed * np.array([math.cos(el) * math.cos(az),
                                               math.cos(el) * math.sin(az), math.sin(el)])
        self.f_ext = np.zeros(3)
        self.tau_ext = np.zeros(3)
        self.gust = wind.gust_std * rng.standard_normal(3) if wind.gust_std > 0 else np.zeros(3)
        self._active_walk = bool(np.any(self.f_sigma > 0) or np.any(self.t_sigma > 0))
        self._active_gust = wind.gust_std > 0.0
        self._block = np.empty((0, 9))
        self._i = 0
        self._dt = -1.0
        self._gust_a = 1.0
        self._gust_b = 0.0

    @property
    def v_air(self) -> np.ndarray:
        return self.v_steady + self.gust

    def _normals(self) -> np.ndarray:
        if self._i >= self._block.shape[0]:
            self._block = self.rng.standard_normal((_BLOCK, 9))
            self._i = 0
        row = self._block[self._i]
        self._i += 1
        return row

    def step(self, dt: float) -> None:
        if not (self._active_walk or self._active_gust) or dt <= 0.0:
            return
        z = self._normals()
        if self._active_walk:
            s = math.sqrt(dt)
            self.f_ext = _reflect(self.f_ext + self.f_sigma * s * z[0:3], self.f_max)
            self.tau_ext = _reflect(self.tau_ext + self.t_sigma * s * z[3:6], self.t_max)
        if self._active_gust:
            if dt != self._dt:
                self._dt = dt
                self._gust_a = math.exp(-dt / self.wind.gust_tau)
                self._gust_b = self.wind.gust_std * math.sqrt(1.0 - self._gust_a ** 2)
            self.gust = self._gust_a * self.gust + self._gust_b * z[6:9]
