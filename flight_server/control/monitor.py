"""Tube monitor of the Supplement ("Tube safety strategy").

The state is checked in the yaw-free coordinates x' = [p, v, theta, omega_nn] (12), with
theta = [acos R13, acos R23, acos R33] (robot_model.attitude.tilt_angles) and omega_nn the body
rates in the NN frame (flight_server.alignment), against the hyper-rectangle
x'_mpc(t) +/- dx' of the policy artifact (x'_mpc interpolated linearly in trajectory time,
clamped at the ends). When the state has stayed outside for `exit_after_s` or longer, one `exit`
event is raised for that excursion (the fallback takes over); the monitor counts excursions
(every departure from the tube) and exits. An excursion that has stayed within
`shallow_depth` half-widths is given `shallow_exit_after_s` instead (`TubeConfig.exit_due`):
a shallow excursion is one the policy comes back from, a deep one is handed over as soon.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from protocol import ConfigError, PolicyArtifact, Section
from robot_model import tilt_angles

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
    scale: factor on the artifact's half-widths dx' (1 = the tube as computed).
    ignore: names of x' components (COMPONENTS) left out of the check.
    min_height: m; while the tube centre's height is below this (the reference rests on or
    leaves / reaches the floor) the state counts as inside (0: always checked).
    wait_liftoff: after that, until the robot itself first rises to min_height, only the
    height and vertical speed are checked (the floor holds a robot on its legs: it may
    slide, in a wind, or rest tilted; a robot that does not take off still leaves the tube
    in height).
    shallow_depth: half-widths; an excursion whose largest normalised distance has stayed
    at or below it is shallow (1: none is).
    shallow_exit_after_s: s a shallow excursion may last before an exit is raised (at most
    exit_after_s: the one rule for every excursion)."""

    exit_after_s: float = 0.05
    scale: float = 1.0
    ignore: tuple[str, ...] = ()
    min_height: float = 0.0
    wait_liftoff: bool = False
    shallow_depth: float = 1.0
    shallow_exit_after_s: float = 0.0

    def __post_init__(self) -> None:
        bad = [n for n in self.ignore if n not in COMPONENTS]
        if bad:
            raise ValueError(f"tube ignore: unknown components {bad}; known: {COMPONENTS}")
        if not self.shallow_depth >= 1.0:
            raise ValueError(f"tube shallow_depth: at least 1 half-width, got "
                             f"{self.shallow_depth}")

    def exit_due(self, outside_s: float, depth: float) -> bool:
        """Whether an excursion outside for `outside_s` s, whose largest normalised distance
        so far is `depth` half-widths, is handed over now."""
        if not depth <= self.shallow_depth or self.shallow_exit_after_s <= self.exit_after_s:
            return outside_s >= self.exit_after_s
        return outside_s >= self.shallow_exit_after_s

    @staticmethod
    def from_section(sec: Section) -> TubeConfig:
        sec.unknown_keys(["exit_after_s", "scale", "ignore", "min_height_m", "wait_liftoff",
                          "shallow_depth", "shallow_exit_after_s"])
        ignore = sec.table.get("ignore", [])
        if not isinstance(ignore, list) or not all(n in COMPONENTS for n in ignore):
            raise ConfigError(f"{sec.where}.ignore: a list of names from {list(COMPONENTS)}, "
                              f"got {ignore!r}")
        return TubeConfig(exit_after_s=sec.float("exit_after_s", lo=0.0, hi=10.0),
                          scale=sec.float("scale", 1.0, lo=0.0, lo_open=True, hi=100.0),
                          ignore=tuple(ignore),
                          min_height=sec.float("min_height_m", 0.0, lo=0.0, hi=10.0),
                          wait_liftoff=sec.bool("wait_liftoff", False),
                          shallow_depth=sec.float("shallow_depth", 1.0, lo=1.0, hi=100.0),
                          shallow_exit_after_s=sec.float("shallow_exit_after_s", 0.0, lo=0.0,
                                                         hi=10.0))


@dataclass(frozen=True)
class TubeStatus:
    """Result of one check. inside: x' within the tube now. exit: the fallback event (true on
    the one tick an excursion becomes due, TubeConfig.exit_due). outside_s: s spent outside
    so far in the current excursion (0 inside). violated: names of the components outside now.
    excursions / exits: counts since reset. margin: smallest (dx' - |x' - x'_mpc|) / dx'
    over the components (negative when outside)."""

    inside: bool
    exit: bool
    outside_s: float
    violated: tuple[str, ...]
    excursions: int
    exits: int
    margin: float


class Excursion:
    """The current excursion's timing and depth, and the one exit it may raise
    (`TubeConfig.exit_due`): the rule shared by `TubeMonitor` and `exit_ticks`."""

    __slots__ = ("cfg", "depth", "exited", "since")

    def __init__(self, cfg: TubeConfig) -> None:
        self.cfg = cfg
        self.since: float | None = None   # s (the monitor's clock) of the first tick outside
        self.depth = 0.0                  # largest normalised distance so far
        self.exited = False

    def inside(self) -> None:
        """The state is back inside: the excursion ends."""
        self.since = None
        self.exited = False

    def outside(self, worst: float, now: float) -> tuple[float, bool, bool]:
        """The state is outside at `worst` half-widths at `now` (s): (s outside so far,
        whether this tick starts an excursion, whether it raises the exit)."""
        since = self.since
        new = since is None
        if since is None:
            since = self.since = now
            self.depth = 0.0
        outside_s = now - since
        if not worst <= self.depth:    # a NaN state counts as deep
            self.depth = worst
        fired = not self.exited and self.cfg.exit_due(outside_s, self.depth)
        if fired:
            self.exited = True
        return outside_s, new, fired


def exit_ticks(worst: Sequence[float] | np.ndarray, tick: float,
               cfg: TubeConfig) -> list[int]:
    """Indices of the ticks at which the monitor raises an exit, replayed from the largest
    normalised distance `worst` (N,) of consecutive checks `tick` s apart (offline studies
    of the rule on recorded flights; the same `Excursion` as `TubeMonitor`)."""
    exc = Excursion(cfg)
    out: list[int] = []
    for i, w in enumerate(np.asarray(worst, dtype=float).tolist()):
        if w <= 1.0:
            exc.inside()
        elif exc.outside(w, i * tick)[2]:
            out.append(i)
    return out


def _floats(a: np.ndarray | Sequence[float]) -> list[float]:
    return a.tolist() if isinstance(a, np.ndarray) else [float(v) for v in a]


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
        for name in cfg.ignore:  # an ignored component never counts as outside
            self._inv_half[COMPONENTS.index(name)] = 0.0
        # the same table as Python floats for the per-tick check
        self._xp_rows = self._xp.tolist()
        self._inv_half_l = self._inv_half.tolist()
        self._x = np.zeros(12)
        self._c = np.zeros(12)
        self._d = np.zeros(12)
        self.reset()

    @classmethod
    def from_artifact(cls, cfg: TubeConfig, art: PolicyArtifact) -> TubeMonitor:
        return cls(cfg, art.t, art.xp_mpc, art.dxp)

    def reset(self) -> None:
        """Forget the current excursion and the counters."""
        self._exc = Excursion(self.cfg)
        self._lifted = False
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
        w, qx, qy, qz = _floats(q)
        x = _floats(p) + _floats(v)
        x += (math.acos(min(1.0, max(-1.0, 2.0 * (qx * qz + w * qy)))),
              math.acos(min(1.0, max(-1.0, 2.0 * (qy * qz - w * qx)))),
              math.acos(min(1.0, max(-1.0, 1.0 - 2.0 * (qx * qx + qy * qy)))))
        x += _floats(omega_nn)
        # |x' - x'_mpc(t)| / dx', the centre interpolated as `centre` does
        s = (t_traj - self._t0) / self._dt
        ih = self._inv_half_l
        if s <= 0.0 or s >= self._last:
            c = self._xp_rows[0 if s <= 0.0 else self._last]
        else:
            i = int(s)
            a = s - i
            r0, r1 = self._xp_rows[i], self._xp_rows[i + 1]
            c = [(c1 - c0) * a + c0 for c0, c1 in zip(r0, r1, strict=True)]
        h_min = self.cfg.min_height
        if c[2] < h_min:  # on the ground in the reference: not checked
            d = [0.0] * 12
        else:
            d = [abs(xk - ck) * hk for xk, ck, hk in zip(x, c, ih, strict=True)]
            if not self._lifted:
                if h_min <= 0.0 or not self.cfg.wait_liftoff or x[2] >= h_min:
                    self._lifted = True
                else:   # not yet off the floor: only the height and climb are checked
                    d = [0.0, 0.0, d[2], 0.0, 0.0, d[5]] + [0.0] * 6
        worst = max(d)
        if math.isnan(sum(d)):   # as NumPy's max: a NaN anywhere makes the state outside
            worst = math.nan
        return self._status(worst, d, now)

    def _status(self, worst: float, d: Sequence[float] | np.ndarray, now: float) -> TubeStatus:
        """The status for the largest normalised distance `worst` and the per-component
        distances d (12,), timing the time spent outside with `now` (s)."""
        inside = worst <= 1.0
        fired = False
        if inside:
            self._exc.inside()
            violated: tuple[str, ...] = ()
            outside_s = 0.0
        else:
            outside_s, new, fired = self._exc.outside(worst, now)
            self.excursions += new
            self.exits += fired
            violated = tuple(name for name, dk in zip(COMPONENTS, d, strict=True) if dk > 1.0)
        st = object.__new__(TubeStatus)   # frozen dataclass, without per-field setattr
        st.__dict__.update(inside=inside, exit=fired, outside_s=outside_s, violated=violated,
                           excursions=self.excursions, exits=self.exits, margin=1.0 - worst)
        return st
