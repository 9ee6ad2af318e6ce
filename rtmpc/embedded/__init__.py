"""A policy on a microcontroller: C99 export (float32 and q15) and its check harness (the
ctypes runtime that flies it is flight_server.control.CPolicy)."""

from rtmpc.embedded.export import FIRMWARE, Exported, export_c, write_sources
from rtmpc.embedded.quantize import FixedPolicy, quantize
from rtmpc.embedded.recording import (
    RecordingPolicy,
    read_flight_bin,
    record_flight,
    write_flight_bin,
)

__all__ = [
    "FIRMWARE",
    "Exported",
    "FixedPolicy",
    "RecordingPolicy",
    "export_c",
    "quantize",
    "read_flight_bin",
    "record_flight",
    "write_flight_bin",
    "write_sources",
]
