"""Actuator dynamics: second-order Butterworth low-pass per module, solved exactly.

f_fil'' + sqrt(2) w f_fil' + w^2 f_fil = w^2 f_sat (Supplement, Simulation). The input f_sat
is piecewise constant (it changes only when the DAC latches a cycle, t_d later), so the filter
is propagated with its exact transition matrix over each constant piece: no discretization
error whatever the step. The transport delay is applied on the input side (the filter is
linear and time-invariant, so delaying its input by t_d equals delaying its output).
`LiftMaps` evaluates the modules' true voltage-to-lift maps once per DAC latch.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from robot_model import ActuatorBank


@dataclass(frozen=True)
class ActuatorScenario:
    """Per-module actuator chain after the DAC (Supplement, Simulation).

    cutoff_hz: Butterworth cut-off f_c (Hz), omega_c = 2 pi f_c.
    delay: transport delay t_d (s) between the DAC latch and the filtered lift.
    mapping_error: err_i (dimensionless); the true lift map is (1 + err_i) x the calibration.
    """

    cutoff_hz: float
    delay: float
    mapping_error: tuple[float, float, float, float]

    @property
    def omega_c(self) -> float:
        """rad/s."""
        return 2.0 * math.pi * self.cutoff_hz


def butterworth_transition(omega_c: float, dt: float) -> tuple[float, float, float, float]:
    """exp(A dt) for A = [[0, 1], [-w^2, -sqrt(2) w]] as (phi11, phi12, phi21, phi22).

    The poles are -a +- i a with a = w / sqrt(2), so
    exp(A t) = e^(-a t) [cos(a t) I + sin(a t) / a (A + a I)].
    """
    a = omega_c / math.sqrt(2.0)
    e = math.exp(-a * dt)
    c = math.cos(a * dt)
    s = math.sin(a * dt) / a
    return (e * (c + a * s), e * s, -e * omega_c * omega_c * s, e * (c - a * s))


def butterworth_step(omega_c: float, t: np.ndarray) -> np.ndarray:
    """Analytic unit-step response 1 - e^(-a t) (cos a t + sin a t), a = w / sqrt(2); t in s."""
    a = omega_c / math.sqrt(2.0)
    t = np.asarray(t, dtype=float)
    return np.where(t > 0.0, 1.0 - np.exp(-a * t) * (np.cos(a * t) + np.sin(a * t)), 0.0)


_CACHE_SIZE = 256  # transition matrices kept per filter bank


class LiftMaps:
    """`ActuatorBank.forces(np.minimum(volts, v_cap))` of one set of four voltages (V) in
    float arithmetic: lift (N) of each module, the voltage clamped to [0, min(v_cap, v_max)]
    (v_cap (4,) V, default none); a table map is interpolated as np.interp does it (the same
    operations), so the results agree to the bit."""

    def __init__(self, bank: ActuatorBank,
                 v_cap: Sequence[float] | np.ndarray | None = None) -> None:
        caps = [math.inf] * 4 if v_cap is None else [float(v) for v in v_cap]
        self._maps = [(m.kind == "quadratic", float(m.v0), float(m.gain),
                       min(c, float(m.v_max)), list(m.table[0]), list(m.table[1]))
                      for m, c in zip(bank.maps, caps, strict=True)]

    def forces(self, volts: Sequence[float]) -> list[float]:
        out = []
        for v_in, (quadratic, v0, gain, v_hi, vt, ft) in zip(volts, self._maps, strict=True):
            v = min(max(0.0, float(v_in)), v_hi)
            if quadratic:
                s = max(v - v0, 0.0)
                out.append(gain * s * s)
                continue
            j = bisect_right(vt, v) - 1
            if j < 0:
                out.append(0.0)
            elif j >= len(vt) - 1 or vt[j] == v:
                out.append(ft[j])
            else:
                out.append((ft[j + 1] - ft[j]) / (vt[j + 1] - vt[j]) * (v - vt[j]) + ft[j])
        return out


class ActuatorFilterBank:
    """Four filters (state y, y' in N, N/s, 4 floats each) with a schedule of future input
    changes.

    `schedule(t, f)` queues a new input f (4,) taking effect at time t (s); changes must be
    queued in time order. `advance(t)` propagates exactly to t.
    """

    def __init__(self, omega_c: float, t0: float, f0: np.ndarray | None = None) -> None:
        self.omega_c = float(omega_c)
        self.t = float(t0)
        init = [0.0] * 4 if f0 is None else [float(v) for v in f0]
        self.y = init
        self.yd = [0.0] * 4
        self.u = init
        self._queue: deque[tuple[float, list[float]]] = deque()
        self._cache: dict[float, tuple[float, float, float, float]] = {}
        self._steps: list[float] = []

    def precompute(self, dt: float) -> None:
        """Cache the transition matrix of a step length used often (s), and of the lengths
        within 1e-9 of it met later (the step as rounded at the current time)."""
        dt = float(dt)
        self._steps.append(dt)
        self._cache[dt] = butterworth_transition(self.omega_c, dt)

    def schedule(self, t: float, f: np.ndarray | list[float]) -> None:
        if self._queue and t < self._queue[-1][0]:
            t = self._queue[-1][0]
        self._queue.append((max(float(t), self.t), [float(v) for v in f]))

    def _propagate(self, dt: float) -> None:
        if dt <= 0.0:
            return
        phi = self._cache.get(dt)
        if phi is None:
            phi = butterworth_transition(self.omega_c, dt)
            if len(self._cache) < _CACHE_SIZE and any(abs(dt - d) <= 1e-9 * d
                                                      for d in self._steps):
                self._cache[dt] = phi
        p11, p12, p21, p22 = phi
        u0, u1, u2, u3 = self.u
        y0, y1, y2, y3 = self.y
        d0, d1, d2, d3 = self.yd
        e0, e1, e2, e3 = y0 - u0, y1 - u1, y2 - u2, y3 - u3
        self.y = [u0 + p11 * e0 + p12 * d0, u1 + p11 * e1 + p12 * d1,
                  u2 + p11 * e2 + p12 * d2, u3 + p11 * e3 + p12 * d3]
        self.yd = [p21 * e0 + p22 * d0, p21 * e1 + p22 * d1,
                   p21 * e2 + p22 * d2, p21 * e3 + p22 * d3]

    def advance(self, t: float) -> list[float]:
        """Propagate to time t (s) through every queued input change; return y (4 floats, N).
        The list is not modified later (each propagation makes a new one)."""
        q = self._queue
        while q and q[0][0] <= t:
            ts, f = q.popleft()
            self._propagate(ts - self.t)
            if ts > self.t:
                self.t = ts
            self.u = f
        self._propagate(t - self.t)
        if t > self.t:
            self.t = t
        return self.y

    def advance_to(self, t: float) -> np.ndarray:
        """`advance` with y as an array (4,) in N."""
        return np.array(self.advance(t))

    def next_change_time(self) -> float:
        """Time (s) of the next queued input change, inf if none."""
        return self._queue[0][0] if self._queue else math.inf

    @property
    def pending(self) -> int:
        return len(self._queue)
