"""Allocation of u = [F, tau_x, tau_y] to the four voltage amplitudes sent to the DAC.

Chain (Supplement, "Frame alignment, unit force allocation, and voltage mapping"):
u and the estimated external torque tau_ext -> non-negative unit forces f_i (the allocation of
robot_model.allocation.allocate_unit_forces: torques minus tau_ext produced exactly, the
collective raised just enough that no f_i < 0) -> V_amp,i = f2v_i(f_i), clamped to V_max,i
(robot_model.actuators.ActuatorBank). The result equals those functions (tests hold it);
it is re-written here in scalar arithmetic because the NumPy versions cost tens of
microseconds for one sample.

One addition, `torque_priority` (on by default): when a unit force would exceed its module's
f_max, the collective is lowered first (never below the non-negativity floor) so the torque
differential survives and the thrust gives way; whatever still exceeds f_max is clamped at
V_max and reported as saturated. With it off the chain is exactly the paper's.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Callable

import numpy as np

from robot_model import ActuatorBank, ForceVoltageMap, RobotParams


def _voltage_fn(m: ForceVoltageMap) -> Callable[[float], float]:
    """A scalar f -> V equal to m.voltage for one module."""
    v_max = float(m.v_max)
    if m.kind == "quadratic":
        v0, inv_gain = float(m.v0), 1.0 / float(m.gain)

        def quad(f: float) -> float:
            if f <= 0.0:
                return 0.0
            v = v0 + math.sqrt(f * inv_gain)
            return v if v < v_max else v_max

        return quad
    ft = [float(x) for x in m._ft]
    vt = [float(x) for x in m._vt]
    fmax = ft[-1]
    n = len(ft)

    def table(f: float) -> float:
        if f <= 0.0:
            return 0.0
        if f >= fmax:
            return vt[-1]  # the table ends where the force stops increasing (v_max)
        i = bisect_right(ft, f)
        if i >= n:
            return vt[-1]
        f0, f1 = ft[i - 1], ft[i]
        v0_, v1 = vt[i - 1], vt[i]
        return v0_ + (v1 - v0_) * (f - f0) / (f1 - f0)

    return table


class AmplitudeAllocator:
    """u (3,) + tau_ext (body, N m) -> four amplitudes (V). Preallocated; ~us per call.

    After each call: `forces` (4,) the unit forces requested (N, after the allocation),
    `saturated` a bitmask (bit i: module i+1 asked for more than its f_max, so its amplitude
    was clamped at V_max), `raised` whether the collective was raised above F/4 to keep every
    unit force non-negative, `lowered` whether it was lowered for torque priority.
    """

    def __init__(self, bank: ActuatorBank, robot: RobotParams, *,
                 torque_priority: bool = True) -> None:
        self.bank = bank
        self.robot = robot
        self.torque_priority = torque_priority
        self._ax = 0.25 / robot.arm_x
        self._ay = 0.25 / robot.arm_y
        self._fmax = [float(m.f_max) for m in bank.maps]
        self._v = [_voltage_fn(m) for m in bank.maps]
        self.forces = np.zeros(4)
        self.volts = np.zeros(4)
        self.saturated = 0
        self.raised = False
        self.lowered = False

    def __call__(self, u: np.ndarray, tau_ext: np.ndarray | None = None,
                 out: np.ndarray | None = None) -> np.ndarray:
        """Amplitudes (4,) in V for u = [F, tau_x, tau_y]; into `out` if given (else a copy
        of the internal buffer is returned)."""
        f_c = float(u[0])
        tx = float(u[1])
        ty = float(u[2])
        if tau_ext is not None:
            tx -= float(tau_ext[0])
            ty -= float(tau_ext[1])
        ux = self._ax * tx
        uy = self._ay * ty
        d1 = -ux - uy
        d2 = ux - uy
        d3 = ux + uy
        d4 = -ux + uy
        f0 = 0.25 * f_c if f_c > 0.0 else 0.0
        floor = -min(d1, d2, d3, d4)
        self.raised = floor > f0
        if self.raised:
            f0 = floor
        self.lowered = False
        fm = self._fmax
        if self.torque_priority:
            ceil = min(fm[0] - d1, fm[1] - d2, fm[2] - d3, fm[3] - d4)
            if f0 > ceil:
                f0 = max(ceil, floor)
                self.lowered = True
        f1, f2, f3, f4 = f0 + d1, f0 + d2, f0 + d3, f0 + d4
        self.forces[:] = (f1, f2, f3, f4)
        sat = ((f1 > fm[0]) | (f2 > fm[1]) << 1 | (f3 > fm[2]) << 2 | (f4 > fm[3]) << 3)
        vf = self._v
        volts = (vf[0](f1), vf[1](f2), vf[2](f3), vf[3](f4))
        self.volts[:] = volts
        self.saturated = sat
        if out is None:
            return self.volts.copy()
        out[:] = volts
        return out

    def zero(self, out: np.ndarray | None = None) -> np.ndarray:
        """All amplitudes 0 V (disarmed / killed); resets the reports."""
        self.forces[:] = 0.0
        self.volts[:] = 0.0
        self.saturated = 0
        self.raised = self.lowered = False
        if out is None:
            return self.volts.copy()
        out[:] = 0.0
        return out
