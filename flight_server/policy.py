"""NumPy runtime of the distilled MLP policy (two hidden layers), with frame alignment.

Network (protocol.artifacts.PolicyArtifact): input x = [p, v, q, omega, t] (14) normalised as
(x - in_mean) / in_std; h1 = act(W1 x + b1); h2 = act(W2 h1 + b2); y = W3 h2 + b3;
u = out_mean + out_std * y = [F (N), tau_x, tau_y (N m)].

Frame alignment (flight_server.alignment): q and omega are replaced by q_nn and omega_nn
(the NN frame built from the current body z and the expert's body x-axis r1_mpc(t)); q_nn is
put in the hemisphere of the expert's quaternion x_mpc(t); the torques come back to the body
frame with R_match^T. p, v and t enter unchanged, t clamped to [0, duration] (the range the
policy was trained on). The normalisations are folded into W1, b1, W3, b3 at load time, and
every intermediate lives in a preallocated buffer, so one call allocates nothing but its
(optional) result.
"""

from __future__ import annotations

import numpy as np

from flight_server.alignment import Aligner
from protocol.artifacts import PolicyArtifact


class PolicyRuntime:
    """Evaluate a policy artifact for one state per call. Not thread-safe (shared buffers)."""

    def __init__(self, artifact: PolicyArtifact, *, align: bool = True) -> None:
        w1, b1, w2, b2, w3, b3 = (np.asarray(a, dtype=float) for a in artifact.weights)
        n = int(artifact.hidden)
        if w1.shape != (n, 14) or w2.shape != (n, n) or w3.shape != (3, n):
            raise ValueError(f"policy {artifact.name}: weight shapes do not match hidden={n}")
        inv_std = 1.0 / np.asarray(artifact.in_std, dtype=float)
        self.name = artifact.name
        self.hidden = n
        self.activation = artifact.activation
        self.align = align
        # fold (x - m) / s into the first layer and out_mean + out_std * y into the last;
        # each layer's bias rides as an extra column against a constant 1 in its input
        w1f = w1 * inv_std[None, :]
        b1f = b1 - w1f @ np.asarray(artifact.in_mean, dtype=float)
        out_std = np.asarray(artifact.out_std, dtype=float)
        self._w1 = np.ascontiguousarray(np.c_[w1f, b1f])
        self._w2 = np.ascontiguousarray(np.c_[w2, b2])
        self._w3 = np.ascontiguousarray(np.c_[w3 * out_std[:, None],
                                              b3 * out_std + np.asarray(artifact.out_mean)])
        self._relu = artifact.activation == "relu"
        self._x = np.zeros(15)
        self._x[14] = 1.0
        self._h1a = np.ones(n + 1)
        self._h2a = np.ones(n + 1)
        self._h1 = self._h1a[:n]  # views: the activations; the last entry stays 1
        self._h2 = self._h2a[:n]
        self._y = np.zeros(3)
        self._dt = float(artifact.dt)
        self._last = int(np.asarray(artifact.t).size) - 1
        self.duration = float(artifact.t[-1])
        self._r1 = np.asarray(artifact.r1_mpc, dtype=float).tolist()
        self._qmpc = np.asarray(artifact.x_mpc[:, 6:10], dtype=float).tolist()
        self.aligner = Aligner()

    @property
    def q_nn(self) -> np.ndarray:
        """Aligned quaternion of the last call (4,) (a live buffer)."""
        return self.aligner.q_nn

    @property
    def omega_nn(self) -> np.ndarray:
        """Aligned body rates of the last call (3,), rad/s (a live buffer; the tube uses it)."""
        return self.aligner.omega_nn

    def _ref_axis(self, t: float) -> tuple[list[float], list[float]]:
        """(r1_mpc at t by linear interpolation, the expert quaternion nearest to t)."""
        s = t / self._dt
        i = int(s)
        if i >= self._last:
            k = self._last
            return self._r1[k], self._qmpc[k]
        a = s - i
        r0, r1 = self._r1[i], self._r1[i + 1]
        r = [r0[0] + a * (r1[0] - r0[0]), r0[1] + a * (r1[1] - r0[1]),
             r0[2] + a * (r1[2] - r0[2])]
        return r, self._qmpc[i + 1 if a >= 0.5 else i]

    def __call__(self, p: np.ndarray, v: np.ndarray, q: np.ndarray, omega: np.ndarray,
                 t: float, out: np.ndarray | None = None) -> np.ndarray:
        """u = [F, tau_x, tau_y] (3,) for state p, v (m, m/s, world), q (4,), omega (3,) body,
        and trajectory time t (s). Writes into `out` when given, else returns a new array."""
        t = min(max(float(t), 0.0), self.duration)
        x = self._x
        x[0:3] = p
        x[3:6] = v
        if self.align:
            r1, q_ref = self._ref_axis(t)
            al = self.aligner
            al.update(q, omega, r1, q_ref)
            x[6:10] = al.q_nn
            x[10:13] = al.omega_nn
        else:
            self.aligner.q_nn[:] = q
            self.aligner.omega_nn[:] = omega
            x[6:10] = q
            x[10:13] = omega
        x[13] = t
        h1, h2, y = self._h1, self._h2, self._y
        np.dot(self._w1, x, out=h1)
        if self._relu:
            np.maximum(h1, 0.0, out=h1)
        else:
            np.tanh(h1, out=h1)
        np.dot(self._w2, self._h1a, out=h2)
        if self._relu:
            np.maximum(h2, 0.0, out=h2)
        else:
            np.tanh(h2, out=h2)
        np.dot(self._w3, self._h2a, out=y)
        if out is None:
            out = np.empty(3)
        f, tx, ty = y.tolist()
        if self.align:
            tx, ty = self.aligner.torque_to_body(tx, ty)
        out[0] = f
        out[1] = tx
        out[2] = ty
        return out
