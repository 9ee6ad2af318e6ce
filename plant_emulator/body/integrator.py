"""The rigid body integrated between events on the fixed grid t0 + n h.

Each substep is one RK4 step over the equations of `robot_model.dynamics` in the scalar form
of `plant_emulator.body.dynamics`. The stage inputs come from the exactly propagated actuator
filters. A step is split at an input change when the filter settles within a fraction of a
step (omega_c h > 1). The floor and the arena judge each step. The inputs held over a substep
(thrust factors, external force and torque, air velocity) come from the caller at its start.
On the floor the air force follows the wings' flapping (`BodyIntegrator._rest_force`).
A state between grid points is interpolated: cubic Hermite for position, linear for velocity
and body rate, and the attitude integrated from the interpolated rate.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol

import numpy as np

from plant_emulator.body.dynamics import ScalarDynamics
from plant_emulator.body.ground import AIR_DENSITY, GroundContact
from robot_model import RobotParams, quat_mul_exp1, standard_map

_EPS_T = 1e-12  # s: a time within it of a grid point is that point

SubstepInputs = tuple[list[float], list[float], list[float], list[float]]
"""Inputs held over a substep: per-module lift scale (4), F_ext (3, N, world), tau_ext (3,
N m, body) and air velocity (3, m/s, world)."""


class ForceFilter(Protocol):
    """The actuator filters as the integrator sees them."""

    def advance(self, t: float) -> list[float]:
        """Propagate to host time t (s); return the filtered lift per module (4 floats, N)."""
        ...

    def next_change_time(self) -> float:
        """Host time (s) of the next queued input change, inf if none."""
        ...


class BodyIntegrator:
    """The rigid body's state on the grid t0 + n h (s) and its integration.

    params: the true robot. filters: the actuator filters giving the lift per module.
    split: step to a filter input change inside a substep. rate_damping (N m s/rad, body) and
    rate_lift_sensitivity (1/(rad/s)) are the aero model's body-rate terms. inputs(x, t, h)
    gives the inputs held over the substep [t, t + h] from its start state x (13 floats).
    elapse(h) is called after each substep of length h (s). x0: initial state (13 floats).
    """

    def __init__(self, params: RobotParams, filters: ForceFilter, ground: GroundContact,
                 x0: list[float], t0: float, h: float, split: bool,
                 rate_damping: tuple[float, float, float], rate_lift_sensitivity: float,
                 inputs: Callable[[list[float], float, float], SubstepInputs],
                 elapse: Callable[[float], None]) -> None:
        self.filters = filters
        self.ground = ground
        self.t0 = float(t0)
        self.h = h
        self.split = split
        self._inputs = inputs
        self._elapse = elapse
        self._alloc = standard_map(params.arm_x, params.arm_y)
        lx, ly = params.arm_x, params.arm_y
        self._lx, self._ly = lx, ly
        # rate-dependent lift: per-module products of the torque arms a_i (tau_x), b_i (tau_y)
        a = (-lx, lx, lx, -lx)
        b = (-ly, -ly, ly, ly)
        self._arms = (a, b, tuple(v * v for v in a),
                      tuple(u * v for u, v in zip(a, b, strict=True)), tuple(v * v for v in b))
        self._kap = rate_lift_sensitivity
        self.dyn = ScalarDynamics(params, rate_damping)
        # integrated states (13 floats) at the end and the start of the last substep
        self.x: list[float] = list(x0)
        self.x_prev: list[float] = list(x0)
        self.tp = float(t0)
        self.tp_prev = float(t0)
        self.n = 0
        self.forces = [0.0, 0.0, 0.0, 0.0]  # filtered (and delayed) lift per module, N
        self.u = [0.0, 0.0, 0.0]  # applied [F, tau_x, tau_y], N and N m
        self._scale = [1.0, 1.0, 1.0, 1.0]
        self._uniform = True
        self._fe: list[float] = [0.0, 0.0, 0.0]
        self._te: list[float] = [0.0, 0.0, 0.0]
        self._va: list[float] = [0.0, 0.0, 0.0]

    def run_to(self, t: float) -> None:
        """Integrate substeps until the grid reaches host time t (s), at most one step past."""
        while self.tp < t - _EPS_T:
            self.substep()

    def substep(self) -> None:
        """One grid step. A crashed robot stays frozen while its filters go on."""
        t = self.tp
        t1 = self.t0 + (self.n + 1) * self.h
        x = self.x
        if self.ground.crash is None:
            xn = x
            self._hold_inputs(*self._inputs(x, t, t1 - t))
            ts = self.filters.next_change_time()
            if self.split and t < ts < t1:
                # a filter much faster than the step is a near-discontinuity: step to it
                xn = self._rk4(xn, t, ts)
                t = ts
            xn = self._rk4(xn, t, t1)
        else:
            self.forces = self.filters.advance(t1)
            self.u = (self._alloc @ np.array(self.forces)).tolist()
            xn = x
        self._elapse(t1 - self.tp)
        self.x_prev = x
        self.tp_prev = self.tp
        self.x = xn
        self.tp = t1
        self.n += 1

    def _hold_inputs(self, scale: list[float], fe: list[float], te: list[float],
                     va: list[float]) -> None:
        """Keep the substep's inputs and set the rate-dependent lift of the current forces."""
        kap = self._kap
        if kap > 0.0:
            f0, f1, f2, f3 = self.forces
            g0, g1 = max(0.0, f0) * scale[0], max(0.0, f1) * scale[1]
            g2, g3 = max(0.0, f2) * scale[2], max(0.0, f3) * scale[3]
            a, b, aa, ab, bb = self._arms
            dyn = self.dyn
            dyn.mxx = kap * (aa[0] * g0 + aa[1] * g1 + aa[2] * g2 + aa[3] * g3)
            dyn.mxy = dyn.myx = kap * (ab[0] * g0 + ab[1] * g1 + ab[2] * g2 + ab[3] * g3)
            dyn.myy = kap * (bb[0] * g0 + bb[1] * g1 + bb[2] * g2 + bb[3] * g3)
            dyn.cfx = kap * (a[0] * g0 + a[1] * g1 + a[2] * g2 + a[3] * g3)
            dyn.cfy = kap * (b[0] * g0 + b[1] * g1 + b[2] * g2 + b[3] * g3)
        self._scale = scale
        self._uniform = scale[0] == scale[1] == scale[2] == scale[3]
        self._fe, self._te, self._va = fe, te, va

    def _wrench(self, f: list[float]) -> list[float]:
        """[F, tau_x, tau_y] of unit forces f (4 floats) by the standard allocation, true
        arms, each module's lift scaled by the substep's thrust factors."""
        f0, f1, f2, f3 = f
        sc = self._scale
        if self._uniform:
            k = sc[0]
            if k != 1.0:
                f0, f1, f2, f3 = k * f0, k * f1, k * f2, k * f3
        else:
            f0, f1, f2, f3 = sc[0] * f0, sc[1] * f1, sc[2] * f2, sc[3] * f3
        return [f0 + f1 + f2 + f3, self._lx * (-f0 + f1 + f2 - f3),
                self._ly * (-f0 - f1 + f2 + f3)]

    def _rk4(self, x: list[float], t: float, t1: float) -> list[float]:
        """One RK4 step from t to t1 (s) with the stage inputs from the exact filter."""
        h = t1 - t
        filt = self.filters
        u0 = self._wrench(self.forces)
        um = self._wrench(filt.advance(t + 0.5 * h))
        f1 = filt.advance(t1)
        u1 = self._wrench(f1)
        te = self._te
        xn, k1 = self.dyn.rk4(x, u0, um, u1, h, self._fe, te, self._va)
        self.forces = f1
        self.u = u1
        ground = self.ground
        rest = self._rest_force(x, u0[0]) if ground.contact else None
        xn = ground.step(x, xn, k1, u0, te, t1, h, rest)
        ground.check_arena(xn, t1)
        return xn

    def _rest_force(self, x: list[float], thrust: float) -> tuple[float, float]:
        """Horizontal air force (N, world x, y) to add to the model's on the floor.

        The model's linear drag c_tra (v - v_air) is the flapping wings' counter-force: it
        scales with the wings' speed, i.e. the stroke amplitude, ~sqrt(lift). A robot on the
        floor flapping at a fraction phi = sqrt(F / m g) (at most 1) of its hover stroke feels
        phi of it, and for the rest the bluff-body drag 1/2 rho C_D A |v_rel| v_rel of its
        airframe and stopped wings. In flight the model's drag is kept as it is.
        """
        dyn = self.dyn
        phi = min(1.0, math.sqrt(max(thrust, 0.0) / (dyn.m * dyn.g)))
        if phi >= 1.0:
            return (0.0, 0.0)
        va = self._va
        rx, ry = x[3] - va[0], x[4] - va[1]
        q = 0.5 * AIR_DENSITY * self.ground.scenario.rest_drag_area * math.hypot(rx, ry)
        c = (1.0 - phi) * (dyn.ctra_m * dyn.m - q)
        return (c * rx, c * ry)

    def mean_state_at(self, t: float) -> list[float]:
        """Cycle-averaged state (13 floats, a new list) at host time t (s) within the last
        substep (interpolated)."""
        if t >= self.tp - _EPS_T or self.tp <= self.tp_prev:
            return list(self.x)
        h = self.tp - self.tp_prev
        s = (t - self.tp_prev) / h
        if s <= 0.0:
            return list(self.x_prev)
        a, b = self.x_prev, self.x
        # cubic Hermite for position (uses the velocities as end slopes)
        s2, s3 = s * s, s * s * s
        h00, h10 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s
        h01, h11 = -2 * s3 + 3 * s2, s3 - s2
        g10, g11 = h10 * h, h11 * h
        # attitude: integrate the linearly interpolated body rate from the start of the step
        tau = s * h
        c = tau * tau / (2.0 * h)
        wx, wy, wz = a[10], a[11], a[12]
        q = quat_mul_exp1(a[6:10], wx * tau + (b[10] - wx) * c, wy * tau + (b[11] - wy) * c,
                         wz * tau + (b[12] - wz) * c)
        return [h00 * a[0] + g10 * a[3] + h01 * b[0] + g11 * b[3],
                h00 * a[1] + g10 * a[4] + h01 * b[1] + g11 * b[4],
                h00 * a[2] + g10 * a[5] + h01 * b[2] + g11 * b[5],
                a[3] + s * (b[3] - a[3]), a[4] + s * (b[4] - a[4]), a[5] + s * (b[5] - a[5]),
                q[0], q[1], q[2], q[3],
                wx + s * (b[10] - wx), wy + s * (b[11] - wy), wz + s * (b[12] - wz)]
