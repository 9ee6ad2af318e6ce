"""External disturbances: bounded random-walk F_ext (world, N) and tau_ext (body, N m), and
wind v_air (world, m/s) as a steady flow plus Ornstein-Uhlenbeck gusts (exact discretization).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DisturbanceScenario:
    """Bounded random walks (reflected at +-max), per axis.

    force_sigma (N/sqrt(s)), force_max (N): F_ext in the world frame.
    torque_sigma (N m/sqrt(s)), torque_max (N m): tau_ext in the body frame.
    """

    force_sigma: tuple[float, float, float]
    force_max: tuple[float, float, float]
    torque_sigma: tuple[float, float, float]
    torque_max: tuple[float, float, float]


@dataclass(frozen=True)
class WindScenario:
    """Air velocity v_air (world frame) acting through the translational drag.

    speed (m/s) from azimuth_deg (direction the air moves to, from world x towards y) and
    elevation_deg; gusts: Ornstein-Uhlenbeck per axis with std gust_std (m/s) and correlation
    time gust_tau (s).
    """

    speed: float
    azimuth_deg: float
    elevation_deg: float
    gust_std: float
    gust_tau: float


_BLOCK = 2048


def _reflect(x: list[float], bound: list[float]) -> list[float]:
    """Fold x (3 floats) back into [-bound, bound] (reflecting walls); zero where bound is
    zero. Within bounds x is returned as it is; otherwise every component is refolded."""
    if abs(x[0]) <= bound[0] and abs(x[1]) <= bound[1] and abs(x[2]) <= bound[2]:
        return x
    out = []
    for v, b in zip(x, bound, strict=True):
        if b > 0.0:
            period = 4.0 * b
            y = (v + b) % period
            out.append((period - y if y > 2.0 * b else y) - b)
        else:
            out.append(0.0)
    return out


class _Vec3:
    """A 3-vector attribute stored as floats (under "_" + its name), read as an array (3,)
    and set from any sequence of 3 numbers."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.key = "_" + name

    def __get__(self, obj: object, owner: type | None = None) -> np.ndarray:
        return np.array(getattr(obj, self.key))

    def __set__(self, obj: object, value: Sequence[float] | np.ndarray) -> None:
        setattr(obj, self.key, [float(v) for v in value])


class DisturbanceProcess:
    """State f_ext (3,) N, tau_ext (3,) N m, gust (3,) m/s; `step(dt)` advances by dt (s).

    Every vector attribute reads as a fresh array and may be replaced by assignment."""

    f_sigma = _Vec3()  # N/sqrt(s)
    f_max = _Vec3()  # N
    t_sigma = _Vec3()  # N m/sqrt(s)
    t_max = _Vec3()  # N m
    v_steady = _Vec3()  # m/s, world
    f_ext = _Vec3()  # N, world
    tau_ext = _Vec3()  # N m, body
    gust = _Vec3()  # m/s, world
    _f_sigma: list[float]
    _f_max: list[float]
    _t_sigma: list[float]
    _t_max: list[float]
    _v_steady: list[float]
    _f_ext: list[float]
    _tau_ext: list[float]
    _gust: list[float]

    def __init__(self, dist: DisturbanceScenario, wind: WindScenario,
                 rng: np.random.Generator) -> None:
        self.rng = rng
        self.f_sigma = dist.force_sigma
        self.f_max = dist.force_max
        self.t_sigma = dist.torque_sigma
        self.t_max = dist.torque_max
        self.wind = wind
        az = math.radians(wind.azimuth_deg)
        el = math.radians(wind.elevation_deg)
        c = math.cos(el)
        self.v_steady = [wind.speed * (c * math.cos(az)), wind.speed * (c * math.sin(az)),
                         wind.speed * math.sin(el)]
        self.f_ext = [0.0, 0.0, 0.0]
        self.tau_ext = [0.0, 0.0, 0.0]
        self.gust = (wind.gust_std * rng.standard_normal(3) if wind.gust_std > 0
                     else [0.0, 0.0, 0.0])
        self._active_walk = (any(v > 0 for v in self._f_sigma)
                             or any(v > 0 for v in self._t_sigma))
        self._active_gust = wind.gust_std > 0.0
        self._block: list[list[float]] = []
        self._i = 0
        self._dt = -1.0
        self._gust_a = 1.0
        self._gust_b = 0.0

    @property
    def v_air(self) -> np.ndarray:
        return np.array(self.state()[2])

    def state(self) -> tuple[list[float], list[float], list[float]]:
        """(f_ext N world, tau_ext N m body, v_air m/s world) now, 3 floats each; the lists
        are not modified later (each step makes new ones)."""
        vs, g = self._v_steady, self._gust
        return self._f_ext, self._tau_ext, [vs[0] + g[0], vs[1] + g[1], vs[2] + g[2]]

    def _normals(self) -> list[float]:
        if self._i >= len(self._block):
            self._block = self.rng.standard_normal((_BLOCK, 9)).tolist()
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
            f, sg = self._f_ext, self._f_sigma
            self._f_ext = _reflect([f[0] + sg[0] * s * z[0], f[1] + sg[1] * s * z[1],
                                    f[2] + sg[2] * s * z[2]], self._f_max)
            f, sg = self._tau_ext, self._t_sigma
            self._tau_ext = _reflect([f[0] + sg[0] * s * z[3], f[1] + sg[1] * s * z[4],
                                      f[2] + sg[2] * s * z[5]], self._t_max)
        if self._active_gust:
            if dt != self._dt:
                self._dt = dt
                self._gust_a = math.exp(-dt / self.wind.gust_tau)
                self._gust_b = self.wind.gust_std * math.sqrt(1.0 - self._gust_a ** 2)
            a, b, g = self._gust_a, self._gust_b, self._gust
            self._gust = [a * g[0] + b * z[6], a * g[1] + b * z[7], a * g[2] + b * z[8]]
