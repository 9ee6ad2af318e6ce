"""The NMPC expert in a policy's slot of the flight core: the same call as PolicyRuntime."""

from __future__ import annotations

from typing import Any

import numpy as np

from flight_server.control import align
from protocol import ReferenceArtifact


class NmpcController:
    """The NMPC in the policy's slot of the core: same call as PolicyRuntime.

    Solves at t_traj = 0, period, 2 period, ... from the estimate (warm-started along the
    flight) and holds u in between. `solves` counts them, `failures` the unsuccessful ones
    (the previous plan's input is applied then).
    """

    def __init__(self, nmpc: Any, ref: ReferenceArtifact, period: float = 0.005) -> None:
        self.nmpc = nmpc
        self.ref = ref
        self.period = period
        self.omega_nn = np.zeros(3)
        self.u = np.zeros(3)
        self._next = 0.0
        self._last: Any = None
        self.solves = 0
        self.failures = 0
        nmpc.reset()

    def __call__(self, p: np.ndarray, v: np.ndarray, q: np.ndarray, omega: np.ndarray,
                 t: float, out: np.ndarray | None = None) -> np.ndarray:
        self.omega_nn[:] = omega
        if t >= self._next - 1e-9 and t <= self.ref.duration + self.period:
            k = round(t / self.period)
            tk = k * self.period
            x = np.concatenate((p, v, q / np.linalg.norm(q), omega))
            sol = self.nmpc.solve(x, min(tk, self.ref.duration), self.ref)
            self.solves += 1
            if sol.stats.success:
                self.u[:] = sol.u0
                self._last = sol
            else:
                self.failures += 1
                if self._last is not None:
                    j = min(int((tk - self._last.t) / self.nmpc.cfg.step),
                            self._last.U.shape[0] - 1)
                    self.u[:] = self._last.U[max(j, 0)]
            self._next = tk + self.period
        if out is None:
            out = np.empty(3)
        out[:] = self.u
        return out


class AlignedNmpcController(NmpcController):
    """The NMPC in a policy's slot, beside the policy's tube monitor: `omega_nn` (what the
    monitor checks) is the body rate turned about body z onto r1 (T, 3), the expert's body
    x-axis on the grid of step `dt` s (a policy artifact's r1_mpc), as for the MLP. With
    `aligned` (default) the NMPC is also fed that state (q, omega turned onto r1, as
    flight_server.alignment does for the network) and its torque, in that frame, is turned
    back into the body frame (tau = R_match^T tau_nn): it cannot see or regulate the yaw, as
    the network cannot. Without, it is fed the state itself."""

    def __init__(self, nmpc: Any, ref: ReferenceArtifact, r1: np.ndarray, dt: float,
                 period: float = 0.005, aligned: bool = True) -> None:
        super().__init__(nmpc, ref, period)
        self.r1 = np.asarray(r1, dtype=float)
        self.dt = float(dt)
        self.aligned = aligned
        self._u_nn = np.zeros(3)

    def __call__(self, p: np.ndarray, v: np.ndarray, q: np.ndarray, omega: np.ndarray,
                 t: float, out: np.ndarray | None = None) -> np.ndarray:
        k = int(np.clip(round(t / self.dt), 0, self.r1.shape[0] - 1))
        q_nn, w_nn, r_match = align(np.asarray(q, dtype=float)[None],
                                    np.asarray(omega, dtype=float)[None], self.r1[k][None])
        if out is None:
            out = np.empty(3)
        if not self.aligned:
            super().__call__(p, v, q, omega, t, out)
            self.omega_nn[:] = w_nn[0]
            return out
        super().__call__(p, v, q_nn[0], w_nn[0], t, self._u_nn)
        tau = r_match[0].T @ np.array([self._u_nn[1], self._u_nn[2], 0.0])
        out[0] = self._u_nn[0]
        out[1] = tau[0]
        out[2] = tau[1]
        return out
