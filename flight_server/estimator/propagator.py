"""Vectorised propagation of the UKF's error-state sigma points over one step.

The sigma points are [p, e, v, omega, tau_ext] (15, N), e the MRP w.r.t. a reference
quaternion. Each is converted to a quaternion, propagated through the dynamics with tau_ext
(robot_model.dynamics, eq. 1-4 with tau_ext added to the torque) and re-expressed as MRPs
w.r.t. the propagated central point.

Sigma-point integrator, one step of dt <= 2 ms, inputs held:
    omega' = omega + dt/2 (f(omega) + f(omega + dt f(omega)))   (Heun; torque part exact)
    q'     = q ⊗ exp(dt (omega + omega') / 2)                     (exact exponential)
    v'     = v + dt (F/m (bz(q) + bz(q')) / 2 - g e3 + a_ext - c/m (v + v') / 2)
    p'     = p + dt (v + v') / 2
Every part is second order; the thrust direction is averaged over the step. Against RK4 at
10 us, one 1 ms step in a 2000 deg/s flip at 1.6 m g with near-full torque errs by ~4e-8 m,
~3e-6 m/s, ~5e-6 rad and ~1e-4 rad/s (tests hold these bounds): 25-1500 times below the
per-step process noise (sqrt(Q dt): 3e-6 m, 4.5e-3 m/s, 1.3e-4 rad, 0.07 rad/s), at about
half the cost of RK4's four derivative evaluations over 31 points.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from flight_server.estimator.config import EE, EW, N_ERR, N_SIGMA
from flight_server.estimator.tensors import _CONJ, LEFT, QPROD, RBZ
from robot_model import RobotParams, quat_mul1

# workspace rows of SigmaPropagator (one (40, N) array; every block a contiguous row range)
_WS_ONE = 15          # constant 1
_WS_AW = 16           # |omega| (3)
_WS_PR1 = 19          # products at omega: omega_k |omega_k| (3), omega_{k+1} omega_{k+2} (3)
_WS_WM = 25           # Heun midpoint omega + dt f(omega) (3)
_WS_AWM = 28          # |midpoint| (3)
_WS_PR2 = 31          # products at the midpoint (6)
_WS_BZ = 37           # R(q_ref) (bz(dq) + bz(dq')) (3)
_WS_ROWS = 40


class SigmaPropagator:
    """Propagate error-state sigma points (15, N) over one step; preallocated buffers.

    `run(sig, q_ref, u, dt, supported)` reads sig (MRPs w.r.t. q_ref), writes the propagated
    points into `self.out` with MRPs w.r.t. the propagated central point (column 0), and
    returns that quaternion (4,). u = [F, tau_x, tau_y]. `supported`: ground holds the robot
    (translational acceleration zero).

    Implementation: NumPy's cost here is per call (~1 us), not per flop, so the step is a
    few whole-block operations on one workspace `ws` (40, N) whose rows hold the sigma
    points [p, e, v, omega, tau_ext], a row of ones and the nonlinear terms (|omega|, the
    drag and gyroscopic products at omega and at the Heun midpoint, the averaged thrust
    direction). Every linear combination of them (the midpoint, the rotation vector, and
    p', v', omega', tau_ext' of the output) is one matrix product with coefficient matrices
    that depend on dt, u and the external acceleration only (filled per call from 16
    scalars). Same equations as the module docstring; results agree with a term-by-term
    evaluation to round-off.
    """

    def __init__(self, robot: RobotParams, n_points: int = N_SIGMA) -> None:
        n = self.n = n_points
        ixx, iyy, izz = (float(v) for v in robot.inertia)
        inv_i = (1.0 / ixx, 1.0 / iyy, 1.0 / izz)
        c_rot = float(robot.drag_rotational)
        drag_i = tuple(c_rot * a for a in inv_i)
        # (omega x I omega)_k / I_k = gyro_k * (omega_{k+1} omega_{k+2})
        gyro_i = ((izz - iyy) / ixx, (ixx - izz) / iyy, (iyy - ixx) / izz)
        self.c_tra_m = float(robot.drag_translational) / float(robot.mass)
        self.inv_mass = 1.0 / float(robot.mass)
        self.g = float(robot.gravity)
        ws = self.ws = np.zeros((_WS_ROWS, n))
        ws[_WS_ONE] = 1.0
        self.out = np.zeros((N_ERR, n))
        self._sig = ws[0:N_ERR]
        self._e = ws[EE]
        self._aw = ws[_WS_AW:_WS_AW + 3]
        self._pr1 = ws[_WS_PR1:_WS_PR1 + 6]
        self._wm = ws[_WS_WM:_WS_WM + 3]
        self._awm = ws[_WS_AWM:_WS_AWM + 3]
        self._pr2 = ws[_WS_PR2:_WS_PR2 + 6]
        self._bz = ws[_WS_BZ:_WS_BZ + 3]
        self._w = ws[EW]
        self._blk_mid = ws[9:_WS_PR1 + 6]      # [omega, tau_ext, 1, |omega|, products]
        self._blk_rot = ws[9:_WS_PR2 + 6]      # ... and the midpoint's
        # factor pairs gathered from ws: the products' left (6) and right (6) factors
        self._idx1 = np.array([9, 10, 11, 10, 11, 9, 16, 17, 18, 11, 9, 10], dtype=np.intp)
        self._idx2 = np.array([25, 26, 27, 26, 27, 25, 28, 29, 30, 27, 25, 26], dtype=np.intp)
        self._fac = np.empty((12, n))
        self._fa, self._fb = self._fac[:6], self._fac[6:]
        # quaternions: [dq (4), dq' (4)], their products, the rotation half-vector, exp
        self._q8 = np.zeros((2, 4, n))
        self._dq, self._dq1 = self._q8[0], self._q8[1]
        self._q32 = np.empty((2, 4, 4, n))
        self._q32_a, self._q32_b = self._q8[:, :, None, :], self._q8[:, None, :, :]
        self._q32_f = self._q32.reshape(32, n)
        self._q16 = np.empty((4, 4, n))
        self._q16_f = self._q16.reshape(16, n)
        self._ex = np.empty((4, n))
        self._dq_b, self._ex_b = self._dq[:, None, :], self._ex[None, :, :]
        self._hv = np.empty((3, n))
        self._rel = np.empty((4, n))
        self._t3 = np.empty((3, n))
        self._r_a, self._r_b = np.empty(n), np.empty(n)
        self._r_h = np.empty(n)
        self._ones_n = np.ones(n)
        self._twos_n = np.full(n, 2.0)
        self._tiny_n = np.full(n, 1e-300)
        self._ones3 = np.ones(3)
        self._qq = np.empty((4, 4))
        self._qq_f = self._qq.reshape(16)
        self._rb2 = np.empty((3, 32))
        self._rb2_f = self._rb2.reshape(96)
        # coefficient matrices, views into one flat buffer; entries that change per call
        # are filled from 16 scalars k (see `_coefficients`) as flat[idx] = k @ basis
        sizes = (3 * 16, 3 * 28, N_ERR * _WS_ROWS)
        self._flat = np.zeros(sum(sizes))
        self._m_mid = self._flat[:sizes[0]].reshape(3, 16)        # cols: ws rows 9..24
        self._m_rot = self._flat[sizes[0]:sizes[0] + sizes[1]].reshape(3, 28)  # 9..36
        self._m_out = self._flat[sizes[0] + sizes[1]:].reshape(N_ERR, _WS_ROWS)
        entries: list[tuple[int, int, int, int, float]] = []   # (matrix, row, col, k, base)
        for i in range(3):
            self._m_mid[i, i] = 1.0
            self._m_out[i, i] = 1.0                 # p' = p + ...
            self._m_out[9 + i, 9 + i] = 1.0         # omega' = omega + ...
            self._m_out[12 + i, 12 + i] = 1.0       # tau_ext' = tau_ext
            # midpoint: omega + dt (I^-1 (tau_ext + tau_u) - drag - gyro)
            entries += [(0, i, 3 + i, 0, inv_i[i]), (0, i, 10 + i, 0, -drag_i[i]),
                        (0, i, 13 + i, 0, -gyro_i[i])]
            # half rotation vector dt/4 (omega + omega')
            #   = dt/2 omega + dt^2/4 drive + dt^2/8 (f(omega) + f(mid))
            entries += [(1, i, i, 0, 0.5), (1, i, 3 + i, 3, 0.25 * inv_i[i]),
                        (1, i, 10 + i, 3, -0.125 * drag_i[i]),
                        (1, i, 13 + i, 3, -0.125 * gyro_i[i]),
                        (1, i, 22 + i, 3, -0.125 * drag_i[i]),
                        (1, i, 25 + i, 3, -0.125 * gyro_i[i])]
            # omega' = omega + dt drive + dt/2 (f + f_mid)
            entries += [(2, 9 + i, 12 + i, 0, inv_i[i]),
                        (2, 9 + i, _WS_PR1 + i, 0, -0.5 * drag_i[i]),
                        (2, 9 + i, _WS_PR1 + 3 + i, 0, -0.5 * gyro_i[i]),
                        (2, 9 + i, _WS_PR2 + i, 0, -0.5 * drag_i[i]),
                        (2, 9 + i, _WS_PR2 + 3 + i, 0, -0.5 * gyro_i[i])]
            # v' = alpha v + k_F bz + gz e3;  p' = p + dt/2 (1 + alpha) v + dt/2 (k_F bz + gz e3)
            entries += [(2, 6 + i, 6 + i, 7, 1.0), (2, 6 + i, _WS_BZ + i, 8, 1.0),
                        (2, i, 6 + i, 6, 1.0), (2, i, _WS_BZ + i, 9, 1.0)]
        for j, k_dt, k_dt2 in ((0, 1, 4), (1, 2, 5)):   # the commanded torques (x, y)
            entries += [(0, j, 6, k_dt, inv_i[j]), (1, j, 6, k_dt2, 0.25 * inv_i[j]),
                        (2, 9 + j, _WS_ONE, k_dt, inv_i[j])]
        for i in range(3):   # gravity and the external-force acceleration (world)
            entries += [(2, 6 + i, _WS_ONE, 10 + i, 1.0), (2, i, _WS_ONE, 13 + i, 1.0)]
        offsets = (0, sizes[0], sizes[0] + sizes[1])
        cols = (16, 28, _WS_ROWS)
        self._idx = np.array([offsets[m] + r * cols[m] + c for m, r, c, _, _ in entries],
                             dtype=np.intp)
        basis = np.zeros((16, len(entries)))
        for j, (_, _, _, k, base) in enumerate(entries):
            basis[k, j] = base
        self._basis = basis
        # kron(q_ref, q_ref) @ RBZ2 = [R(q_ref) BZ, R(q_ref) BZ] (3, 32)
        rbz = RBZ.reshape(16, 3, 16)
        self._rbz2 = np.ascontiguousarray(np.concatenate((rbz, rbz), axis=2).reshape(16, 96))
        self._leftc = np.ascontiguousarray(_CONJ[:, None] * LEFT)  # L(conj(a)) = a @ leftc

    def _coefficients(self, u: np.ndarray | Sequence[float], dt: float,
                      supported: bool, acc: Sequence[float] | None) -> None:
        f, tx, ty = u.tolist() if isinstance(u, np.ndarray) else (float(v) for v in u)
        h = 0.5 * dt * self.c_tra_m
        beta = 1.0 / (1.0 + h)
        alpha = (1.0 - h) * beta
        dt2 = dt * dt
        if supported:
            k_f = gx = gy = gz = 0.0
        else:
            k_f = 0.5 * f * self.inv_mass * beta * dt
            bd = beta * dt
            ax, ay, az = (0.0, 0.0, 0.0) if acc is None else acc
            gx, gy, gz = bd * ax, bd * ay, bd * (az - self.g)
        hd = 0.5 * dt
        k = np.array((dt, dt * tx, dt * ty, dt2, dt2 * tx, dt2 * ty, hd * (1.0 + alpha), alpha,
                      k_f, hd * k_f, gx, gy, gz, hd * gx, hd * gy, hd * gz))
        self._flat[self._idx] = np.dot(k, self._basis)

    def run(self, sig: np.ndarray, q_ref: np.ndarray, u: np.ndarray, dt: float,
            supported: bool = False, acc: Sequence[float] | None = None) -> np.ndarray:
        np.copyto(self._sig, sig)
        qw, qx, qy, qz = self.propagate(q_ref, u, dt, supported, acc)
        return np.array([qw, qx, qy, qz])

    def propagate(self, q_ref: np.ndarray, u: np.ndarray | Sequence[float], dt: float,
                  supported: bool = False, acc: Sequence[float] | None = None
                  ) -> tuple[float, float, float, float]:
        """`run` on the points already in `ws[0:15]`; returns the new central quaternion.
        acc: a known external acceleration (3,) m/s^2, world (the external-force estimate
        over the mass), added to every point's; None for none."""
        self._coefficients(u, dt, supported, acc)
        ws = self.ws
        mul = np.multiply
        dot = np.dot
        # attitude of each point relative to q_ref: dq = quat(e) = [1 - |e|^2, 2 e] / (1 + |e|^2)
        e = self._e
        t3 = self._t3
        ra, rb = self._r_a, self._r_b
        dq = self._dq
        mul(e, e, t3)
        dot(self._ones3, t3, ra)
        np.add(ra, self._ones_n, ra)
        np.divide(self._twos_n, ra, rb)
        np.subtract(rb, self._ones_n, dq[0])
        mul(e, rb, dq[1:4])
        # rates, Heun: products at omega, the midpoint, products there
        np.abs(self._w, self._aw)
        ws.take(self._idx1, 0, self._fac, "clip")
        mul(self._fa, self._fb, self._pr1)
        dot(self._m_mid, self._blk_mid, self._wm)
        np.abs(self._wm, self._awm)
        ws.take(self._idx2, 0, self._fac, "clip")
        mul(self._fa, self._fb, self._pr2)
        # attitude: dq' = dq ⊗ exp(dt (omega + omega') / 2), exact exponential of the half
        # rotation vector hv = dt (omega + omega') / 4: [cos |hv|, hv sin |hv| / |hv|]
        hv = self._hv
        dot(self._m_rot, self._blk_rot, hv)
        mul(hv, hv, t3)
        dot(self._ones3, t3, ra)
        np.maximum(ra, self._tiny_n, out=ra)
        np.sqrt(ra, ra)
        ex = self._ex
        np.cos(ra, ex[0])
        np.sin(ra, rb)
        np.divide(rb, ra, rb)
        mul(hv, rb, ex[1:4])
        mul(self._dq_b, self._ex_b, self._q16)
        dot(QPROD, self._q16_f, self._dq1)
        # thrust direction averaged over the step, in the world: R(q_ref) (bz(dq) + bz(dq'))
        if supported:
            self._bz.fill(0.0)
        else:
            mul(self._q32_a, self._q32_b, self._q32)
            mul(q_ref[:, None], q_ref, self._qq)
            dot(self._qq_f, self._rbz2, self._rb2_f)
            dot(self._rb2, self._q32_f, self._bz)
        out = self.out
        dot(self._m_out, ws, out)
        # re-centre on the propagated central point: e' = mrp(dq'_0^-1 ⊗ dq')
        c0 = self._dq1[:, 0]
        rel = self._rel
        dot(dot(c0, self._leftc).reshape(4, 4), self._dq1, rel)
        np.copysign(self._ones_n, rel[0], rb)
        np.add(rb, rel[0], rb)
        np.divide(rel[1:4], rb, out[EE])
        qn = quat_mul1(q_ref.tolist(), c0.tolist())
        s = 1.0 / math.sqrt(qn[0] * qn[0] + qn[1] * qn[1] + qn[2] * qn[2] + qn[3] * qn[3])
        return qn[0] * s, qn[1] * s, qn[2] * s, qn[3] * s
