"""Tube monitor of the Supplement ("Tube safety strategy").

The state is checked in the yaw-free coordinates x' = [p, v, theta, omega_nn] (12), with
theta = [acos R13, acos R23, acos R33] (robot_model.attitude.tilt_angles) and omega_nn the body
rates in the NN frame (flight_server.alignment), against the hyper-rectangle
x'_mpc(t) +/- dx' of the policy artifact (x'_mpc interpolated linearly in trajectory time,
clamped at the ends). When the state has stayed outside for `exit_after_s` or longer, one `exit`
event is raised for that excursion (the fallback takes over); the monitor counts excursions
(every departure from the tube) and exits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.artifacts import PolicyArtifact
from robot_model.attitude import tilt_angles
from robot_model.configio import Section

COMPONENTS = ("px", "py", "pz", "vx", "vy", "vz", "theta_x", "theta_y", "theta_z",
              "wx_nn", "wy_nn", "wz_nn")


def tube_coordinates(p: np.ndarray, v: np.ndarray, q: np.ndarray,
                     omega_nn: np.ndarray) -> np.ndarray:
    """x' = [p, v, theta, omega_nn] (..., 12), batched (the same map `rtmpc` uses)."""
    p = np.asarray(p, dtype=float)
    return np.concatenate((p, np.asarray(v, dtype=float), tilt_angles(q),
                           np.asarray(omega_nn, dtype=float)), axis=-1)


@dataclass(frozen=True)
class TubeConfig:
    """exit_after_s: s the state may stay outside the tube before an exit is raised.
    scale: factor on the artifact's half-widths dx' (1 = the tube as computed)."""

    exit_after_s: float = 0.02
    scale: float = 1.0

    @staticmethod
    def from_section(sec: Section) -> TubeConfig:
        sec.unknown_keys(["exit_after_s", "scale"])
        return TubeConfig(exit_after_s=sec.float("exit_after_s", lo=0.0, hi=10.0),
                          scale=sec.float("scale", 1.0, lo=0.0, lo_open=True, hi=100.0))


@dataclass(frozen=True)
class TubeStatus:
    """Result of one check. inside: x' within the tube now. exit: the fallback event (true on
    the one tick an excursion exceeds exit_after_s). outside_s: s spent outside so far in the
    current excursion (0 inside). violated: names of the components outside now.
    excursions / exits: counts since reset. margin: smallest (dx' - |x' - x'_mpc|) / dx'
    over the components (negative when outside)."""

    inside: bool
    exit: bool
    outside_s: float
    violated: tuple[str, ...]
    excursions: int
    exits: int
    margin: float


class TubeMonitor:
    """Stateful monitor for one trajectory (the tube of one policy artifact)."""

    def __init__(self, cfg: TubeConfig, t: np.ndarray, xp_mpc: np.ndarray,
                 dxp: np.ndarray) -> None:
        t = np.asarray(t, dtype=float)
        if t.ndim != 1 or t.size < 2 or xp_mpc.shape != (t.size, 12) or dxp.shape != (12,):
            raise ValueError("tube needs t (T,), xp_mpc (T, 12), dxp (12,)")
        self.cfg = cfg
        self._t0 = float(t[0])
        self._dt = float(t[1] - t[0])
        self._last = t.size - 1
        self._xp = np.ascontiguousarray(xp_mpc, dtype=float)
        self._half = np.asarray(dxp, dtype=float) * cfg.scale
        self._inv_half = 1.0 / self._half
        self._x = np.zeros(12)
        self._c = np.zeros(12)
        self._d = np.zeros(12)
        self.reset()

    @classmethod
    def from_artifact(cls, cfg: TubeConfig, art: PolicyArtifact) -> TubeMonitor:
        return cls(cfg, art.t, art.xp_mpc, art.dxp)

    def reset(self) -> None:
        """Forget the current excursion and the counters."""
        self._out_since: float | None = None
        self._exited = False
        self.excursions = 0
        self.exits = 0

    def centre(self, t_traj: float) -> np.ndarray:
        """x'_mpc at trajectory time t_traj (12,), linear interpolation, clamped (a buffer)."""
        s = (t_traj - self._t0) / self._dt
        c = self._c
        if s <= 0.0:
            c[:] = self._xp[0]
        elif s >= self._last:
            c[:] = self._xp[self._last]
        else:
            i = int(s)
            a = s - i
            np.subtract(self._xp[i + 1], self._xp[i], out=c)
            c *= a
            c += self._xp[i]
        return c

    def update(self, t_traj: float, p: np.ndarray, v: np.ndarray, q: np.ndarray,
               omega_nn: np.ndarray, now: float) -> TubeStatus:
        """Check the state at trajectory time t_traj (s); `now` (s) is the clock that measures
        the time spent outside (the tick time, monotonic)."""
        x = self._x
        x[0:3] = p
        x[3:6] = v
        w, qx, qy, qz = float(q[0]), float(q[1]), float(q[2]), float(q[3])
        x[6] = math.acos(min(1.0, max(-1.0, 2.0 * (qx * qz + w * qy))))
        x[7] = math.acos(min(1.0, max(-1.0, 2.0 * (qy * qz - w * qx))))
        x[8] = math.acos(min(1.0, max(-1.0, 1.0 - 2.0 * (qx * qx + qy * qy))))
        x[9:12] = omega_nn
        d = self._d
        np.subtract(x, self.centre(t_traj), out=d)
        np.abs(d, out=d)
        d *= self._inv_half
        worst = float(d.max())
        inside = worst <= 1.0
        fired = False
        if inside:
            self._out_since = None
            self._exited = False
            violated: tuple[str, ...] = ()
            outside_s = 0.0
        else:
            if self._out_since is None:
                self._out_since = now
                self.excursions += 1
            outside_s = now - self._out_since
            if not self._exited and outside_s >= self.cfg.exit_after_s:
                self._exited = True
                self.exits += 1
                fired = True
            violated = tuple(COMPONENTS[i] for i in np.flatnonzero(d > 1.0))
        return TubeStatus(inside, fired, outside_s, violated, self.excursions, self.exits,
                          1.0 - worst)
