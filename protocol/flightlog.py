"""Flight log: MCAP file with JSON messages and JSON-schema channels (opens in Foxglove).

Channels (message encoding "json", schema encoding "jsonschema"):
  /tick    one message per server tick: the core's record (estimate, command, amplitudes,
           mode, tube status, timing fields), plus "t" (server monotonic clock, s);
  /events  {"t": s, "kind": str, "detail": {...}}: mode changes, refusals, watchdogs, signals;
  /status  the status snapshot (the same object `flightctl status --json` prints), ~1 Hz;
  /mocap, /dac  every accepted pose and every DAC command sent (protocol.flightlog_channels).
Log times are nanoseconds on the wall clock (monotonic + the offset captured at open), so
Foxglove shows real dates; the monotonic time stays in each message's "t". The /tick
and /status schemas are inferred from the first message. NaN and infinities are written as
null (JSON has no NaN) and read back as NaN.

Crash safety: chunks are small and closed at least every `flush_interval` seconds, the file
is fsync'ed every `fsync_interval`; a file without summary or footer (the writer died) is
still read: `read_flight_log` walks the records itself and keeps every message up to the
point of truncation, including the complete messages of an uncompressed chunk cut short.

Writing never blocks the caller's tick: `log_tick` only appends to a deque; `pump` (called
in slack time with a deadline) encodes and frames rows; file writes and fsync run in a
background thread (they release the GIL, and the thread runs almost no Python code).
"""

from __future__ import annotations

import collections
import json
import os
import queue
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from protocol.errors import DecodeError
from protocol.flightlog_channels import CHANNEL_SCHEMAS, DAC_TOPIC, MOCAP_TOPIC

TICK_TOPIC = "/tick"
EVENTS_TOPIC = "/events"
STATUS_TOPIC = "/status"
MAGIC = b"\x89MCAP0\r\n"
COMPRESSIONS = ("none", "lz4", "zstd")

_OP_FOOTER = 0x02
_OP_SCHEMA = 0x03
_OP_CHANNEL = 0x04
_OP_MESSAGE = 0x05
_OP_CHUNK = 0x06
_OP_METADATA = 0x0C
_OP_DATA_END = 0x0F

EVENT_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "server monotonic time (s)"},
        "kind": {"type": "string"},
        "detail": {"type": "object"},
    },
}


@dataclass(frozen=True)
class FlightLogConfig:
    """chunk_bytes: chunk size limit (bytes, uncompressed). flush_interval: a chunk is closed
    at least this often (s). fsync_interval: fsync period (s). compression: none|lz4|zstd."""

    chunk_bytes: int = 256 * 1024
    flush_interval: float = 0.5
    fsync_interval: float = 1.0
    compression: str = "none"
    max_backlog: int = 20000


# --------------------------------------------------------------------------- encoding


def _default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, tuple | set | frozenset):
        return list(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def encode_json(obj: Any) -> bytes:
    """Compact JSON; numpy arrays and scalars converted, NaN and infinities -> null.

    orjson: a 1 kHz tick row costs ~2.5 us instead of ~26 us with the standard library on
    a 2-vCPU VM (the same JSON values; floats in their shortest round-trip form)."""
    return orjson.dumps(obj, default=_default, option=_ORJSON_OPTIONS)


def json_schema_of(obj: Any) -> dict[str, Any]:
    """A JSON Schema describing the shape of `obj` (numbers admit null for NaN)."""
    if isinstance(obj, bool | np.bool_):
        return {"type": "boolean"}
    if isinstance(obj, int | float | np.integer | np.floating):
        return {"type": ["number", "null"]}
    if isinstance(obj, str):
        return {"type": "string"}
    if isinstance(obj, dict):
        return {"type": "object",
                "properties": {str(k): json_schema_of(v) for k, v in obj.items()}}
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    if isinstance(obj, list | tuple):
        return {"type": "array", "items": json_schema_of(obj[0]) if len(obj) else {}}
    return {}


# --------------------------------------------------------------------------- writer


_FLUSH = object()
_FSYNC = object()
_CLOSE = object()


class _Sink:
    """The stream the MCAP writer writes to: counts bytes, hands them to an I/O thread."""

    def __init__(self, path: Path, threaded: bool) -> None:
        self._f = path.open("wb")
        self._pos = 0
        self._threaded = threaded
        self.error: BaseException | None = None
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="flightlog-io", daemon=True)
            self._thread.start()

    def write(self, data: bytes) -> int:
        n = len(data)
        self._pos += n
        if self._threaded:
            self._q.put(data)
        else:
            self._f.write(data)
        return n

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        if self._threaded:
            self._q.put(_FLUSH)
        else:
            self._f.flush()

    def fsync(self) -> None:
        if self._threaded:
            self._q.put(_FSYNC)
        else:
            self._f.flush()
            os.fsync(self._f.fileno())

    def _run(self) -> None:
        f = self._f
        while True:
            item = self._q.get()
            try:
                if item is _CLOSE:
                    return
                if item is _FLUSH:
                    f.flush()
                elif item is _FSYNC:
                    f.flush()
                    os.fsync(f.fileno())
                else:
                    f.write(item)
            except OSError as exc:  # disk full etc.: remember, keep draining
                self.error = exc

    def close(self) -> None:
        if self._thread is not None:
            self._q.put(_CLOSE)
            self._thread.join()
        try:
            self._f.flush()
            os.fsync(self._f.fileno())
        finally:
            self._f.close()


class FlightLogWriter:
    """MCAP flight-log writer. Times `t` are server monotonic seconds.

    epoch_offset: added to `t` for the MCAP log times (s; default wall - monotonic at open).
    threaded: write the file in a background thread (False: synchronous, for tools/tests).
    """

    def __init__(self, path: str | Path, cfg: FlightLogConfig | None = None, *,
                 metadata: dict[str, str] | None = None, epoch_offset: float | None = None,
                 threaded: bool = True) -> None:
        from mcap.writer import CompressionType, Writer  # start-up: 0.07 s, writers only

        self.cfg = cfg or FlightLogConfig()
        if self.cfg.compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, "
                             f"got {self.cfg.compression!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.epoch_offset = (time.time() - time.monotonic()) if epoch_offset is None \
            else epoch_offset
        comp = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4,
                "zstd": CompressionType.ZSTD}[self.cfg.compression]
        self._sink = _Sink(self.path, threaded)
        self._w = Writer(self._sink, chunk_size=self.cfg.chunk_bytes,  # type: ignore[arg-type]
                         compression=comp)
        self._w.start(profile="", library="flight_server.flightlog")
        if metadata:
            self._w.add_metadata("flight", {str(k): str(v) for k, v in metadata.items()})
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._pending: collections.deque[tuple[str, float, Any]] = collections.deque()
        self._last_flush: float | None = None
        self._last_fsync: float | None = None
        self.rows_written = 0
        self.dropped = 0
        self.closed = False
        self._channel(EVENTS_TOPIC, EVENT_SCHEMA)

    # -- cheap, from the tick --------------------------------------------------------------
    def log_tick(self, t: float, row: dict[str, Any]) -> None:
        """Queue one /tick row (the dict must not be mutated afterwards)."""
        self._push(TICK_TOPIC, t, row)

    def log_event(self, t: float, kind: str, **detail: Any) -> None:
        self._push(EVENTS_TOPIC, t, {"t": t, "kind": kind, "detail": detail})

    def log_status(self, t: float, status: dict[str, Any]) -> None:
        self._push(STATUS_TOPIC, t, status)

    def log_message(self, topic: str, t: float, obj: dict[str, Any]) -> None:
        """Queue one message of another channel (/mocap, /dac: a core's TickOutput.logs)."""
        self._push(topic, t, obj)

    def _push(self, topic: str, t: float, obj: Any) -> None:
        if len(self._pending) >= self.cfg.max_backlog:
            self.dropped += 1
            return
        self._pending.append((topic, t, obj))

    @property
    def backlog(self) -> int:
        return len(self._pending)

    # -- slack time --------------------------------------------------------------------------
    def pump(self, until: float | None = None, clock: Callable[[], float] = time.monotonic,
             max_items: int | None = None) -> int:
        """Encode queued messages until clock() >= until (always at least one), the queue is
        empty or max_items are done; close the chunk when flush_interval has passed."""
        done = 0
        pending = self._pending
        while pending:
            topic, t, obj = pending.popleft()
            self._write(topic, t, obj)
            done += 1
            if max_items is not None and done >= max_items:
                break
            if until is not None and clock() >= until:
                break
        if pending and until is not None and clock() >= until:
            return done
        now = clock()
        if self._last_flush is None:
            self._last_flush = now
            self._last_fsync = now
        elif now - self._last_flush >= self.cfg.flush_interval:
            self.flush(now)
        return done

    def flush(self, now: float | None = None) -> None:
        """Close the chunk in progress and hand everything to the file (fsync when due)."""
        now = time.monotonic() if now is None else now
        self._w.flush()
        self._last_flush = now
        if self._last_fsync is None or now - self._last_fsync >= self.cfg.fsync_interval:
            self._sink.fsync()
            self._last_fsync = now

    def _channel(self, topic: str, schema: dict[str, Any]) -> int:
        sid = self._w.register_schema(name=topic.strip("/") or "root", encoding="jsonschema",
                                      data=json.dumps(schema).encode())
        cid = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._channels[topic] = cid
        self._seq[topic] = 0
        return cid

    def _write(self, topic: str, t: float, obj: Any) -> None:
        if topic == TICK_TOPIC and isinstance(obj, dict) and "t" not in obj:
            obj = {"t": t, **obj}
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channel(topic, CHANNEL_SCHEMAS.get(topic) or json_schema_of(obj))
        ns = int((t + self.epoch_offset) * 1e9)
        seq = self._seq[topic]
        self._seq[topic] = seq + 1
        self._w.add_message(channel_id=cid, log_time=ns, data=encode_json(obj),
                            publish_time=ns, sequence=seq & 0xFFFFFFFF)
        if topic == TICK_TOPIC:
            self.rows_written += 1

    def close(self) -> None:
        """Write everything queued, the summary and footer; fsync and close the file."""
        if self.closed:
            return
        self.closed = True
        self.pump()
        while self._pending:
            self.pump()
        self._w.finish()
        self._sink.close()

    @property
    def io_error(self) -> BaseException | None:
        return self._sink.error


# --------------------------------------------------------------------------- reader


@dataclass
class FlightLog:
    """A flight log read back.

    ticks: flattened /tick fields, dotted names ("estimate.p") -> arrays with one row per
    tick: numbers -> float (null -> NaN), fixed-length number lists -> (N, m) float,
    booleans -> bool, strings -> str; "t" is the server monotonic time (s).
    events / status: the /events and /status messages in order. mocap / dac: the /mocap and
    /dac messages as columns like `ticks` (empty for a log written without them). complete:
    the file has its footer (False: recovered from an unfinished file). metadata: name ->
    key/values. other: the messages of any other topic, in order.
    """

    ticks: dict[str, np.ndarray] = field(default_factory=dict)
    mocap: dict[str, np.ndarray] = field(default_factory=dict)
    dac: dict[str, np.ndarray] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)
    status: list[dict[str, Any]] = field(default_factory=list)
    complete: bool = False
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    other: dict[str, list[Any]] = field(default_factory=dict)

    def __getitem__(self, key: str) -> np.ndarray:
        return self.ticks[key]

    def __contains__(self, key: object) -> bool:
        return key in self.ticks

    def __len__(self) -> int:
        t = self.ticks.get("t")
        return 0 if t is None else len(t)


class _Cursor:
    __slots__ = ("buf", "end", "pos")

    def __init__(self, buf: memoryview, pos: int = 0, end: int | None = None) -> None:
        self.buf = buf
        self.pos = pos
        self.end = len(buf) if end is None else end

    def need(self, n: int) -> None:
        if self.pos + n > self.end:
            raise EOFError

    def u16(self) -> int:
        self.need(2)
        v: int = struct.unpack_from("<H", self.buf, self.pos)[0]
        self.pos += 2
        return v

    def u32(self) -> int:
        self.need(4)
        v: int = struct.unpack_from("<I", self.buf, self.pos)[0]
        self.pos += 4
        return v

    def u64(self) -> int:
        self.need(8)
        v: int = struct.unpack_from("<Q", self.buf, self.pos)[0]
        self.pos += 8
        return v

    def bytes_(self, n: int) -> memoryview:
        self.need(n)
        v = self.buf[self.pos:self.pos + n]
        self.pos += n
        return v

    def string(self) -> str:
        return bytes(self.bytes_(self.u32())).decode("utf-8", errors="replace")

    def str_map(self) -> dict[str, str]:
        n = self.u32()
        sub = _Cursor(self.buf, self.pos, self.pos + n)
        self.need(n)
        out = {}
        while sub.pos < sub.end:
            k = sub.string()
            out[k] = sub.string()
        self.pos += n
        return out


@dataclass
class _Records:
    schemas: dict[int, tuple[str, str]] = field(default_factory=dict)
    channels: dict[int, str] = field(default_factory=dict)
    messages: list[tuple[int, int, memoryview]] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False


def _records(buf: memoryview, pos: int, end: int) -> Iterator[tuple[int, memoryview, bool]]:
    """(opcode, content, whole) for each record; the last may be cut short (whole=False)."""
    while pos + 9 <= end:
        op = buf[pos]
        length = struct.unpack_from("<Q", buf, pos + 1)[0]
        start = pos + 9
        if start + length > end:
            yield op, buf[start:end], False
            return
        yield op, buf[start:start + length], True
        pos = start + length


def _decompress(kind: str, data: memoryview, size: int) -> bytes:
    if kind == "zstd":
        import zstandard  # optional: only for logs written with zstd

        return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
    if kind == "lz4":
        import lz4.frame  # optional: only for logs written with lz4

        return bytes(lz4.frame.decompress(bytes(data)))
    raise ValueError(f"unknown chunk compression {kind!r}")


def _parse(content: memoryview, op: int, whole: bool, out: _Records) -> None:
    c = _Cursor(content)
    try:
        if op == _OP_SCHEMA:
            sid = c.u16()
            name = c.string()
            enc = c.string()
            out.schemas[sid] = (name, enc)
        elif op == _OP_CHANNEL:
            cid = c.u16()
            c.u16()
            out.channels[cid] = c.string()
        elif op == _OP_MESSAGE and whole:
            cid = c.u16()
            c.u32()
            log_time = c.u64()
            c.u64()
            out.messages.append((cid, log_time, content[c.pos:]))
        elif op == _OP_METADATA:
            name = c.string()
            out.metadata[name] = c.str_map()
        elif op == _OP_CHUNK:
            c.u64()
            c.u64()
            usize = c.u64()
            c.u32()
            comp = c.string()
            n = c.u64()
            avail = min(n, len(content) - c.pos)
            data = content[c.pos:c.pos + avail]
            if comp:
                if avail < n:
                    return  # a compressed chunk cut short cannot be decoded
                try:
                    inner = memoryview(_decompress(comp, data, usize))
                except Exception:  # a corrupt chunk (lz4/zstd raise their own errors)
                    return  # loses only its own messages
                if len(inner) > usize:
                    inner = inner[:usize]
            else:
                inner = data
            for iop, icontent, iwhole in _records(inner, 0, len(inner)):
                _parse(icontent, iop, iwhole, out)
    except EOFError:
        return


def _read_records(data: bytes) -> _Records:
    buf = memoryview(data)
    if bytes(buf[:8]) != MAGIC:
        raise DecodeError("not_mcap", "not an MCAP file (bad magic)")
    out = _Records()
    for op, content, whole in _records(buf, 8, len(buf)):
        if op in (_OP_DATA_END, _OP_FOOTER):
            out.complete = True
            break
        _parse(content, op, whole, out)
    return out


def _flatten(obj: dict[str, Any], prefix: str, out: dict[str, Any]) -> None:
    for k, v in obj.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            _flatten(v, key + ".", out)
        else:
            out[key] = v


def _column(values: list[Any]) -> np.ndarray:
    present = [v for v in values if v is not None]
    if not present:
        return np.full(len(values), np.nan)
    if all(isinstance(v, bool) for v in present):
        if len(present) == len(values):
            return np.array(values, dtype=bool)
        return np.array([np.nan if v is None else float(v) for v in values])
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in present):
        return np.array([np.nan if v is None else v for v in values], dtype=float)
    if all(isinstance(v, str) for v in present):
        return np.array(["" if v is None else v for v in values], dtype=str)
    if all(isinstance(v, list) for v in present):
        lengths = {len(v) for v in present}
        if len(lengths) == 1:
            m = lengths.pop()
            flat_ok = all(all(x is None or (isinstance(x, int | float)
                                            and not isinstance(x, bool)) for x in v)
                          for v in present)
            if flat_ok:
                arr = np.full((len(values), m), np.nan)
                for i, v in enumerate(values):
                    if v is not None:
                        arr[i] = [np.nan if x is None else x for x in v]
                return arr
    col = np.empty(len(values), dtype=object)
    for i, v in enumerate(values):
        col[i] = v
    return col


def _columns(rows: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    keys: dict[str, None] = {}
    for r in rows:
        for k in r:
            keys.setdefault(k, None)
    return {k: _column([r.get(k) for r in rows]) for k in keys}


def read_flight_log(path: str | Path) -> FlightLog:
    """Read a flight log, finished or not (see module docstring)."""
    rec = _read_records(Path(path).read_bytes())
    rows: list[dict[str, Any]] = []
    channels: dict[str, list[dict[str, Any]]] = {MOCAP_TOPIC: [], DAC_TOPIC: []}
    log = FlightLog(complete=rec.complete, metadata=rec.metadata)
    for cid, _, data in rec.messages:
        topic = rec.channels.get(cid)
        if topic is None:
            continue
        try:
            obj = json.loads(bytes(data))
        except (json.JSONDecodeError, UnicodeDecodeError):
            continue
        if topic == TICK_TOPIC and isinstance(obj, dict):
            flat: dict[str, Any] = {}
            _flatten(obj, "", flat)
            rows.append(flat)
        elif topic == EVENTS_TOPIC:
            log.events.append(obj)
        elif topic == STATUS_TOPIC:
            log.status.append(obj)
        elif topic in channels and isinstance(obj, dict):
            channels[topic].append(obj)
        else:
            log.other.setdefault(topic, []).append(obj)
    log.ticks = _columns(rows)
    log.mocap = _columns(channels[MOCAP_TOPIC])
    log.dac = _columns(channels[DAC_TOPIC])
    return log
