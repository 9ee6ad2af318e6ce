"""The robot's power tether: a quasi-static heavy cable from an anchor to the airframe.

The bundle (five wires, linear density lambda, kg/m; w = lambda g, N/m) hangs as a catenary of
length L from the anchor A (world) to the attachment point P = p + R r_att. With the
horizontal span b = |(A - P)_xy| and rise h = (A - P)_z, the catenary y = a cosh(x / a) through
both ends satisfies sqrt(L^2 - h^2) = 2 a sinh(b / 2a) (solved for u = b / 2a by Newton, warm
started) and its mid-abscissa m = a atanh(h / L). The cable pulls on the robot along its
tangent at P: horizontally H = w a towards the anchor and vertically w a sinh((m - b/2) / a)
(the weight of the cable between P and the catenary's lowest point, downwards when the lowest
point lies between the ends). Straight above or below the anchor (b -> 0) this is the hanging
loop: the robot carries w (L - h) / 2. A taut tether (|A - P| >= L) adds a stiff spring
`taut_stiffness` (N/m) along A - P on the limiting catenary.

The force acts at r_att off the centre of mass, so it makes a torque r_att x F_body; the
wires' bending stiffness EI clamps them along the attachment direction c = r_att / |r_att|
(body -z if r_att = 0) and, leaving along the pull u, they make the clamp moment of a
tensioned elastica, 2 sqrt(EI T) sin(theta / 2) about c x u (theta the angle from c to u).

Events (random, from the disturbance stream):
- snags: Poisson (`snag_rate`), the tether catches (on its support, on itself): an extra pull
  towards the anchor of a uniform [0.5, 1] x `snag_force` for an exponential duration of mean
  `snag_duration`;
- wrapping: each completed body flip (body z through inverted and back upright) wraps the
  tether around the airframe with `wrap_probability`: for an exponential time of mean
  `wrap_duration` the attachment moves to `wrap_lever` (m) off the axis on a random side and
  a random module loses `wrap_lift_loss` of its lift (wing-tether collisions).
Aerodynamic drag of the moving part of the bundle: a linear (low Reynolds number, Re ~ 1 for a
38 um wire at 1 m/s) force -c_drag (v - v_air) at the attachment. The tether's inertia (a few
mg moving with the robot) is neglected: the model is quasi-static.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TetherScenario:
    """Power tether (see the module docstring). SI units.

    enabled: off = no tether. anchor (m, world), length (m), linear_density (kg/m of the whole
    bundle), attach (m, body frame, attachment point from the centre of mass),
    bend_stiffness: EI of the bundle (N m^2), taut_stiffness (N/m), drag (N s/m). snag_rate (1/s),
    snag_force (N), snag_duration (s). wrap_probability (per flip), wrap_duration (s),
    wrap_lever (m), wrap_lift_loss (fraction of one module's lift).
    """

    enabled: bool
    anchor: tuple[float, float, float]
    length: float
    linear_density: float
    attach: tuple[float, float, float]
    bend_stiffness: float
    taut_stiffness: float
    drag: float
    snag_rate: float
    snag_force: float
    snag_duration: float
    wrap_probability: float
    wrap_duration: float
    wrap_lever: float
    wrap_lift_loss: float


def catenary_end_force(b: float, h: float, length: float, w: float,
                       u_guess: float = 1.0) -> tuple[float, float, float]:
    """Force on the lower-abscissa end of a heavy cable (N): (horizontal towards the other
    end, vertical up), and u = b / 2a for a warm start.

    b (m) horizontal span >= 0, h (m) rise of the other end, length (m) > sqrt(b^2 + h^2),
    w (N/m) weight per length.
    """
    s = math.sqrt(max(length * length - h * h, 0.0))
    if b < 1e-6 * length:
        return 0.0, -0.5 * w * (length - h), u_guess
    r = s / b
    lr = math.log(r)
    # Newton on g(u) = ln(sinh u / u) - ln r (monotone, convex)
    u = u_guess if 0.0 < u_guess < 700.0 else 1.0
    if r < 1.0 + 1e-12:
        u = 1e-6
    else:
        for _ in range(30):
            if u < 1e-4:
                g = u * u / 6.0 - lr
                dg = u / 3.0
            else:
                g = math.log(math.sinh(u) / u) - lr if u < 350.0 else u - math.log(2.0 * u) - lr
                dg = (1.0 / math.tanh(u) if u < 350.0 else 1.0) - 1.0 / u
            step = g / dg if dg > 0.0 else 0.0
            un = u - step
            if un <= 0.0:
                un = 0.5 * u
            if abs(un - u) < 1e-12 * max(1.0, u):
                u = un
                break
            u = un
    a = b / (2.0 * u)
    alpha = math.atanh(max(-1.0, min(1.0, h / length)) * (1.0 - 1e-15))
    arg = alpha - u
    vert = w * a * math.sinh(arg) if abs(arg) < 700.0 else -0.5 * w * (length - h)
    return w * a, vert, u


class TetherModel:
    """State of the tether events; `wrench(x, rng, dt)` gives its force and torque."""

    def __init__(self, sc: TetherScenario, gravity: float, rng: np.random.Generator,
                 t0: float = 0.0) -> None:
        self.sc = sc
        self.rng = rng
        self.w = sc.linear_density * gravity
        self.anchor = np.asarray(sc.anchor, dtype=float)
        self.attach = np.asarray(sc.attach, dtype=float)
        self._anchor = (float(self.anchor[0]), float(self.anchor[1]), float(self.anchor[2]))
        self._attach = (float(self.attach[0]), float(self.attach[1]), float(self.attach[2]))
        na = float(np.linalg.norm(self.attach))
        self._clamp = ((self._attach[0] / na, self._attach[1] / na, self._attach[2] / na)
                       if na > 0.0 else (0.0, 0.0, -1.0))
        self._u = 1.0
        self.snag_until = -math.inf
        self.snag_force = 0.0
        self.fault_pull = 0.0  # N towards the anchor, set by the core from tether_snag faults
        self._next_snag = self._draw_snag(float(t0))
        self.wrapped_until = -math.inf
        self.wrap_attach = self._attach  # m, body frame, while wrapped
        self.wrap_module = -1
        self.inverted = False
        self.flips = 0
        self.wraps = 0
        self.snags = 0
        self.events: list[dict[str, object]] = []
        self._force = (0.0, 0.0, 0.0)
        self._torque = (0.0, 0.0, 0.0)

    @property
    def force(self) -> np.ndarray:
        """Force (N, world) of the last `wrench` evaluation, (3,)."""
        return np.array(self._force)

    @property
    def torque(self) -> np.ndarray:
        """Torque (N m, body) of the last `wrench` evaluation, (3,)."""
        return np.array(self._torque)

    def _draw_snag(self, after: float) -> float:
        if self.sc.snag_rate <= 0.0 or self.sc.snag_force <= 0.0:
            return math.inf
        return after + float(self.rng.exponential(1.0 / self.sc.snag_rate))

    def lift_scale(self, t: float) -> tuple[int, float]:
        """(module index, lift factor) of a wing hitting the wrapped tether, (-1, 1) if none."""
        if t < self.wrapped_until and self.wrap_module >= 0:
            return self.wrap_module, 1.0 - self.sc.wrap_lift_loss
        return -1, 1.0

    def update(self, x: list[float] | np.ndarray, t: float) -> None:
        """Events up to host time t (s): snags, flips, wraps."""
        sc = self.sc
        while t >= self._next_snag:
            start = self._next_snag
            dur = float(self.rng.exponential(sc.snag_duration))
            self.snag_force = sc.snag_force * float(self.rng.uniform(0.5, 1.0))
            self.snag_until = start + dur
            self.snags += 1
            self.events.append({"t": t, "kind": "tether_snag", "force": self.snag_force,
                                "duration": dur})
            self._next_snag = self._draw_snag(start)
        qx, qy = float(x[7]), float(x[8])
        bzz = 1.0 - 2.0 * (qx * qx + qy * qy)  # world z of body z
        if not self.inverted and bzz < -0.5:
            self.inverted = True
        elif self.inverted and bzz > 0.5:
            self.inverted = False
            self.flips += 1
            if sc.wrap_probability > 0.0 and float(self.rng.random()) < sc.wrap_probability:
                dur = float(self.rng.exponential(sc.wrap_duration))
                ang = float(self.rng.uniform(0.0, 2.0 * math.pi))
                self.wrap_attach = (sc.wrap_lever * math.cos(ang),
                                    sc.wrap_lever * math.sin(ang), 0.0)
                self.wrap_module = int(self.rng.integers(0, 4))
                self.wrapped_until = t + dur
                self.wraps += 1
                self.events.append({"t": t, "kind": "tether_wrap", "module": self.wrap_module,
                                    "duration": dur})

    def wrench(self, x: list[float] | np.ndarray, t: float,
               v_air: list[float]) -> tuple[list[float], list[float]]:
        """Force (world, N) and torque (body, N m) of the tether on the robot in state x
        (13) at host time t (s) in air moving at v_air (m/s, world)."""
        sc = self.sc
        qw, qx, qy, qz = x[6], x[7], x[8], x[9]
        # rotation body -> world
        r00 = 1 - 2 * (qy * qy + qz * qz)
        r01 = 2 * (qx * qy - qw * qz)
        r02 = 2 * (qx * qz + qw * qy)
        r10 = 2 * (qx * qy + qw * qz)
        r11 = 1 - 2 * (qx * qx + qz * qz)
        r12 = 2 * (qy * qz - qw * qx)
        r20 = 2 * (qx * qz - qw * qy)
        r21 = 2 * (qy * qz + qw * qx)
        r22 = 1 - 2 * (qx * qx + qy * qy)
        ax, ay, az = self.wrap_attach if t < self.wrapped_until else self._attach
        px = x[0] + r00 * ax + r01 * ay + r02 * az
        py = x[1] + r10 * ax + r11 * ay + r12 * az
        pz = x[2] + r20 * ax + r21 * ay + r22 * az
        anchor = self._anchor
        dx = anchor[0] - px
        dy = anchor[1] - py
        dz = anchor[2] - pz
        b = math.hypot(dx, dy)
        dist = math.sqrt(b * b + dz * dz)
        length = sc.length
        stretch = dist - length * (1.0 - 1e-9)
        lim = length * (1.0 - 1e-9)
        hz = dz
        if stretch > 0.0:  # taut: limiting catenary of a slightly shorter span, plus a spring
            sc_ = lim / dist
            hh, vv, self._u = catenary_end_force(b * sc_ * (1 - 1e-6), hz * sc_, length, self.w,
                                                 self._u)
        else:
            hh, vv, self._u = catenary_end_force(b, hz, length, self.w, self._u)
        if b > 0.0:
            fx, fy = hh * dx / b, hh * dy / b
        else:
            fx = fy = 0.0
        fz = vv
        cd = sc.drag
        if cd > 0.0:
            fx -= cd * (x[3] - v_air[0])
            fy -= cd * (x[4] - v_air[1])
            fz -= cd * (x[5] - v_air[2])
        extra = 0.0
        if stretch > 0.0:
            extra += sc.taut_stiffness * stretch
        if t < self.snag_until:
            extra += self.snag_force
        extra += self.fault_pull
        if extra > 0.0 and dist > 0.0:
            fx += extra * dx / dist
            fy += extra * dy / dist
            fz += extra * dz / dist
        # world force -> body frame (R^T F)
        bx = r00 * fx + r10 * fy + r20 * fz
        by = r01 * fx + r11 * fy + r21 * fz
        bz = r02 * fx + r12 * fy + r22 * fz
        tx = ay * bz - az * by
        ty = az * bx - ax * bz
        tz = ax * by - ay * bx
        tens = math.sqrt(bx * bx + by * by + bz * bz)
        if sc.bend_stiffness > 0.0 and tens > 0.0:
            # the wires are clamped along the attachment direction c and leave along the
            # force direction u; the clamp moment of a tensioned elastica is
            # 2 sqrt(EI T) sin(theta / 2) about c x u
            ux, uy, uz = bx / tens, by / tens, bz / tens
            c0, c1, c2 = self._clamp
            nx = c1 * uz - c2 * uy
            ny = c2 * ux - c0 * uz
            nz = c0 * uy - c1 * ux
            sn = math.sqrt(nx * nx + ny * ny + nz * nz)
            if sn > 1e-12:
                cs = c0 * ux + c1 * uy + c2 * uz
                ang = math.atan2(sn, cs)
                k = 2.0 * math.sqrt(sc.bend_stiffness * tens) * math.sin(0.5 * ang) / sn
                tx += k * nx
                ty += k * ny
                tz += k * nz
        self._force = (fx, fy, fz)
        self._torque = (tx, ty, tz)
        return [fx, fy, fz], [tx, ty, tz]
