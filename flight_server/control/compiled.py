"""The control chain on the compiled kernels (flight_server.control.kernels, .chain_kernels).

`CompiledPolicyRuntime` is `PolicyRuntime` (the NumPy reference) with its call, reference
axis, frame alignment and MLP in one numba call; the weights are folded and padded by the
reference's constructor and packed here into the kernel's layouts.
`CompiledReferenceTrack`, `CompiledGeometricController`, `CompiledTubeMonitor` and
`CompiledAllocator` are the reference track, the geometric controller, the tube monitor and
the amplitude allocator with their arithmetic in one kernel call each (their state and
reports stay the reference's).
Construction compiles or loads the kernels (`warm`), so the first tick does not compile.
numba is imported on construction, not by importing this module, so the NumPy reference
never loads it.
"""

from __future__ import annotations

from collections.abc import Sequence
from types import ModuleType

import numpy as np

from flight_server.control.amplitudes import AmplitudeAllocator
from flight_server.control.controller import GeometricConfig, GeometricController, StateLike
from flight_server.control.monitor import TubeConfig, TubeMonitor, TubeStatus
from flight_server.control.policy import PolicyRuntime
from flight_server.control.reference import ReferenceTrack
from protocol import PolicyArtifact, ReferenceArtifact
from robot_model import ActuatorBank, RobotParams


def load_kernels() -> ModuleType:
    """The policy kernels module, every kernel compiled (or loaded from numba's cache)."""
    from flight_server.control import kernels  # start-up: numba loads only when compiled
    kernels.warm()
    return kernels


def load_chain_kernels() -> ModuleType:
    """The chain kernels module, every kernel compiled (or loaded from numba's cache)."""
    from flight_server.control import chain_kernels  # start-up: numba only when compiled
    chain_kernels.warm()
    return chain_kernels


class CompiledPolicyRuntime(PolicyRuntime):
    """`PolicyRuntime` on the compiled kernel; the same call and results to round-off.

    `q_nn` and `omega_nn` are live views of the kernel's alignment buffer.
    """

    def __init__(self, artifact: PolicyArtifact, *, align: bool = True) -> None:
        super().__init__(artifact, align=align)
        k = self._k = load_kernels()
        n = self.hidden
        npad = self._w2.shape[1]
        width = max(16, npad)
        w = np.zeros((2 * n + 3, width))
        w[0:n, 0:self._w1.shape[1]] = self._w1
        w[n:2 * n, 0:npad] = self._w2
        w[2 * n:, 0:npad] = self._w3
        self._weights = w
        self._npad = npad
        buf = np.zeros(16 + 2 * npad)
        buf[14] = 1.0
        buf[16 + n] = 1.0
        buf[16 + npad + n] = 1.0
        self._buf = buf
        self._table = np.ascontiguousarray(np.concatenate(
            (np.asarray(artifact.r1_mpc, dtype=float),
             np.asarray(artifact.x_mpc[:, 6:10], dtype=float)), axis=1))
        self._nn = np.zeros(9)
        self._nn[0] = 1.0
        self._mode = (k.MODE_BODY if self.body_inputs
                      else k.MODE_ALIGN if self.align else k.MODE_NONE)
        self._policy = k.policy
        self._out3 = np.zeros(3)
        self._nom = (np.ascontiguousarray(artifact.nominal_table) if self.residual
                     else np.zeros((2, 9)))

    @property
    def q_nn(self) -> np.ndarray:
        """Aligned quaternion of the last call (4,) (a live buffer)."""
        return self._nn[0:4]

    @property
    def omega_nn(self) -> np.ndarray:
        """Aligned body rates of the last call (3,), rad/s (a live buffer; the tube uses it)."""
        return self._nn[4:7]

    def __call__(self, p: np.ndarray, v: np.ndarray, q: np.ndarray, omega: np.ndarray,
                 t: float, out: np.ndarray | None = None) -> np.ndarray:
        """u = [F, tau_x, tau_y] (3,), as `PolicyRuntime.__call__`."""
        t = min(max(float(t), 0.0), self.duration)
        t_net = t if self.phase is None else float(self.phase(t))
        dst = self._out3 if out is None else out
        self._policy(self._weights, self._buf, self._table, self._nn, p, v, q, omega, t,
                     t_net, self._dt, self.hidden, self._npad, self._relu, self._mode,
                     self._nom, self.residual, dst)
        return dst.copy() if out is None else out


class CompiledGeometricController(GeometricController):
    """`GeometricController` with `track` and `recover` in one kernel call each."""

    def __init__(self, cfg: GeometricConfig, robot: RobotParams, f_max: np.ndarray) -> None:
        super().__init__(cfg, robot, f_max)
        k = self._k = load_chain_kernels()
        geo = np.zeros(32)
        geo[0:15] = (cfg.kp_xy, cfg.kp_z, cfg.kv_xy, cfg.kv_z, cfg.ki_xy, cfg.ki_z, cfg.i_max,
                     cfg.i_err_max, cfg.a_fb_max, cfg.k_att, cfg.k_rate, cfg.rate_fb_max,
                     cfg.f_small, cfg.k_vz, cfg.upright_cos)
        geo[15:24] = (self._m, self._g, self._ctra, self._crot, self._ixx, self._iyy,
                      self._izz, self._arm_x, self._arm_y)
        geo[24:28] = self._f_lim
        self._geo = geo
        self._integ = np.zeros(3)
        self._track, self._recover = k.track, k.recover

    def reset(self) -> None:
        super().reset()
        if hasattr(self, "_integ"):
            self._integ[:] = 0.0

    def recover(self, est: StateLike, dt: float) -> np.ndarray:
        """`GeometricController.recover`: u (3,) (a new array)."""
        u = np.empty(3)
        self.tilt, self.saturated = self._recover(self._geo, est.q, est.omega,
                                                  float(est.v[2]), u)
        self.b3d[:] = (0.0, 0.0, 1.0)
        return u

    def track(self, est: StateLike, x_ref: np.ndarray, u_ref: np.ndarray,
              dt: float) -> np.ndarray:
        """`GeometricController.track`: u (3,) (a new array)."""
        u = np.empty(3)
        self.tilt, self.saturated = self._track(self._geo, est.p, est.v, est.q, est.omega,
                                                x_ref, u_ref, float(dt), self._integ, u,
                                                self.b3d)
        self._i[:] = self._integ.tolist()
        return u


class CompiledTubeMonitor(TubeMonitor):
    """`TubeMonitor` with the distances to the tube in one kernel call."""

    def __init__(self, cfg: TubeConfig, t: np.ndarray, xp_mpc: np.ndarray,
                 dxp: np.ndarray) -> None:
        super().__init__(cfg, t, xp_mpc, dxp)
        self._dist = load_chain_kernels().tube_distance
        self._inv_half_c = np.ascontiguousarray(self._inv_half, dtype=float)

    def update(self, t_traj: float, p: np.ndarray, v: np.ndarray, q: np.ndarray,
               omega_nn: np.ndarray, now: float) -> TubeStatus:
        """`TubeMonitor.update`."""
        d = self._d
        cfg = self.cfg
        worst, self._lifted = self._dist(float(t_traj), p, v, q, omega_nn, self._xp,
                                         self._inv_half_c, self._t0, self._dt,
                                         cfg.min_height, cfg.wait_liftoff, self._lifted, d)
        return self._status(worst, d, now)


class CompiledAllocator(AmplitudeAllocator):
    """`AmplitudeAllocator` with the allocation and the four f2v maps in one kernel call."""

    def __init__(self, bank: ActuatorBank, robot: RobotParams, *,
                 torque_priority: bool = True) -> None:
        super().__init__(bank, robot, torque_priority=torque_priority)
        self._alloc = load_chain_kernels().allocate
        maps = bank.maps
        n_max = max([2] + [len(m._ft) for m in maps])
        amp = np.zeros((4, 5))
        tables = np.zeros((4, 2, n_max))
        for k, m in enumerate(maps):
            if m.kind == "quadratic":
                amp[k, 0:4] = (0.0, float(m.v0), 1.0 / float(m.gain), float(m.v_max))
            else:
                n = len(m._ft)
                amp[k, 0], amp[k, 3], amp[k, 4] = 1.0, float(m.v_max), n
                tables[k, 0, :n] = np.asarray(m._ft, dtype=float)
                tables[k, 1, :n] = np.asarray(m._vt, dtype=float)
        self._amp, self._tables = amp, tables
        self._fm = np.array(self._fmax, dtype=float)

    def __call__(self, u: np.ndarray, tau_ext: np.ndarray | Sequence[float] | None = None,
                 out: np.ndarray | None = None) -> np.ndarray:
        """`AmplitudeAllocator.__call__`."""
        tx_ext = ty_ext = 0.0
        if tau_ext is not None:
            tx_ext, ty_ext = float(tau_ext[0]), float(tau_ext[1])
        bits = self._alloc(u, tx_ext, ty_ext, self._ax, self._ay, self._fm,
                           self.torque_priority, self._amp, self._tables, self.forces,
                           self.volts)
        self.saturated = bits & 15
        self.raised = bool(bits & 16)
        self.lowered = bool(bits & 32)
        if out is None:
            return self.volts.copy()
        out[:] = self.volts
        return out


class CompiledReferenceTrack(ReferenceTrack):
    """`ReferenceTrack` with `sample` in one kernel call."""

    def __init__(self, artifact: ReferenceArtifact, robot: RobotParams | None = None) -> None:
        super().__init__(artifact, robot)
        self._sample = load_chain_kernels().reference_sample

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`ReferenceTrack.sample`: (x_ref (13,), u_ref (3,), a_ref (3,)), new arrays."""
        r = np.empty(19)
        self._sample(self._xua, self._dt, float(t), r)
        return r[0:13], r[13:16], r[16:19]
