"""Compiled (numba) kernel of the policy: reference axis, frame alignment and the MLP.

The same equations as the NumPy reference (flight_server.control.policy, .alignment) in one
call. Results agree with the reference to round-off (tests/flight_server/test_compiled.py
holds 1e-10 relative): the matrix-vector sums run in another order, and tanh is evaluated as
`tanh_inplace` below (within a few ulp of NumPy's) so that it vectorises.

Layouts (float64, C-contiguous), built by flight_server.control.compiled:
- weights (2 n + 3, width): rows 0..n-1 the folded first layer [W1 / s, b1', 0] (16 columns
  used), rows n..2n-1 [W2, b2, 0...], rows 2n..2n+2 [W3 s_out, b3', 0...]; width >= 16 and
  >= the padded hidden size npad.
- buf (16 + 2 npad,): the network input x (16; x[14] = 1), then the two hidden layers, each
  with a constant 1 at index n (the bias column).
- table (T, 7): per sample of the artifact, r1_mpc (3) and the expert quaternion (4).
- nn (9,): the aligned q_nn (4), omega_nn (3, rad/s) and (cos, sin) of the yaw correction.

`warm()` compiles every kernel for the types the runtime passes (`cache=True`: numba's cache
beside this module, else the user's cache), so nothing compiles in flight.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

DEGENERATE_SIN = 1e-6
"""As flight_server.control.alignment.DEGENERATE_SIN (the kernel cannot import it at run time)."""
MODE_ALIGN, MODE_BODY, MODE_NONE = 0, 1, 2
"""Inputs of the network: aligned (q_nn, omega_nn; torques rotated back), the body's own q
(in the expert's hemisphere) and omega, or q and omega unchanged without alignment."""
_jit = njit(cache=True, nogil=True, error_model="numpy", boundscheck=False)
# the sums may be reassociated (vectorised); no NaN or inf assumption is made
_fast = njit(cache=True, nogil=True, error_model="numpy", boundscheck=False,
             fastmath={"reassoc", "contract"})


@_fast
def tanh_inplace(h: np.ndarray, n: int) -> None:
    """h[:n] = tanh(h[:n]), within 1e-15 relative of NumPy's, branch-free (vectorises).

    tanh|x| = -m / (2 + m) with m = expm1(-2|x|): expm1 of t / 4096 by its Taylor series
    (|t| / 4096 <= 0.01, error < 1e-21), then doubled 12 times with
    expm1(2a) = expm1(a) (expm1(a) + 2), which keeps the relative error at a few ulp.
    |x| is capped at 20, where tanh is 1 in float64; NaN stays NaN.
    """
    for i in range(n):
        v = h[i]
        a = -v if v < 0.0 else v
        a = 20.0 if a > 20.0 else a
        t = a * (-2.0 / 4096.0)
        e = t * (1.0 + t * (0.5 + t * (1.0 / 6.0 + t * (1.0 / 24.0 + t * (
            1.0 / 120.0 + t * (1.0 / 720.0 + t * (1.0 / 5040.0 + t * (1.0 / 40320.0))))))))
        e = e * (e + 2.0)
        e = e * (e + 2.0)
        e = e * (e + 2.0)
        e = e * (e + 2.0)
        e = e * (e + 2.0)
        e = e * (e + 2.0)
        e = e * (e + 2.0)
        e = e * (e + 2.0)
        e = e * (e + 2.0)
        e = e * (e + 2.0)
        e = e * (e + 2.0)
        e = e * (e + 2.0)
        r = e / (2.0 + e)
        h[i] = r if v < 0.0 else -r


@_fast
def matvec(w: np.ndarray, row0: int, rows: int, src: np.ndarray, cols: int,
           dst: np.ndarray) -> None:
    """dst[:rows] = w[row0:row0 + rows, :cols] @ src[:cols], four rows per pass (one read of
    src for four rows)."""
    i = 0
    while i + 4 <= rows:
        r0, r1, r2, r3 = w[row0 + i], w[row0 + i + 1], w[row0 + i + 2], w[row0 + i + 3]
        s0 = s1 = s2 = s3 = 0.0
        for j in range(cols):
            x = src[j]
            s0 += r0[j] * x
            s1 += r1[j] * x
            s2 += r2[j] * x
            s3 += r3[j] * x
        dst[i], dst[i + 1], dst[i + 2], dst[i + 3] = s0, s1, s2, s3
        i += 4
    while i < rows:
        r = w[row0 + i]
        s = 0.0
        for j in range(cols):
            s += r[j] * src[j]
        dst[i] = s
        i += 1


@_fast
def mlp(weights: np.ndarray, buf: np.ndarray, n: int, npad: int, relu: bool,
        y: np.ndarray) -> None:
    """y (3,) = the network of x = buf[0:16] (layouts in the module docstring)."""
    h1 = buf[16:16 + npad]
    h2 = buf[16 + npad:16 + 2 * npad]
    matvec(weights, 0, n, buf, 16, h1)
    if relu:
        for i in range(n):
            h1[i] = h1[i] if h1[i] > 0.0 else 0.0
    else:
        tanh_inplace(h1, n)
    matvec(weights, n, n, h1, npad, h2)
    if relu:
        for i in range(n):
            h2[i] = h2[i] if h2[i] > 0.0 else 0.0
    else:
        tanh_inplace(h2, n)
    matvec(weights, 2 * n, 3, h2, npad, y)


@_jit
def policy(weights: np.ndarray, buf: np.ndarray, table: np.ndarray, nn: np.ndarray,
           p: np.ndarray, v: np.ndarray, q: np.ndarray, omega: np.ndarray, t: float,
           t_net: float, dt: float, n: int, npad: int, relu: bool, mode: int,
           nom: np.ndarray, residual: bool, out: np.ndarray) -> None:
    """`PolicyRuntime.__call__`: u = [F, tau_x, tau_y] into out (3,) for p, v (m, m/s,
    world), q (4,), omega (3,) rad/s body at the clamped trajectory time t (s); t_net is
    the network's time input (t, or its PhaseMap image); with `residual` the network is
    taken about nom (T, 9) = [p_mpc, v_mpc, u_mpc] at t_net (protocol.nominal_rows), and
    about the tangential predictor u_mpc + K (z - x_mpc) when nom has the anchored table's
    61 columns [p, v, u, x_mpc, K] (protocol.anchor_command)."""
    for k in range(3):
        buf[k] = p[k]
        buf[3 + k] = v[k]
    w, x, y, z = q[0], q[1], q[2], q[3]
    wx, wy, wz = omega[0], omega[1], omega[2]
    e0, e1, e2, e3 = 1.0, 0.0, 0.0, 0.0
    if mode == MODE_NONE:
        c, s = 1.0, 0.0
        for k in range(4):
            nn[k] = q[k]
        nn[4], nn[5], nn[6] = wx, wy, wz
    else:
        # reference axis r1_mpc(t) (linear) and the expert quaternion nearest to t
        last = table.shape[0] - 1
        sc = t / dt
        i = int(sc)
        if i >= last:
            r0, r1, r2 = table[last, 0], table[last, 1], table[last, 2]
            j = last
        else:
            a = sc - i
            r0 = table[i, 0] + a * (table[i + 1, 0] - table[i, 0])
            r1 = table[i, 1] + a * (table[i + 1, 1] - table[i, 1])
            r2 = table[i, 2] + a * (table[i + 1, 2] - table[i, 2])
            j = i + 1 if a >= 0.5 else i
        e0, e1, e2, e3 = table[j, 3], table[j, 4], table[j, 5], table[j, 6]
        # alignment (Aligner.update)
        bx = ((1 - 2 * (y * y + z * z)) * r0 + 2 * (x * y + w * z) * r1
              + 2 * (x * z - w * y) * r2)
        by = (2 * (x * y - w * z) * r0 + (1 - 2 * (x * x + z * z)) * r1
              + 2 * (y * z + w * x) * r2)
        hn = math.hypot(bx, by)
        if hn > DEGENERATE_SIN:
            c, s = bx / hn, by / hn
        else:
            c, s = 1.0, 0.0
        hw = 1.0 + c
        hh = math.hypot(hw, s)
        if hh < 1e-12:
            hw, hz = 0.0, 1.0
        else:
            hw, hz = hw / hh, s / hh
        qw = w * hw - z * hz
        qx = x * hw + y * hz
        qy = y * hw - x * hz
        qz = z * hw + w * hz
        if qw * e0 + qx * e1 + qy * e2 + qz * e3 < 0.0:
            qw, qx, qy, qz = -qw, -qx, -qy, -qz
        nn[0], nn[1], nn[2], nn[3] = qw, qx, qy, qz
        nn[4] = c * wx + s * wy
        nn[5] = -s * wx + c * wy
        nn[6] = wz
    nn[7], nn[8] = c, s
    if mode == MODE_BODY:
        sign = -1.0 if w * e0 + x * e1 + y * e2 + z * e3 < 0.0 else 1.0
        buf[6], buf[7], buf[8], buf[9] = sign * w, sign * x, sign * y, sign * z
        buf[10], buf[11], buf[12] = wx, wy, wz
    else:
        for k in range(7):
            buf[6 + k] = nn[k]
    buf[13] = t_net
    if residual:
        lastn = nom.shape[0] - 1
        sn = max(t_net, 0.0) / dt
        i = min(int(sn), lastn)
        a = 0.0 if i >= lastn else sn - i
        i2 = i if i >= lastn else i + 1
        a0, a1, a2 = 0.0, 0.0, 0.0
        if nom.shape[1] >= 61:
            for j in range(13):
                d = buf[j] - (nom[i, 9 + j] + a * (nom[i2, 9 + j] - nom[i, 9 + j]))
                c0 = 22 + j
                a0 += (nom[i, c0] + a * (nom[i2, c0] - nom[i, c0])) * d
                a1 += (nom[i, c0 + 13] + a * (nom[i2, c0 + 13] - nom[i, c0 + 13])) * d
                a2 += (nom[i, c0 + 26] + a * (nom[i2, c0 + 26] - nom[i, c0 + 26])) * d
        for k in range(6):
            buf[k] -= nom[i, k] + a * (nom[i2, k] - nom[i, k])
        mlp(weights, buf, n, npad, relu, out)
        for k in range(3):
            out[k] += nom[i, 6 + k] + a * (nom[i2, 6 + k] - nom[i, 6 + k])
        out[0] += a0
        out[1] += a1
        out[2] += a2
    else:
        mlp(weights, buf, n, npad, relu, out)
    if mode == MODE_ALIGN:
        tx, ty = out[1], out[2]
        out[1] = c * tx - s * ty
        out[2] = s * tx + c * ty


KERNELS = (policy, mlp, matvec, tanh_inplace)
"""The dispatchers of this module (their signatures must not grow in flight)."""


def warm() -> None:
    """Compile (or load from the cache) every kernel for the types the runtime passes."""
    n, npad = 8, 16
    weights = np.zeros((2 * n + 3, 16))
    buf = np.zeros(16 + 2 * npad)
    table = np.zeros((2, 7))
    table[:, 3] = 1.0
    q = np.array([1.0, 0.0, 0.0, 0.0])
    nom = np.zeros((2, 9))
    for relu in (False, True):
        for residual in (False, True):
            policy(weights, buf, table, np.zeros(9), np.zeros(3), np.zeros(3), q, np.zeros(3),
                   0.0, 0.0, 0.01, n, npad, relu, MODE_ALIGN, nom, residual, np.zeros(3))
