"""Actuator dynamics: second-order Butterworth low-pass per module, solved exactly.

f_fil'' + sqrt(2) w f_fil' + w^2 f_fil = w^2 f_sat (Supplement, Simulation). The input f_sat
is piecewise constant (it changes only when the DAC latches a cycle, t_d later), so the filter
is propagated with its exact transition matrix over each constant piece: no discretization
error whatever the step. The transport delay is applied on the input side (the filter is
linear and time-invariant, so delaying its input by t_d equals delaying its output).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np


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


class ActuatorFilterBank:
    """Four filters (vector state y, y' in N, N/s) with a schedule of future input changes.

    `schedule(t, f)` queues a new input f (4,) taking effect at time t (s); changes must be
    queued in time order. `advance_to(t)` propagates exactly to t.
    """

    def __init__(self, omega_c: float, t0: float, f0: np.ndarray | None = None) -> None:
        self.omega_c = float(omega_c)
        self.t = float(t0)
        init = np.zeros(4) if f0 is None else np.array(f0, dtype=float)
        self.y = init.copy()
        self.yd = np.zeros(4)
        self.u = init.copy()
        self._queue: deque[tuple[float, np.ndarray]] = deque()
        self._cache: dict[float, tuple[float, float, float, float]] = {}

    def precompute(self, dt: float) -> None:
        """Cache the transition matrix of a step length used often (s)."""
        self._cache[float(dt)] = butterworth_transition(self.omega_c, float(dt))

    def schedule(self, t: float, f: np.ndarray) -> None:
        if self._queue and t < self._queue[-1][0]:
            t = self._queue[-1][0]
        self._queue.append((max(float(t), self.t), np.array(f, dtype=float)))

    def _propagate(self, dt: float) -> None:
        if dt <= 0.0:
            return
        phi = self._cache.get(dt)
        if phi is None:
            phi = butterworth_transition(self.omega_c, dt)
        e = self.y - self.u
        yd = self.yd
        self.y = self.u + phi[0] * e + phi[1] * yd
        self.yd = phi[2] * e + phi[3] * yd

    def advance_to(self, t: float) -> np.ndarray:
        """Propagate to time t (s) through every queued input change; return y (4,) in N."""
        q = self._queue
        while q and q[0][0] <= t:
            ts, f = q.popleft()
            self._propagate(ts - self.t)
            self.t = max(self.t, ts)
            self.u = f
        self._propagate(t - self.t)
        self.t = max(self.t, t)
        return self.y

    def next_change_time(self) -> float:
        """Time (s) of the next queued input change, inf if none."""
        return self._queue[0][0] if self._queue else math.inf

    @property
    def pending(self) -> int:
        return len(self._queue)
