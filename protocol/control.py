"""Control requests and replies (JSON over UDP or TCP), authenticated with HMAC-SHA256.

Request: {"v": 1, "cmd": str, "args": {...}, "ts": unix time (s), "nonce": 32 hex chars,
          ["stream": 16 hex chars, "ctr": int,]
          "mac": hex HMAC-SHA256(secret, canonical(v, cmd, args, ts, nonce[, stream, ctr]))}
Reply:   {"v": 1, "ok": true, "cmd": str, "nonce": str, "result": {...}, "ts": s, "mac": hex}
      or {"v": 1, "ok": false, "cmd": str, "nonce": str, "error": str, "ts": s, "mac": hex}

`canonical` is JSON with sorted keys and no spaces. Freshness (ts window), replay (nonce
memory) and order (each sender's stream counter, MAVLink 2 signing's model: a request not
above its stream's last counter is refused) are checked by `ReplayGuard`; the MAC by
`verify_request` in constant time. A reply's `ts` is the server's clock (Unix s) when it
answered: a client whose clock is off learns the offset from it (`ClockOffset`).
A reply's MAC (`encode_reply` with the secret, `verify_reply`) is HMAC-SHA256(secret,
REPLY_DOMAIN + the reply's bytes without its "mac" field): it carries the request's nonce,
so a client that matches the nonce and checks the MAC knows the server answered that
request, and a request (canonical JSON, no domain prefix) never passes for a reply.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import os
import re
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

from protocol.errors import DecodeError

VERSION = 1
MAX_REQUEST = 4096
MAX_REPLY = 65000
COMMANDS = ("status", "list", "arm", "disarm", "takeoff", "hover", "fly", "queue", "land",
            "abort", "kill", "reset", "reload", "heartbeat")
SAFETY_COMMANDS = frozenset({"kill", "land", "abort"})
"""Commands a server serves ahead of every other (they make the robot safe)."""
REPLY_DOMAIN = b"flight-control-reply\x00"
_REPLY_MAC_SUFFIX = len(',"mac":""}') + 64
_NONCE = re.compile(r"^[0-9a-f]{16,64}$")
_MAC = re.compile(r"^[0-9a-f]{64}$")
_STREAM = re.compile(r"^[0-9a-f]{16}$")
MAX_COUNTER = 2**53  # exact in a double, so any JSON reader keeps it


@dataclass(frozen=True)
class ControlRequest:
    cmd: str
    args: dict[str, Any] = field(default_factory=dict)
    ts: float = 0.0
    nonce: str = ""
    mac: str = ""
    stream: str = ""
    """The sender's stream (16 hex chars; "" : none): one per client process."""
    ctr: int = 0
    """The stream's counter, increasing with every request of the stream (1..2**53)."""


@dataclass(frozen=True)
class ControlReply:
    ok: bool
    cmd: str
    nonce: str = ""
    result: dict[str, Any] | None = None
    error: str | None = None
    ts: float | None = None
    """The server's Unix clock when it answered (s; None: not given)."""


def _canonical(cmd: str, args: dict[str, Any], ts: float, nonce: str, stream: str = "",
               ctr: int = 0) -> bytes:
    obj: dict[str, Any] = {"v": VERSION, "cmd": cmd, "args": args, "ts": ts, "nonce": nonce}
    if stream:
        obj["stream"] = stream
        obj["ctr"] = ctr
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def compute_mac(secret: bytes, cmd: str, args: dict[str, Any], ts: float, nonce: str,
                stream: str = "", ctr: int = 0) -> str:
    return hmac.new(secret, _canonical(cmd, args, ts, nonce, stream, ctr),
                    hashlib.sha256).hexdigest()


def make_request(secret: bytes, cmd: str, args: dict[str, Any] | None = None,
                 ts: float | None = None, nonce: str | None = None, stream: str = "",
                 ctr: int = 0) -> ControlRequest:
    """A signed request (ts defaults to the caller's wall clock, nonce to 16 random bytes;
    `stream` and `ctr` from a `RequestStream`, or none)."""
    a = dict(args or {})
    t = time.time() if ts is None else ts
    n = os.urandom(16).hex() if nonce is None else nonce
    if stream and (not _STREAM.fullmatch(stream) or not 0 < ctr <= MAX_COUNTER):
        raise ValueError(f"stream must be 16 hex characters and ctr in 1..2**53, "
                         f"got {stream!r}, {ctr}")
    return ControlRequest(cmd, a, t, n, compute_mac(secret, cmd, a, t, n, stream, ctr),
                          stream, ctr if stream else 0)


def encode_request(req: ControlRequest) -> bytes:
    obj: dict[str, Any] = {"v": VERSION, "cmd": req.cmd, "args": req.args, "ts": req.ts,
                           "nonce": req.nonce}
    if req.stream:
        obj["stream"] = req.stream
        obj["ctr"] = req.ctr
    obj["mac"] = req.mac
    return json.dumps(obj, separators=(",", ":")).encode()


def decode_request(data: bytes) -> ControlRequest:
    """Parse and type-check a request (the MAC is checked separately by `verify_request`)."""
    if len(data) > MAX_REQUEST:
        raise DecodeError("oversized", f"{len(data)} bytes > {MAX_REQUEST}")
    if not data:
        raise DecodeError("short", "empty request")
    try:
        obj = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except DecodeError:
        raise
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, UnicodeDecodeError, ...
        raise DecodeError("malformed", f"not JSON: {type(exc).__name__}") from exc
    if not isinstance(obj, dict):
        raise DecodeError("malformed", "request must be a JSON object")
    extra = set(obj) - {"v", "cmd", "args", "ts", "nonce", "mac", "stream", "ctr"}
    if extra:
        raise DecodeError("malformed", f"unknown field(s) {sorted(extra)}")
    if not _is_version(obj.get("v")):
        raise DecodeError("wrong_version", f"version {obj.get('v')!r}, expected {VERSION}")
    cmd = obj.get("cmd")
    if not isinstance(cmd, str) or cmd not in COMMANDS:
        raise DecodeError("unknown_command", f"{cmd!r}; known: {', '.join(COMMANDS)}")
    args = obj.get("args", {})
    if not isinstance(args, dict) or not all(isinstance(k, str) for k in args):
        raise DecodeError("bad_field", "args must be an object")
    for k, v in args.items():
        if not isinstance(v, str | int | float | bool) or (
            isinstance(v, float) and not math.isfinite(v)
        ) or (isinstance(v, str) and len(v) > 128):
            raise DecodeError("bad_field", f"args.{k} must be a short string or finite number")
    ts = obj.get("ts")
    if isinstance(ts, bool) or not isinstance(ts, int | float) or not _finite(ts):
        raise DecodeError("bad_field", "ts must be a finite number (unix time, s)")
    nonce = obj.get("nonce")
    if not isinstance(nonce, str) or not _NONCE.fullmatch(nonce):
        raise DecodeError("bad_field", "nonce must be 16-64 lowercase hex characters")
    stream = obj.get("stream", "")
    ctr = obj.get("ctr", 0)
    if ("stream" in obj) != ("ctr" in obj):
        raise DecodeError("bad_field", "stream and ctr go together")
    if "stream" in obj and (not isinstance(stream, str) or not _STREAM.fullmatch(stream)
                            or type(ctr) is not int or not 0 < ctr <= MAX_COUNTER):
        raise DecodeError("bad_field", "stream must be 16 lowercase hex characters and ctr "
                          "an integer in 1..2**53")
    mac = obj.get("mac")
    if not isinstance(mac, str) or not _MAC.fullmatch(mac):
        raise DecodeError("unauthenticated", "mac missing or not 64 lowercase hex characters")
    return ControlRequest(cmd, args, ts, nonce, mac, stream, ctr)


def _is_version(v: object) -> bool:
    return type(v) is int and v == VERSION


def _finite(v: int | float) -> bool:
    """Finite as a double (an integer too large for a double is not)."""
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _reject_constant(name: str) -> None:
    raise DecodeError("non_finite", f"JSON constant {name} not allowed")


def verify_request(secret: bytes, req: ControlRequest) -> bool:
    """Constant-time MAC check."""
    expected = compute_mac(secret, req.cmd, req.args, req.ts, req.nonce, req.stream, req.ctr)
    return hmac.compare_digest(expected, req.mac)


class RequestStream:
    """One sender's stream: a random id and a counter that rises with every request.

    A client process draws one (`FlightClient`, `flightctl`). Call `next()` holding `lock`
    and send before releasing it: requests then leave in counter order, whichever thread
    asks.
    """

    def __init__(self, stream: str | None = None, start: int = 0) -> None:
        self.id = os.urandom(8).hex() if stream is None else stream
        if not _STREAM.fullmatch(self.id):
            raise ValueError(f"stream id must be 16 lowercase hex characters, got {self.id!r}")
        self._ctr = start
        self.lock = threading.Lock()

    def next(self) -> int:
        """The next counter (1, 2, ...)."""
        self._ctr += 1
        return self._ctr


COUNTER_REPLAY = "replayed request: counter"
"""How a request not above its stream's last counter is refused (a client of the stream
retries it with a new counter: on its own requests this is only reordering)."""


class ReplayGuard:
    """Refuses stale and replayed requests: |ts - now| <= window, each nonce once, and per
    sender stream a counter above the last it accepted (MAVLink 2 signing's model).

    A nonce is remembered until its request's timestamp leaves the window (max(now, ts) +
    `window`; bounded by `capacity`), so a replay is caught by the nonce while the timestamp
    is still acceptable and by the timestamp afterwards.

    `kill` is the exception (`kill_any_age`): a kill whose timestamp is outside the window
    (an operator PC whose clock is off) is still accepted, once: kill nonces are remembered
    without expiry (up to `capacity`), so a kill replays never. `restore` feeds back what
    `check` accepted before (a journal kept across restarts), with `accepted` telling a
    caller what to journal.

    Streams: a request carrying (stream, ctr) is refused when ctr is not above the last
    counter accepted from its stream, for good (the counters are journalled too, up to
    `streams` streams, least recently used dropped first), so a captured request cannot be
    replayed at any age, nor delivered after a later one of its sender. `kill`, `land`
    and `abort` are exempt from the order (their nonce still allows them once): a safety
    request that lost a race on the wire to its own sender's `status` poll is obeyed.
    """

    def __init__(self, window: float = 5.0, capacity: int = 100_000,
                 kill_any_age: bool = True, streams: int = 4096) -> None:
        self.window = window
        self.capacity = capacity
        self.kill_any_age = kill_any_age
        self.max_streams = streams
        self._seen: OrderedDict[str, float] = OrderedDict()
        self._kills: OrderedDict[str, float] = OrderedDict()
        self._streams: OrderedDict[str, int] = OrderedDict()
        self.accepted: tuple[str, float, bool] | None = None
        """(nonce, time it is remembered from (s), kill) of the last request accepted."""
        self.accepted_stream: tuple[str, int] | None = None
        """(stream, its counter now) when the last request accepted advanced a stream."""

    def check(self, req: ControlRequest, now: float) -> str | None:
        """None if fresh, else the reason it is refused. Records the nonce when fresh."""
        self.accepted = None
        self.accepted_stream = None
        while self._seen:
            _nonce, t = next(iter(self._seen.items()))
            if t < now - self.window or len(self._seen) > self.capacity:
                self._seen.popitem(last=False)
            else:
                break
        kill = self.kill_any_age and req.cmd == "kill"
        if abs(req.ts - now) > self.window and not kill:
            return f"stale request: timestamp {req.ts - now:+.1f} s from server clock " \
                   f"(window {self.window:.0f} s)"
        if req.nonce in self._seen or req.nonce in self._kills:
            return "replayed request: nonce already used"
        last = self._streams.get(req.stream, 0) if req.stream else 0
        if req.stream and req.ctr <= last and req.cmd not in SAFETY_COMMANDS:
            return f"{COUNTER_REPLAY} {req.ctr} not above its stream's last {last}"
        # a request stamped ahead of the server clock stays acceptable until ts + window
        t_keep = max(now, float(req.ts))
        self.restore(req.nonce, t_keep, kill)
        self.accepted = (req.nonce, t_keep, kill)
        if req.stream and req.ctr > last:
            self.restore_stream(req.stream, req.ctr)
            self.accepted_stream = (req.stream, req.ctr)
        return None

    def restore_stream(self, stream: str, ctr: int) -> None:
        """Remember `ctr` as the last counter accepted from `stream`."""
        self._streams[stream] = max(ctr, self._streams.get(stream, 0))
        self._streams.move_to_end(stream)
        while len(self._streams) > self.max_streams:
            self._streams.popitem(last=False)

    def streams(self) -> list[tuple[str, int]]:
        """(stream, last counter) of every stream remembered, oldest use first."""
        return list(self._streams.items())

    def used(self, nonce: str) -> bool:
        """Whether `nonce` was accepted before (and is still remembered)."""
        return nonce in self._seen or nonce in self._kills

    def restore(self, nonce: str, t: float, kill: bool) -> None:
        """Remember `nonce` as accepted at `t` (s; a kill's for good)."""
        if kill:
            self._kills[nonce] = t
            while len(self._kills) > self.capacity:
                self._kills.popitem(last=False)
        else:
            self._seen[nonce] = t

    def remembered(self, now: float) -> list[tuple[str, float, bool]]:
        """(nonce, t, kill) of every nonce still remembered at `now` (for a journal)."""
        out = [(n, t, True) for n, t in self._kills.items()]
        out += [(n, t, False) for n, t in self._seen.items() if t >= now - self.window]
        return out


def encode_reply(rep: ControlReply, secret: bytes | None = None) -> bytes:
    """The reply's JSON; with `secret`, signed (a trailing "mac" field, `verify_reply`)."""
    obj: dict[str, Any] = {"v": VERSION, "ok": rep.ok, "cmd": rep.cmd, "nonce": rep.nonce}
    if rep.ok:
        obj["result"] = rep.result or {}
    else:
        obj["error"] = rep.error or "error"
    if rep.ts is not None:
        obj["ts"] = rep.ts
    body = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    if secret is None:
        return body
    mac = hmac.new(secret, REPLY_DOMAIN + body, hashlib.sha256).hexdigest()
    return body[:-1] + b',"mac":"' + mac.encode() + b'"}'


def verify_reply(secret: bytes, data: bytes) -> bool:
    """Whether `data` is a reply signed with `secret` (constant-time MAC check)."""
    cut = len(data) - _REPLY_MAC_SUFFIX
    if cut < 2 or data[cut:cut + 8] != b',"mac":"' or not data.endswith(b'"}'):
        return False
    mac = data[cut + 8:-2]
    body = data[:cut] + b"}"
    expected = hmac.new(secret, REPLY_DOMAIN + body, hashlib.sha256).hexdigest().encode()
    return hmac.compare_digest(expected, mac)


def decode_reply(data: bytes) -> ControlReply:
    if len(data) > MAX_REPLY:
        raise DecodeError("oversized", f"{len(data)} bytes")
    try:
        obj = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except DecodeError:
        raise
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, UnicodeDecodeError, ...
        raise DecodeError("malformed", f"not JSON: {type(exc).__name__}") from exc
    if not isinstance(obj, dict) or not _is_version(obj.get("v")):
        raise DecodeError("wrong_version", "reply is not a version-1 object")
    ok = obj.get("ok")
    cmd = obj.get("cmd")
    nonce = obj.get("nonce", "")
    if not isinstance(ok, bool) or not isinstance(cmd, str) or not isinstance(nonce, str):
        raise DecodeError("bad_field", "reply needs ok (bool), cmd and nonce (strings)")
    ts = obj.get("ts")
    if ts is not None and (isinstance(ts, bool) or not isinstance(ts, int | float)
                           or not _finite(ts)):
        raise DecodeError("bad_field", "ts must be a finite number (unix time, s)")
    t = None if ts is None else float(ts)
    if ok:
        result = obj.get("result", {})
        if not isinstance(result, dict):
            raise DecodeError("bad_field", "result must be an object")
        return ControlReply(True, cmd, nonce, result=result, ts=t)
    err = obj.get("error")
    if not isinstance(err, str):
        raise DecodeError("bad_field", "error must be a string")
    return ControlReply(False, cmd, nonce, error=err, ts=t)
