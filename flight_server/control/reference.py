"""Reference tracks for the model-based controller: sampled artifacts and simple profiles.

A `ReferenceTrack` wraps a protocol.artifacts.ReferenceArtifact (t (T,) s on a uniform grid,
x (T, 13), u (T, 3), segments) and samples it at any time: linear interpolation of p, v,
omega, u and the reference acceleration, normalised linear interpolation (nlerp, shortest
arc) of the quaternion, clamped to the first / last sample outside [0, duration].

`hover_reference`, `takeoff_reference` and `landing_reference` build the references of the
model-based modes: upright, zero body rates, vertical profiles that are smooth to the third
derivative (septic smoothstep: zero velocity, acceleration and jerk at the ends), inputs from
the model (F = m (a_z + g) + c_tra v_z, zero torques).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol import ReferenceArtifact, Section
from robot_model import RobotParams
from robot_model.dynamics import dynamics


@dataclass(frozen=True)
class ReferenceConfig:
    """Profiles of the model-based modes. dt: s, sample step of generated references.
    takeoff_height: m above the start point. climb_speed: m/s, peak vertical speed of the
    takeoff. takeoff_min_s: s, shortest takeoff. descent_speed: m/s, constant landing descent.
    landing_ramp_s: s, smooth acceleration to the descent speed. touchdown_sink: m, how far
    below the ground the landing reference continues (so touchdown happens at descent speed)."""

    dt: float = 0.01
    takeoff_height: float = 0.10
    climb_speed: float = 0.15
    takeoff_min_s: float = 1.0
    descent_speed: float = 0.05
    landing_ramp_s: float = 0.5
    touchdown_sink: float = 0.02

    @staticmethod
    def from_section(sec: Section) -> ReferenceConfig:
        sec.unknown_keys(["dt", "takeoff_height", "climb_speed", "takeoff_min_s",
                          "descent_speed", "landing_ramp_s", "touchdown_sink"])
        return ReferenceConfig(
            dt=sec.float("dt", lo=1e-4, hi=0.1),
            takeoff_height=sec.float("takeoff_height", lo=0.0, lo_open=True, hi=2.0),
            climb_speed=sec.float("climb_speed", lo=0.0, lo_open=True, hi=2.0),
            takeoff_min_s=sec.float("takeoff_min_s", lo=0.0, hi=60.0),
            descent_speed=sec.float("descent_speed", lo=0.0, lo_open=True, hi=1.0),
            landing_ramp_s=sec.float("landing_ramp_s", lo=0.0, lo_open=True, hi=10.0),
            touchdown_sink=sec.float("touchdown_sink", lo=0.0, hi=0.5),
        )


class ReferenceTrack:
    """Sampling of one reference. a_ref (T, 3), m/s^2, is the model's acceleration at each
    sample when `robot` is given, else the finite-difference derivative of v."""

    def __init__(self, artifact: ReferenceArtifact, robot: RobotParams | None = None) -> None:
        self.artifact = artifact
        self.name = artifact.name
        self._t = np.asarray(artifact.t, dtype=float)
        self._dt = float(artifact.dt)
        self._last = self._t.size - 1
        self._x = np.ascontiguousarray(artifact.x, dtype=float)
        self._u = np.ascontiguousarray(artifact.u, dtype=float)
        if robot is not None:
            self._a = dynamics(self._x, self._u, robot)[:, 3:6].copy()
        else:
            self._a = np.gradient(self._x[:, 3:6], self._dt, axis=0)
        # [x, u, a] per sample (T, 19): one interpolation per call
        self._xua = np.ascontiguousarray(np.concatenate((self._x, self._u, self._a), axis=1))
        self.segments = artifact.segments

    @property
    def duration(self) -> float:
        return float(self._t[-1])

    def liftoff_time(self, height: float) -> float:
        """First sample time (s) at which the reference's height reaches `height` (m); 0 if
        it starts there, inf if it never does."""
        up = np.flatnonzero(self._x[:, 2] >= height)
        return float(self._t[up[0]]) if up.size else math.inf

    @property
    def x_end(self) -> np.ndarray:
        """The last reference state (13,) (a copy)."""
        return self._x[self._last].copy()

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x_ref (13,), u_ref (3,), a_ref (3,)) at time t (s), clamped to the ends."""
        s = float(t) / self._dt
        if s <= 0.0:
            r = self._xua[0].copy()
            return r[0:13], r[13:16], r[16:19]
        i = int(s)
        if i >= self._last:
            r = self._xua[self._last].copy()
            return r[0:13], r[13:16], r[16:19]
        a = s - i
        r0, r1 = self._xua[i], self._xua[i + 1]
        r = r1 - r0
        r *= a
        r += r0
        x = r[0:13]
        w0, x0, y0, z0 = r0[6:10].tolist()
        w1, x1, y1, z1 = r1[6:10].tolist()
        if w0 * w1 + x0 * x1 + y0 * y1 + z0 * z1 < 0.0:   # shortest arc: nlerp towards -q1
            qw, qx, qy, qz = (w0 - a * (w1 + w0), x0 - a * (x1 + x0), y0 - a * (y1 + y0),
                              z0 - a * (z1 + z0))
        else:
            qw, qx, qy, qz = x[6:10].tolist()
        k = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        x[6:10] = (qw * k, qx * k, qy * k, qz * k)
        return x, r[13:16], r[16:19]

    def segment_at(self, t: float) -> int | None:
        """Index of the maneuver segment containing t, or None."""
        for k, (a, b) in enumerate(self.segments):
            if a <= t <= b:
                return k
        return None

    def in_segment(self, t: float) -> bool:
        return self.segment_at(t) is not None


def _septic(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Septic smoothstep on tau in [0, 1]: (integral, s, s', s'')."""
    t = np.clip(tau, 0.0, 1.0)
    s_int = 7 * t**5 - 14 * t**6 + 10 * t**7 - 2.5 * t**8
    s = 35 * t**4 - 84 * t**5 + 70 * t**6 - 20 * t**7
    ds = 140 * t**3 - 420 * t**4 + 420 * t**5 - 140 * t**6
    dds = 420 * t**2 - 1680 * t**3 + 2100 * t**4 - 840 * t**5
    return s_int, s, ds, dds


def _vertical(name: str, p0: np.ndarray, t: np.ndarray, z: np.ndarray, vz: np.ndarray,
              az: np.ndarray, robot: RobotParams, dt: float) -> ReferenceArtifact:
    n = t.size
    x = np.zeros((n, 13))
    x[:, 0:2] = p0[:2]
    x[:, 2] = z
    x[:, 5] = vz
    x[:, 6] = 1.0
    u = np.zeros((n, 3))
    u[:, 0] = robot.mass * (az + robot.gravity) + robot.drag_translational * vz
    return ReferenceArtifact(name=name, dt=dt, t=t, x=x, u=u,
                             segments=((0.0, float(t[-1])),), plane="xyz",
                             provenance={"generator": "flight_server.reference"})


def _grid(duration: float, dt: float) -> np.ndarray:
    n = max(2, int(np.ceil(duration / dt - 1e-9)) + 1)
    return np.arange(n) * dt


def hover_reference(p: np.ndarray, duration: float, robot: RobotParams,
                    dt: float = 0.01) -> ReferenceArtifact:
    """Hold position p (3,) m upright for duration s: u = [m g, 0, 0]."""
    p = np.asarray(p, dtype=float)
    t = _grid(max(duration, dt), dt)
    zeros = np.zeros(t.size)
    return _vertical("hover", p, t, np.full(t.size, p[2]), zeros, zeros, robot, dt)


def takeoff_reference(p0: np.ndarray, robot: RobotParams,
                      cfg: ReferenceConfig = ReferenceConfig()) -> ReferenceArtifact:
    """Rise smoothly from p0 (3,) by cfg.takeoff_height, peak speed at most cfg.climb_speed."""
    p0 = np.asarray(p0, dtype=float)
    h = cfg.takeoff_height
    T = max(cfg.takeoff_min_s, 2.1875 * h / cfg.climb_speed)  # peak of s is 35/16
    t = _grid(T, cfg.dt)
    T = float(t[-1])
    _, s, ds, dds = _septic(t / T)
    z = p0[2] + h * s
    vz = h * ds / T
    az = h * dds / T**2
    return _vertical("takeoff", p0, t, z, vz, az, robot, cfg.dt)


def landing_reference(p_start: np.ndarray, ground_z: float, robot: RobotParams,
                      cfg: ReferenceConfig = ReferenceConfig()) -> ReferenceArtifact:
    """Descend from p_start (3,) at cfg.descent_speed (reached smoothly over
    cfg.landing_ramp_s) until cfg.touchdown_sink below ground_z (m); x, y held."""
    p0 = np.asarray(p_start, dtype=float)
    vd = cfg.descent_speed
    z_end = ground_z - cfg.touchdown_sink
    drop = max(p0[2] - z_end, 1e-6)
    tr = min(cfg.landing_ramp_s, 2.0 * drop / vd)  # the ramp alone covers vd tr / 2
    T = tr + (drop - 0.5 * vd * tr) / vd
    t = _grid(T, cfg.dt)
    s_int, s, ds, _ = _septic(t / tr)
    ramp = t < tr
    z = np.where(ramp, p0[2] - vd * tr * s_int, p0[2] - 0.5 * vd * tr - vd * (t - tr))
    vz = np.where(ramp, -vd * s, -vd)
    az = np.where(ramp, -vd * ds / tr, 0.0)
    return _vertical("landing", p0, t, z, vz, az, robot, cfg.dt)
