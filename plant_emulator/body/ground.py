"""The floor and the arena: contact, friction, settling and the crash judge.

z = 0 is the floor, a unilateral constraint. In contact the robot is held (p_z = 0, v_z = 0)
while the free vertical acceleration is not upward. Coulomb friction holds it horizontally
while the horizontal force is within mu N. The legs hold its attitude while
|tau| <= N * foot_radius and settle it flat onto its feet (settle_time) when it rests tilted.
Touchdown is perfectly inelastic (no bounce). A crash freezes the robot where it is.

The horizontal force on a resting robot is the body's own model's (its derivative k1) plus an
optional correction the caller passes (`rest_force`): the averaged plant's linear drag is the
flapping wings' counter-force of a robot in flight, which a robot whose wings are stopped does
not feel (plant_emulator.body.integrator).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

AIR_DENSITY = 1.204
"""kg/m^3: air at 20 C and sea-level pressure."""


@dataclass(frozen=True)
class GroundScenario:
    """Floor (z = 0) and arena.

    friction: Coulomb coefficient. foot_radius (m): lever of the legs; the legs hold the
    attitude while |tau| <= N * foot_radius. crash_speed (m/s): touchdown speed above which the
    impact is a crash; crash_tilt_deg: touchdown tilt above which it is a crash. arena_min,
    arena_max (m): leaving this box is a crash. settle_time (s): a robot resting on its legs
    with a tilt below crash_tilt_deg settles flat with this time constant (gravity tips it onto
    all four feet).
    """

    friction: float
    foot_radius: float
    crash_speed: float
    crash_tilt_deg: float
    arena_min: tuple[float, float, float]
    arena_max: tuple[float, float, float]
    settle_time: float = 0.03
    rest_drag_area: float = 5.7e-4
    """C_D A (m^2) of the robot with its wings stopped: the airframe's 4 x 0.9 cm frontal
    area at C_D ~1.1 and four stopped wings (30 mm^2 each) broadside at C_D ~1.2."""


@dataclass(frozen=True)
class CrashInfo:
    """When (host time, s) and why the robot crashed, and its state then (m, m/s, deg)."""

    t: float
    reason: str  # "hard_impact", "tilted_impact", "tipped_over" or "left_arena"
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    tilt_deg: float
    detail: str

    def as_dict(self) -> dict[str, object]:
        return {"t": self.t, "reason": self.reason, "position": list(self.position),
                "velocity": list(self.velocity), "tilt_deg": self.tilt_deg,
                "detail": self.detail}


def _settle(q: Sequence[float], a: float) -> list[float]:
    """Rotate q (4 floats) towards the flat attitude of the same heading by the fraction a of
    its tilt (a world-frame rotation about the horizontal axis body z x world z)."""
    w, x, y, z = (float(v) for v in q)
    bx, by, bz = 2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)
    s = math.hypot(bx, by)
    if s < 1e-12:
        return [w, x, y, z]
    half = 0.5 * a * math.atan2(s, bz)
    c, sn = math.cos(half), math.sin(half) / s
    rx, ry = by * sn, -bx * sn  # axis (b3 x e_z) / |.|, scaled by sin(half)
    ow, ox = c * w - rx * x - ry * y, c * x + rx * w + ry * z
    oy, oz = c * y - rx * z + ry * w, c * z + rx * y - ry * x
    n = math.sqrt(ow * ow + ox * ox + oy * oy + oz * oz)
    return [ow / n, ox / n, oy / n, oz / n]


def _tilt_deg(x: Sequence[float]) -> float:
    """Angle (deg) between body z and world z of state x (13)."""
    qx, qy = float(x[7]), float(x[8])
    r33 = 1.0 - 2.0 * (qx * qx + qy * qy)
    return math.degrees(math.acos(max(-1.0, min(1.0, r33))))


class GroundContact:
    """Floor contact and crash judge of one robot of mass `mass` (kg).

    contact: whether the robot starts on the floor. emit receives each event (takeoff,
    touchdown, crash) as a dict. on_takeoff(t) is called at every lift-off (host time t, s).
    """

    def __init__(self, scenario: GroundScenario, mass: float, contact: bool,
                 emit: Callable[[dict[str, object]], None],
                 on_takeoff: Callable[[float], None]) -> None:
        self.scenario = scenario
        self.mass = mass
        self.contact = contact
        self.takeoffs = 0
        self.touchdowns = 0
        self.crash: CrashInfo | None = None
        self._arena = (scenario.arena_min, scenario.arena_max)
        self._emit = emit
        self._on_takeoff = on_takeoff

    def step(self, x: list[float], xn: list[float], k1: list[float], u0: list[float],
             te: list[float], t1: float, h: float,
             rest_force: tuple[float, float] | None = None) -> list[float]:
        """Floor contact over the step x -> xn (13 floats each; xn is changed in place) of
        length h (s) ending at host time t1 (s). k1 is the derivative at its start, u0 the
        [F, tau_x, tau_y] there and te tau_ext there. rest_force (N, world x and y): added to
        the horizontal force of k1 while the robot is on the floor."""
        g = self.scenario
        if self.contact:
            if k1[5] > 0.0:
                self.contact = False
                self.takeoffs += 1
                self._emit({"t": t1, "kind": "takeoff"})
                self._on_takeoff(t1)
                if xn[2] < 0.0:
                    xn[2] = 0.0
                return xn
            m = self.mass
            normal = -m * k1[5]
            xn[2] = 0.0
            xn[5] = 0.0
            vx, vy = x[3], x[4]
            fx, fy = m * k1[3], m * k1[4]
            if rest_force is not None:
                fx += rest_force[0]
                fy += rest_force[1]
            speed = math.hypot(vx, vy)
            fmag = math.hypot(fx, fy)
            fric = g.friction * normal
            if speed < 1e-6 and fmag <= fric:
                xn[0], xn[1] = x[0], x[1]
                xn[3] = xn[4] = 0.0
            else:
                dx, dy = (vx / speed, vy / speed) if speed >= 1e-6 else (fx / fmag, fy / fmag)
                c = h / m
                nx, ny = vx + (fx - fric * dx) * c, vy + (fy - fric * dy) * c
                if nx * dx + ny * dy < 0.0 and fmag <= fric:
                    nx = ny = 0.0
                xn[3], xn[4] = nx, ny
                xn[0] = x[0] + 0.5 * (vx + nx) * h
                xn[1] = x[1] + 0.5 * (vy + ny) * h
            if math.hypot(u0[1] + te[0], u0[2] + te[1]) <= normal * g.foot_radius:
                xn[6:10] = _settle(x[6:10], min(1.0, h / g.settle_time))
                xn[10] = xn[11] = xn[12] = 0.0
            tilt = _tilt_deg(xn)
            if tilt > g.crash_tilt_deg:
                self._crash(t1, "tipped_over", xn, tilt, "tipped over while on the floor")
            return xn
        if xn[2] < 0.0:
            vz = xn[5]
            tilt = _tilt_deg(xn)
            speed = max(0.0, -vz)
            xn[2] = 0.0
            self.contact = True
            self.touchdowns += 1
            self._emit({"t": t1, "kind": "touchdown", "speed": speed, "tilt_deg": tilt})
            if speed > g.crash_speed:
                self._crash(t1, "hard_impact", xn, tilt,
                            f"touchdown at {speed:.2f} m/s > {g.crash_speed} m/s")
            elif tilt > g.crash_tilt_deg:
                self._crash(t1, "tilted_impact", xn, tilt,
                            f"touchdown tilted {tilt:.1f} deg > {g.crash_tilt_deg} deg")
            xn[5] = 0.0
            xn[10] = xn[11] = xn[12] = 0.0
        return xn

    def check_arena(self, xn: list[float], t1: float) -> None:
        """Crash if state xn (13 floats) at host time t1 (s) left the arena.
        The position is then clamped to the arena in place."""
        if self.crash is not None:
            return
        lo, hi = self._arena
        x, y, z = xn[0], xn[1], xn[2]
        if (lo[0] <= x <= hi[0]) and (lo[1] <= y <= hi[1]) and (lo[2] <= z <= hi[2]):
            return
        self._crash(t1, "left_arena", xn, _tilt_deg(xn),
                    f"position {np.round(np.array(xn[0:3]), 3).tolist()} m outside the arena")
        for i in range(3):
            xn[i] = min(hi[i], max(lo[i], xn[i]))

    def _crash(self, t: float, reason: str, xn: list[float], tilt: float,
               detail: str) -> None:
        if self.crash is not None:
            return
        self.crash = CrashInfo(t, reason, (float(xn[0]), float(xn[1]), float(xn[2])),
                               (float(xn[3]), float(xn[4]), float(xn[5])), tilt, detail)
        self._emit({"t": t, "kind": "crash", "reason": reason, "detail": detail})
        for i in (3, 4, 5, 10, 11, 12):
            xn[i] = 0.0
