"""NumPy runtime of the distilled MLP policy (two hidden layers), with frame alignment.

Network (protocol.artifacts.PolicyArtifact): input x = [p, v, q, omega, t] (14) normalised as
(x - in_mean) / in_std; h1 = act(W1 x + b1); h2 = act(W2 h1 + b2); y = W3 h2 + b3;
u = out_mean + out_std * y = [F (N), tau_x, tau_y (N m)].

Frame alignment (flight_server.alignment): q and omega are replaced by q_nn and omega_nn
(the NN frame built from the current body z and the expert's body x-axis r1_mpc(t)); q_nn is
put in the hemisphere of the expert's quaternion x_mpc(t); the torques come back to the body
frame with R_match^T. p and v enter unchanged, t clamped to [0, duration] (the range the
policy was trained on) and, when the artifact carries a PhaseMap (a trajectory of identical
repeated blocks), mapped onto the first block for the network's time input only (alignment,
hemisphere and tube keep t). A residual artifact (meta.residual) takes p - p_mpc(s),
v - v_mpc(s) as inputs and returns u_mpc(s) + the network's output (before the torques go
back to the body frame), s the network's time input, x_mpc and u_mpc interpolated linearly
(protocol.nominal_rows). An anchored artifact (meta.anchored) adds K(s) (z - x_mpc(s)) to
that, z = [p, v, q, omega] the network's state input before the subtraction (13) and K the
expert's sensitivity (protocol.anchor_command). The normalisations are folded into W1, b1,
W3, b3 at load time, and every intermediate lives in a preallocated buffer, so one call
allocates nothing but its (optional) result.
"""

from __future__ import annotations

import numpy as np

from flight_server.control.alignment import Aligner
from protocol import PolicyArtifact


def _padded(n: int) -> int:
    """n rounded up to a multiple of 8."""
    return -(-n // 8) * 8


def _with_bias(w: np.ndarray, b: np.ndarray, cols: int) -> np.ndarray:
    """[w, b, 0...] (rows, cols), C-contiguous."""
    out = np.zeros((w.shape[0], cols))
    out[:, :w.shape[1]] = w
    out[:, w.shape[1]] = b
    return out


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
        # each layer's bias rides as an extra column against a constant 1 in its input, and
        # rows are zero-padded to a multiple of 8 entries (64-byte rows: the matrix-vector
        # products run ~15% faster; the padding multiplies zeros)
        w1f = w1 * inv_std[None, :]
        b1f = b1 - w1f @ np.asarray(artifact.in_mean, dtype=float)
        out_std = np.asarray(artifact.out_std, dtype=float)
        n_in, n_hid = _padded(14 + 1), _padded(n + 1)
        self._w1 = _with_bias(w1f, b1f, n_in)
        self._w2 = _with_bias(w2, b2, n_hid)
        self._w3 = _with_bias(w3 * out_std[:, None],
                              b3 * out_std + np.asarray(artifact.out_mean), n_hid)
        self._relu = artifact.activation == "relu"
        self._x = np.zeros(n_in)
        self._x[14] = 1.0
        self._h1a = np.zeros(n_hid)
        self._h2a = np.zeros(n_hid)
        self._h1a[n] = self._h2a[n] = 1.0
        self._h1 = self._h1a[:n]  # views: the activations; entry n stays 1, the rest 0
        self._h2 = self._h2a[:n]
        self._zeros = np.zeros(n)
        self._y = np.zeros(3)
        self._dt = float(artifact.dt)
        self._last = int(np.asarray(artifact.t).size) - 1
        self.duration = float(artifact.t[-1])
        self.phase = artifact.phase
        self._r1 = np.asarray(artifact.r1_mpc, dtype=float).tolist()
        self._qmpc = np.asarray(artifact.x_mpc[:, 6:10], dtype=float).tolist()
        # an artifact that is not aligned takes the body's own q (in x_mpc's hemisphere) and
        # omega and returns body torques; the alignment still runs, into its own buffers, for
        # the tube monitor's omega_nn. Otherwise the aligned q_nn and omega_nn are written
        # straight into the network input.
        self.body_inputs = not artifact.aligned
        self.aligner = (Aligner(np.zeros(4), np.zeros(3)) if self.body_inputs
                        else Aligner(self._x[6:10], self._x[10:13]))
        self.residual = bool(artifact.residual)
        self.anchored = artifact.anchored
        self._nominal = artifact.nominal_table.tolist() if self.residual else []
        self._cols = len(self._nominal[0]) if self._nominal else 0

    def _nominal_at(self, s: float) -> list[float]:
        """[p_mpc, v_mpc, u_mpc] (9,), with [x_mpc, K] (61,) when anchored, at time input s
        (protocol.nominal_rows, one row)."""
        tab = self._nominal
        last = len(tab) - 1
        sc = max(s, 0.0) / self._dt
        i = min(int(sc), last)
        if i >= last:
            return tab[last]
        a = sc - i
        r0, r1 = tab[i], tab[i + 1]
        return [r0[k] + a * (r1[k] - r0[k]) for k in range(self._cols)]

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
        al = self.aligner
        if self.body_inputs:
            r1, q_ref = self._ref_axis(t)
            al.update(q, omega, r1, q_ref)
            qw, qx, qy, qz = q.tolist() if isinstance(q, np.ndarray) else q
            sign = -1.0 if qw * q_ref[0] + qx * q_ref[1] + qy * q_ref[2] + qz * q_ref[3] < 0.0 \
                else 1.0
            x[6] = sign * qw
            x[7] = sign * qx
            x[8] = sign * qy
            x[9] = sign * qz
            x[10:13] = omega
        elif self.align:   # writes q_nn, omega_nn into x[6:13]
            r1, q_ref = self._ref_axis(t)
            al.update(q, omega, r1, q_ref)
        else:            # q_nn, omega_nn are q, omega (the aligner's buffers are x[6:13])
            x[6:10] = q
            x[10:13] = omega
        x[13] = t if self.phase is None else self.phase(t)
        nom = None
        anchor = [0.0, 0.0, 0.0]
        if self.residual:
            nom = self._nominal_at(float(x[13]))
            if self.anchored:
                d = [float(x[j]) - nom[9 + j] for j in range(13)]
                anchor = [sum(nom[22 + 13 * i + j] * d[j] for j in range(13))
                          for i in range(3)]
            x[0] -= nom[0]
            x[1] -= nom[1]
            x[2] -= nom[2]
            x[3] -= nom[3]
            x[4] -= nom[4]
            x[5] -= nom[5]
        h1, h2, y = self._h1, self._h2, self._y
        dot = np.dot
        dot(self._w1, x, h1)
        if self._relu:
            np.maximum(h1, self._zeros, out=h1)
        else:
            np.tanh(h1, h1)
        dot(self._w2, self._h1a, h2)
        if self._relu:
            np.maximum(h2, self._zeros, out=h2)
        else:
            np.tanh(h2, h2)
        dot(self._w3, self._h2a, y)
        f, tx, ty = y.tolist()
        if nom is not None:
            f += nom[6] + anchor[0]
            tx += nom[7] + anchor[1]
            ty += nom[8] + anchor[2]
        if self.align and not self.body_inputs:
            tx, ty = al.torque_to_body(tx, ty)
        if out is None:
            return np.array((f, tx, ty))
        out[0] = f
        out[1] = tx
        out[2] = ty
        return out
