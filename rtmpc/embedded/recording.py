"""The policy's inputs and outputs over a lockstep flight, as the check harness reads them.

flight.bin (firmware/policy/harness.c): b"RTMPCIO1", uint32 rows, uint32 columns (20), then
rows of 20 little-endian float64: x = [p (3) m, v (3) m/s, q (4), omega (3) rad/s, t (s)]
exactly as the flight server's core passed them to the policy runtime (after the takeoff
anchor and the external-force compensation), u = [F (N), tau_x, tau_y (N m)] it returned and
omega_nn (3) rad/s it left for the tube monitor.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import numpy as np

from flight_server.control import PolicyRuntime
from hil.evaluate import Flight, fly
from protocol import PolicyArtifact, ReferenceArtifact

MAGIC = b"RTMPCIO1"
COLUMNS = 20


class RecordingPolicy:
    """A policy slot that calls `runtime` and keeps one row (20,) per call."""

    def __init__(self, runtime: Any) -> None:
        self.runtime = runtime
        self.rows: list[np.ndarray] = []

    @property
    def omega_nn(self) -> np.ndarray:
        return self.runtime.omega_nn

    def __call__(self, p: np.ndarray, v: np.ndarray, q: np.ndarray, omega: np.ndarray,
                 t: float, out: np.ndarray | None = None) -> np.ndarray:
        u = self.runtime(p, v, q, omega, t, out)
        self.rows.append(np.concatenate((p, v, q, omega, (t,), u, self.runtime.omega_nn)))
        return u


def record_flight(ref: ReferenceArtifact, policy: PolicyArtifact, *, seed: int = 0,
                  scenario: str = "nominal") -> tuple[np.ndarray, Flight]:
    """(rows (N, 20), the flight) of one lockstep flight of the NumPy runtime (hil.evaluate.fly)."""
    rec = RecordingPolicy(PolicyRuntime(policy))
    flight = fly(ref, policy=policy, controller=lambda core: rec, scenario=scenario, seed=seed)
    if not rec.rows:
        raise RuntimeError(f"the flight of {ref.name} never called the policy")
    return np.asarray(rec.rows, dtype=np.float64), flight


def write_flight_bin(path: Path, rows: np.ndarray) -> None:
    rows = np.ascontiguousarray(rows, dtype="<f8")
    if rows.ndim != 2 or rows.shape[1] != COLUMNS:
        raise ValueError(f"rows must be (N, {COLUMNS}), got {rows.shape}")
    path.write_bytes(MAGIC + struct.pack("<II", rows.shape[0], COLUMNS) + rows.tobytes())


def read_flight_bin(path: Path) -> np.ndarray:
    """The rows (N, 20) of a flight.bin."""
    data = path.read_bytes()
    if data[:8] != MAGIC:
        raise ValueError(f"{path}: not a recorded flight")
    n, cols = struct.unpack("<II", data[8:16])
    if cols != COLUMNS or len(data) != 16 + 8 * n * cols:
        raise ValueError(f"{path}: {cols} columns, {len(data)} bytes for {n} rows")
    return np.frombuffer(data, dtype="<f8", offset=16).reshape(n, cols).copy()
