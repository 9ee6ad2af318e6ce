"""Ground-truth log of the emulator: MCAP with JSON messages (format in docs/emulator.md).

Topics:
- /emulator/truth (schema emulator.Truth): one sample every 1 / truth_rate_hz of host time:
  t (s), p (m), v (m/s), q [w, x, y, z], omega (rad/s, body), amplitudes (V, DAC output),
  f_sat (N, saturated lift at the latest latch), forces (N, filtered + delayed lift),
  wrench [F, tau_x, tau_y] (N, N m), f_ext (N, world), tau_ext (N m, body), v_air (m/s),
  contact (bool).
- /emulator/events (schema emulator.Event): t (s), kind, and kind-specific fields.
Log times are host monotonic nanoseconds. Chunks are written when full and at least every
flush interval, so a crash of the process loses at most that much.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

TRUTH_TOPIC = "/emulator/truth"
EVENT_TOPIC = "/emulator/events"

_VEC = {"type": "array", "items": {"type": "number"}}
TRUTH_SCHEMA = {
    "title": "emulator.Truth",
    "type": "object",
    "properties": {
        "t": {"type": "number"}, "p": _VEC, "v": _VEC, "q": _VEC, "omega": _VEC,
        "amplitudes": _VEC, "f_sat": _VEC, "forces": _VEC, "wrench": _VEC, "f_ext": _VEC,
        "tau_ext": _VEC, "v_air": _VEC, "contact": {"type": "boolean"},
    },
}
EVENT_SCHEMA = {
    "title": "emulator.Event",
    "type": "object",
    "properties": {"t": {"type": "number"}, "kind": {"type": "string"}},
}
_ARRAYS = ("p", "v", "q", "omega", "amplitudes", "f_sat", "forces", "wrench", "f_ext",
           "tau_ext", "v_air")


class TruthWriter:
    """Writes truth samples and events; `close()` finishes the file (summary and index)."""

    def __init__(self, path: str | Path, chunk_bytes: int = 262144,
                 metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self._fh: IO[bytes] = self.path.open("wb")
        self._w = Writer(self._fh, chunk_size=chunk_bytes, compression=CompressionType.LZ4)
        self._w.start(profile="", library="plant_emulator")
        s_truth = self._w.register_schema("emulator.Truth", "jsonschema",
                                          json.dumps(TRUTH_SCHEMA).encode())
        s_event = self._w.register_schema("emulator.Event", "jsonschema",
                                          json.dumps(EVENT_SCHEMA).encode())
        self._c_truth = self._w.register_channel(TRUTH_TOPIC, "json", s_truth)
        self._c_event = self._w.register_channel(EVENT_TOPIC, "json", s_event)
        if metadata:
            self._w.add_metadata("emulator", {k: str(v) for k, v in metadata.items()})
        self.samples = 0
        self.closed = False

    def sample(self, core: Any) -> None:
        """Log the core's state at its current time t."""
        t = float(core.t)
        x = core.x
        msg = {
            "t": t, "p": x[0:3].tolist(), "v": x[3:6].tolist(), "q": x[6:10].tolist(),
            "omega": x[10:13].tolist(), "amplitudes": core.amplitudes.tolist(),
            "f_sat": core.f_sat.tolist(), "forces": core.forces.tolist(),
            "wrench": core.wrench.tolist(), "f_ext": core.f_ext.tolist(),
            "tau_ext": core.tau_ext.tolist(), "v_air": core.v_air.tolist(),
            "contact": bool(core.contact),
        }
        ns = int(t * 1e9)
        self._w.add_message(self._c_truth, ns, json.dumps(msg).encode(), ns)
        self.samples += 1

    def event(self, ev: dict[str, Any]) -> None:
        ns = int(float(ev["t"]) * 1e9)
        self._w.add_message(self._c_event, ns, json.dumps(ev, default=float).encode(), ns)

    def flush(self) -> None:
        self._w.flush()

    def close(self) -> None:
        if not self.closed:
            self._w.finish()
            self._fh.close()
            self.closed = True


def _messages(fh: IO[bytes]) -> Iterator[tuple[str | None, bytes]]:
    """(topic, data) of every message in file order; a file still being written or cut
    short by a kill (no summary, a partial chunk at the end) yields what precedes the cut."""
    channels: dict[int, str] = {}
    try:
        for rec in StreamReader(fh, skip_magic=False).records:
            if isinstance(rec, Channel):
                channels[rec.id] = rec.topic
            elif isinstance(rec, Message):
                yield channels.get(rec.channel_id), rec.data
    except (McapError, EndOfFile, ValueError, RuntimeError, struct.error):
        return


def read_truth(path: str | Path) -> dict[str, np.ndarray]:
    """Read a truth log: arrays t (N,), p, v, omega, f_ext, tau_ext, v_air, wrench (N, 3),
    q, amplitudes, f_sat, forces (N, 4), contact (N,) bool; events as event_t (M,) and
    event_kind (M,) strings, event_json (M,) strings with each full event."""
    cols: dict[str, list[Any]] = {k: [] for k in ("t", *_ARRAYS, "contact")}
    ev_t: list[float] = []
    ev_kind: list[str] = []
    ev_json: list[str] = []
    with Path(path).open("rb") as fh:
        for topic, data in _messages(fh):
            d = json.loads(data)
            if topic == TRUTH_TOPIC:
                for k in cols:
                    cols[k].append(d[k])
            elif topic == EVENT_TOPIC:
                ev_t.append(float(d["t"]))
                ev_kind.append(str(d["kind"]))
                ev_json.append(data.decode())
    out: dict[str, np.ndarray] = {"t": np.asarray(cols["t"], dtype=float)}
    n = out["t"].size
    for k in _ARRAYS:
        width = 4 if k in ("q", "amplitudes", "f_sat", "forces") else 3
        out[k] = np.asarray(cols[k], dtype=float).reshape(n, width)
    out["contact"] = np.asarray(cols["contact"], dtype=bool)
    out["event_t"] = np.asarray(ev_t, dtype=float)
    out["event_kind"] = np.asarray(ev_kind, dtype=str)
    out["event_json"] = np.asarray(ev_json, dtype=str)
    return out
