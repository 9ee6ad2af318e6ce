"""The exported C policy in the flight server's policy slot, through ctypes.

`CPolicy(lib, artifact, variant)` calls policy_f32 or policy_q15 of an export's host build
(`make -C DIR lib`: build/host/libpolicy.so) with the call of
flight_server.control.PolicyRuntime: u = policy(p, v, q, omega, t, out) and `omega_nn` for the
tube monitor, so a lockstep flight (hil.evaluate.fly, controller=) flies the code an MCU
would run. The q15 variant gets its inputs rounded to the formats of firmware/policy/policy.h.
"""

from __future__ import annotations

import ctypes
from pathlib import Path
from typing import Any

import numpy as np

from protocol import PolicyArtifact
from rtmpc.embedded.quantize import Q_OMEGA, Q_P, Q_QUAT

VARIANTS = ("f32", "q15")


class CPolicy:
    """A policy slot backed by the exported C (variant "f32" or "q15")."""

    def __init__(self, lib: Path, artifact: PolicyArtifact, variant: str = "f32") -> None:
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        self.name = artifact.name
        self.variant = variant
        self.duration = float(artifact.t[-1])
        self._lib = ctypes.CDLL(str(lib))
        self.omega_nn = np.zeros(3)
        self._x: ctypes.Array[Any]
        self._u: ctypes.Array[Any]
        self._w: ctypes.Array[Any]
        if variant == "f32":
            self._x = (ctypes.c_float * 14)()
            self._u = (ctypes.c_float * 3)()
            self._w = (ctypes.c_float * 3)()
            self._fn = self._lib.policy_f32
        else:
            self._x = (ctypes.c_int32 * 14)()
            self._u = (ctypes.c_int32 * 3)()
            self._w = (ctypes.c_int32 * 3)()
            self._fn = self._lib.policy_q15
            q_u = (ctypes.c_int8 * 3).in_dll(self._lib, "policy_q_u")
            self._u_scale = [2.0 ** -int(q_u[k]) for k in range(3)]
        self._fn.restype = None
        self._scales = [2.0**Q_P] * 6 + [2.0**Q_QUAT] * 4 + [2.0**Q_OMEGA] * 3 + [1e6]

    def __call__(self, p: np.ndarray, v: np.ndarray, q: np.ndarray, omega: np.ndarray,
                 t: float, out: np.ndarray | None = None) -> np.ndarray:
        """u = [F, tau_x, tau_y] (3,) (N, N m) as PolicyRuntime.__call__."""
        vals = [*np.asarray(p, float), *np.asarray(v, float), *np.asarray(q, float),
                *np.asarray(omega, float), float(t)]
        x = self._x
        if self.variant == "f32":
            for k, val in enumerate(vals):
                x[k] = val
            self._fn(x, self._u, self._w)
            u = [float(self._u[k]) for k in range(3)]
            self.omega_nn[:] = [float(self._w[k]) for k in range(3)]
        else:
            for k, val in enumerate(vals):
                x[k] = int(min(max(round(val * self._scales[k]), -2**31), 2**31 - 1))
            self._fn(x, self._u, self._w)
            u = [self._u[k] * self._u_scale[k] for k in range(3)]
            self.omega_nn[:] = [self._w[k] * 2.0**-Q_OMEGA for k in range(3)]
        if out is None:
            return np.array(u)
        out[:] = u
        return out
