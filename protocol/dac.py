"""DAC command and DAC cycle-sync messages (msgpack arrays).

DacCommand (server -> DAC): ["C", version, seq, cycle, [V1, V2, V3, V4], flags, sent_at]
  seq: uint32, increments per command. cycle: the DAC cycle index the amplitudes are for.
  amplitudes: V at the actuator (after the amplifier), 0 <= V <= MAX_AMPLITUDE_V.
  flags: bit field FLAG_*. sent_at: sender's monotonic clock (s), for latency accounting.
DacSync (DAC -> server): ["S", version, cycle, dac_time, applied, late, missed, watchdog, seq]
  cycle: index of the cycle that just started; dac_time: DAC clock (s) at its start.
  applied/late/missed: counters of commands applied on time, arrived after their cycle
  started, and cycles that started with no new command; watchdog: trips so far;
  seq: sequence number of the command applied at this cycle (-1 if none yet).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgpack

from protocol.errors import DecodeError

VERSION = 1
MAX_AMPLITUDE_V = 2500.0
MAX_MESSAGE = 256
U32 = 0xFFFFFFFF
I63 = 2**63 - 1

FLAG_ENABLE = 1  # drive the actuators (armed or flying)
FLAG_KILL = 2  # zero the amplitudes immediately, ignore further commands until re-enabled
FLAG_LAND = 4  # informational: the server is landing
KNOWN_FLAGS = FLAG_ENABLE | FLAG_KILL | FLAG_LAND


@dataclass(frozen=True)
class DacCommand:
    seq: int
    cycle: int
    amplitudes: tuple[float, float, float, float]
    flags: int = FLAG_ENABLE
    sent_at: float = 0.0


@dataclass(frozen=True)
class DacSync:
    cycle: int
    dac_time: float
    applied: int = 0
    late: int = 0
    missed: int = 0
    watchdog: int = 0
    seq: int = -1


def encode_dac_command(cmd: DacCommand) -> bytes:
    return msgpack.packb(
        ["C", VERSION, cmd.seq, cmd.cycle, [float(a) for a in cmd.amplitudes], cmd.flags,
         float(cmd.sent_at)],
        use_bin_type=True,
    )


def encode_dac_sync(sync: DacSync) -> bytes:
    return msgpack.packb(
        ["S", VERSION, sync.cycle, float(sync.dac_time), sync.applied, sync.late, sync.missed,
         sync.watchdog, sync.seq],
        use_bin_type=True,
    )


def _unpack(data: bytes, tag: str, n: int) -> list:
    if len(data) > MAX_MESSAGE:
        raise DecodeError("oversized", f"{len(data)} bytes > {MAX_MESSAGE}")
    if len(data) == 0:
        raise DecodeError("short", "empty datagram")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, max_array_len=16,
                              max_map_len=0, max_str_len=8, max_bin_len=0)
    except Exception as exc:  # msgpack raises several types; all mean "malformed"
        raise DecodeError("malformed", f"not msgpack: {type(exc).__name__}") from exc
    if not isinstance(obj, list) or len(obj) < 2:
        raise DecodeError("malformed", "expected a msgpack array")
    if obj[0] != tag:
        raise DecodeError("wrong_type", f"expected message type {tag!r}, got {obj[0]!r}")
    if type(obj[1]) is not int or obj[1] != VERSION:
        raise DecodeError("wrong_version", f"version {obj[1]!r}, expected {VERSION}")
    if len(obj) != n:
        raise DecodeError("malformed", f"{len(obj)} fields, expected {n}")
    return obj


def _int(v: object, name: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise DecodeError("bad_field", f"{name} must be an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise DecodeError("out_of_range", f"{name}={v} outside [{lo}, {hi}]")
    return v


def _float(v: object, name: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise DecodeError("bad_field", f"{name} must be a number, got {type(v).__name__}")
    x = float(v)
    if not math.isfinite(x):
        raise DecodeError("non_finite", f"{name}={x}")
    if not lo <= x <= hi:
        raise DecodeError("out_of_range", f"{name}={x} outside [{lo}, {hi}]")
    return x


def decode_dac_command(data: bytes) -> DacCommand:
    obj = _unpack(data, "C", 7)
    amps = obj[4]
    if not isinstance(amps, list) or len(amps) != 4:
        raise DecodeError("bad_field", "amplitudes must be a list of 4 numbers")
    a = tuple(_float(x, f"amplitude[{i}]", 0.0, MAX_AMPLITUDE_V) for i, x in enumerate(amps))
    flags = _int(obj[5], "flags", 0, U32)
    if flags & ~KNOWN_FLAGS:
        raise DecodeError("bad_field", f"unknown flag bits {flags & ~KNOWN_FLAGS:#x}")
    return DacCommand(
        seq=_int(obj[2], "seq", 0, U32),
        cycle=_int(obj[3], "cycle", 0, I63),
        amplitudes=(a[0], a[1], a[2], a[3]),
        flags=flags,
        sent_at=_float(obj[6], "sent_at"),
    )


def decode_dac_sync(data: bytes) -> DacSync:
    obj = _unpack(data, "S", 9)
    return DacSync(
        cycle=_int(obj[2], "cycle", 0, I63),
        dac_time=_float(obj[3], "dac_time"),
        applied=_int(obj[4], "applied", 0, I63),
        late=_int(obj[5], "late", 0, I63),
        missed=_int(obj[6], "missed", 0, I63),
        watchdog=_int(obj[7], "watchdog", 0, I63),
        seq=_int(obj[8], "seq", -1, U32),
    )
