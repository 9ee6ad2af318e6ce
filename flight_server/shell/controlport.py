"""Operator control port: authenticated JSON requests over UDP (protocol.control).

Every datagram is answered unless its source floods: each source has a token bucket for
requests (`rate_per_s`, `burst`); a request over it is answered "rate limited" while a
second, slower bucket for error replies lasts, then dropped and counted. A source is a host
(`limit_by = "ip"`, the default: a flood from many ports of one host shares one budget) or
a host and port (`limit_by = "port"`). Accepted datagrams
wait in a bounded queue and `process` handles at most `max_per_tick` of them per tick, so
a flood costs the loop a few microseconds per datagram and never a tick. The order of checks
is decode -> MAC (constant time, `verify_request`) -> freshness and replay (`ReplayGuard`,
wall clock) -> the handler, whose refusal message (e.g. naming the current mode) is sent
back as the error. The secret is never logged or put in a repr.

`kill`, `land` and `abort` (protocol.control.SAFETY_COMMANDS) take a lane of their own:
decoded and MAC-checked as they are read, ahead of the source's request bucket, so only
signed ones enter it (a nonce already used or already waiting is refused there), they wait
in a small queue of their own (`priority_queue`) that no other request shares, and `process`
serves all of them first, every tick, outside `max_per_tick` and the time budget. Junk, a
flood of other signed requests, or bursts from many source ports fill the general queue
only, and a flood from the operator's own host does not rate-limit its `land`. Every
reply is signed with the secret, carries the request's nonce and the server's clock (`ts`).
Decoding and the MAC cost ~15x a bucketed datagram, so a host and port whose datagrams fail
them more than `unverified_per_s` (burst `unverified_burst`) has the rest dropped unchecked
until its budget refills: a flood of forgeries would otherwise outrun the reads in the
slack, fill the socket buffer, and the kernel would drop a signed `land`. A request with
the wrong secret gets its "unauthenticated" replies up to that budget, then silence.

The nonces accepted and each sender stream's last counter are journalled (`replay_state`,
one line each, compacted at start): a server restarted within the replay window still
refuses a request it served before, a kill (accepted at any timestamp, see ReplayGuard) is
refused again for good, and so is any request not above its stream's last counter.

The port binds to loopback unless `[control].bind` names another address explicitly.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
import os
import re
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from protocol import (
    MAX_REPLY,
    SAFETY_COMMANDS,
    ConfigError,
    ControlReply,
    ControlRequest,
    DecodeError,
    ReplayGuard,
    Section,
    decode_request,
    encode_json,
    encode_reply,
    load_secret,
    load_toml,
    verify_request,
)

log = logging.getLogger(__name__)

Address = tuple[str, int]
Handler = Callable[[str, dict[str, Any], float], tuple[bool, "dict[str, Any] | str"]]
_T = TypeVar("_T")
_NONCE_RE = re.compile(rb'"nonce"\s*:\s*"([0-9a-f]{16,64})"')
_CMD_RE = re.compile(rb'"cmd"\s*:\s*"([a-z_]{1,16})"')
LOOPBACK = ("127.", "::1", "localhost")
_SAFETY = frozenset(c.encode() for c in SAFETY_COMMANDS)
LIMIT_BY = ("ip", "port")
"""What a control-port source is: a host, or a host and port."""
JOURNAL_COMPACT_LINES = 10_000  # appended lines after which the replay journal is rewritten


def parse_address(text: str, where: str) -> Address:
    """'host:port' -> (host, port); errors name the key."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"{where}: expected 'host:port', got {text!r}")
    return host.strip("[]"), int(port)


def is_loopback(host: str) -> bool:
    return host.startswith(LOOPBACK)


@dataclass(frozen=True)
class ControlConfig:
    """Control port settings ([network].control and [control]).

    address: where operators send requests (host, port). bind: where the server listens
    (defaults to `address`; non-loopback only when `bind` is set explicitly). secret: the
    shared HMAC key (never shown). replay_window: accepted |ts - server wall clock| (s).
    rate_per_s / burst: request token bucket per source. error_replies_per_s: error-reply
    bucket per source once rate limited. queue: accepted requests waiting. max_per_tick:
    requests handled per tick. max_sources: sources tracked (oldest forgotten).
    priority_queue: signed kill / land / abort requests waiting (their own lane).
    unverified_per_s / unverified_burst: datagrams that fail decoding or the MAC, per host
    and port, before that address's are dropped unchecked.
    replay_state: the journal of accepted nonces (None: in memory only).
    limit_by: what a source is for the buckets and the queue share, "ip" (a host) or
    "port" (a host and port).
    """

    address: Address
    bind: Address
    secret: bytes = field(repr=False)
    replay_window: float = 5.0
    rate_per_s: float = 20.0
    burst: int = 40
    error_replies_per_s: float = 5.0
    queue: int = 64
    max_per_tick: int = 4
    max_sources: int = 1024
    priority_queue: int = 16
    unverified_per_s: float = 2.0
    unverified_burst: int = 5
    replay_state: Path | None = None
    limit_by: str = "ip"

    @classmethod
    def load(cls, config_path: str | Path) -> ControlConfig:
        path = Path(config_path)
        doc = load_toml(path)
        root = Section(doc, path.name)
        net = root.sub("network")
        address = parse_address(net.str("control"), f"{net.where}.control")
        s = root.sub("control")
        s.unknown_keys(["bind", "secret", "secret_file", "secret_env", "replay_window_s",
                        "rate_per_s", "burst", "error_replies_per_s", "queue", "max_per_tick",
                        "max_sources", "priority_queue", "unverified_per_s",
                        "unverified_burst", "replay_state", "limit_by"])
        bind = parse_address(s.str("bind"), f"{s.where}.bind") if s.has("bind") else address
        if not s.has("bind") and not is_loopback(address[0]):
            raise ConfigError(f"{net.where}.control: {address[0]} is not loopback; set "
                              f"[control].bind explicitly to listen on another interface")
        return cls(
            address=address,
            bind=bind,
            secret=load_secret(s, path.parent),
            replay_window=s.float("replay_window_s", 5.0, lo=0.5, hi=300.0),
            rate_per_s=s.float("rate_per_s", 20.0, lo=0.1),
            burst=s.int("burst", 40, lo=1),
            error_replies_per_s=s.float("error_replies_per_s", 5.0, lo=0.0),
            queue=s.int("queue", 64, lo=1),
            max_per_tick=s.int("max_per_tick", 4, lo=1),
            max_sources=s.int("max_sources", 1024, lo=1),
            priority_queue=s.int("priority_queue", 16, lo=1, hi=1024),
            unverified_per_s=s.float("unverified_per_s", 2.0, lo=0.01),
            unverified_burst=s.int("unverified_burst", 5, lo=1),
            replay_state=_replay_state(root, s, path.parent),
            limit_by=s.str("limit_by", "ip", choices=LIMIT_BY),
        )


def _replay_state(root: Section, s: Section, base: Path) -> Path | None:
    """[control].replay_state ("" : none), else control-replay.txt in [server].log_dir."""
    if s.has("replay_state"):
        raw = s.str("replay_state")
        if not raw:
            return None
        p = Path(raw)
        return p if p.is_absolute() else (base / p).resolve()
    log_dir = root.sub("server", default_empty=True).table.get("log_dir")
    if not isinstance(log_dir, str) or not log_dir:
        return None
    d = Path(log_dir)
    return (d if d.is_absolute() else (base / d).resolve()) / "control-replay.txt"


class ReplayJournal:
    """The accepted nonces and stream counters on disk: `load` restores them into a guard
    and rewrites the file with those still remembered; `add` appends one line ("nonce t
    kill") and, when the request advanced its stream, one more ("s stream ctr"), flushed (a
    killed process loses none; a power loss may lose the last ones, which a reboot
    outlasts)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fh: Any = None
        self._lines = 0

    def load(self, guard: ReplayGuard, wall: float) -> int:
        """Restore the journal into `guard` (at wall time `wall`, s); returns how many."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            text = self.path.read_text() if self.path.exists() else ""
        except OSError as exc:
            raise ConfigError(f"[control].replay_state: cannot read {self.path}: "
                              f"{exc.strerror}") from exc
        for line in text.splitlines():
            parts = line.split()
            if len(parts) == 3 and parts[0] == "s" and re.fullmatch(r"[0-9a-f]{16}", parts[1]) \
                    and parts[2].isdigit():
                guard.restore_stream(parts[1], int(parts[2]))
                continue
            if len(parts) != 3 or not re.fullmatch(r"[0-9a-f]{16,64}", parts[0]):
                continue
            try:
                t = float(parts[1])
            except ValueError:
                continue
            guard.restore(parts[0], t, parts[2] == "1")
        kept = guard.remembered(wall)
        streams = guard.streams()
        self._rewrite(kept, streams)
        return len(kept) + len(streams)

    def _rewrite(self, entries: list[tuple[str, float, bool]],
                 streams: list[tuple[str, int]]) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            if self._fh is not None:
                self._fh.close()
            tmp.write_text("".join(f"s {sid} {c}\n" for sid, c in streams)
                           + "".join(f"{n} {t:.3f} {int(k)}\n" for n, t, k in entries))
            os.replace(tmp, self.path)
            self._fh = open(self.path, "a")
        except OSError as exc:
            raise ConfigError(f"[control].replay_state: cannot write {self.path}: "
                              f"{exc.strerror}") from exc
        self._lines = 0

    def add(self, nonce: str, t: float, kill: bool,
            stream: tuple[str, int] | None = None) -> bool:
        """Append one accepted nonce (and the counter its stream reached); False when the
        write failed."""
        if self._fh is None:
            return False
        line = f"{nonce} {t:.3f} {int(kill)}\n"
        if stream is not None:
            line += f"s {stream[0]} {stream[1]}\n"
        try:
            self._fh.write(line)
            self._fh.flush()
        except OSError:
            return False
        self._lines += 1
        return True

    def compact(self, guard: ReplayGuard, wall: float) -> None:
        if self._lines >= JOURNAL_COMPACT_LINES:
            try:
                self._rewrite(guard.remembered(wall), guard.streams())
            except ConfigError:
                self._lines = 0

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


class TokenBucket:
    """`rate` tokens per second up to `burst`; time is an argument (s)."""

    __slots__ = ("burst", "rate", "t", "tokens")

    def __init__(self, rate: float, burst: float, now: float) -> None:
        self.rate = rate
        self.burst = burst
        self.tokens = float(burst)
        self.t = now

    def take(self, now: float) -> bool:
        """Take a token at `now` (s) if there is one."""
        if self.peek(now):
            self.tokens -= 1.0
            return True
        return False

    def peek(self, now: float) -> bool:
        """Whether a token is there at `now` (s), without taking it."""
        dt = now - self.t
        if dt > 0:
            self.tokens = min(self.burst, self.tokens + dt * self.rate)
            self.t = now
        return self.tokens >= 1.0


@dataclass
class ControlStats:
    received: int = 0
    accepted: int = 0
    answered: int = 0
    rate_limited: int = 0
    dropped: int = 0
    queue_full: int = 0
    send_errors: int = 0
    priority: int = 0
    priority_full: int = 0
    unverified_shed: int = 0
    journal_errors: int = 0
    refused: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"received": self.received, "accepted": self.accepted,
                "answered": self.answered, "rate_limited": self.rate_limited,
                "dropped": self.dropped, "queue_full": self.queue_full,
                "send_errors": self.send_errors, "priority": self.priority,
                "priority_full": self.priority_full,
                "unverified_shed": self.unverified_shed, "journal_errors": self.journal_errors,
                "refused": dict(self.refused)}


def jsonable(obj: Any) -> Any:
    """numpy values -> lists/numbers, NaN/inf -> null: safe for `encode_reply`."""
    return json.loads(encode_json(obj))


class ControlPort:
    """Request handling without sockets: feed datagrams, call `process` once per tick.

    handler(cmd, args, now) -> (True, result dict) | (False, reason). send(data, addr).
    `now` is the monotonic clock (buckets), `wall` the Unix clock (request timestamps).
    `wall_clock` stamps every reply (`ts`), from which a client learns its clock's offset.
    """

    def __init__(self, cfg: ControlConfig, handler: Handler,
                 send: Callable[[bytes, Any], None], wall: float | None = None,
                 wall_clock: Callable[[], float] = time.time) -> None:
        self.cfg = cfg
        self.wall_clock = wall_clock
        self.handler = handler
        self.send = send
        self.guard = ReplayGuard(window=cfg.replay_window)
        self.stats = ControlStats()
        self.journal: ReplayJournal | None = None
        if cfg.replay_state is not None:
            self.journal = ReplayJournal(cfg.replay_state)
            n = self.journal.load(self.guard, time.time() if wall is None else wall)
            log.info("control: %d nonce(s) restored from %s", n, cfg.replay_state)
        self._queue: collections.deque[tuple[bytes, Any]] = collections.deque()
        self._lane: collections.deque[tuple[ControlRequest, Any]] = collections.deque()
        self._lane_nonces: set[str] = set()
        self._queued: dict[Any, int] = {}  # queued requests per source
        self._by_ip = cfg.limit_by == "ip"
        self._rate_limited = (f"rate limited: more than {cfg.rate_per_s:g} requests/s from "
                              "this source")  # formatted once: a flood must cost little
        self._buckets: collections.OrderedDict[Any, tuple[TokenBucket, TokenBucket]] = \
            collections.OrderedDict()
        # per host and port, whatever limit_by: datagrams that failed decoding or the MAC
        # (a forger on the operator's host does not shed the operator's own socket)
        self._unverified: collections.OrderedDict[Any, TokenBucket] = collections.OrderedDict()
        self._last_log: dict[str, float] = {}

    # -- ingress (cheap, from the socket reader) -------------------------------------------
    def on_datagram(self, data: bytes, addr: Any, now: float) -> None:
        self.stats.received += 1
        # decoding and the MAC cost ~15x a bucketed datagram: a host and port whose datagrams
        # keep failing them is shed unchecked until its budget refills, so a flood of forgeries
        # cannot outrun the reads in the slack and fill the socket buffer
        bad_bucket = self._unverified_bucket(addr, now)
        if not bad_bucket.peek(now):
            self.stats.unverified_shed += 1
            self.stats.dropped += 1
            return
        src = addr[0] if self._by_ip else addr
        req_bucket, err_bucket = self._bucket(src, now)
        c = _CMD_RE.search(data)
        if c is not None and c.group(1) in _SAFETY and \
                self._to_lane(data, addr, now, err_bucket, bad_bucket):
            return
        if not req_bucket.take(now):
            self.stats.rate_limited += 1
            self._quick_error(data, addr, now, err_bucket, self._rate_limited)
            return
        mine = self._queued.get(src, 0)
        # one source may hold at most an eighth of the queue: a flood of (even valid)
        # requests from a few sources leaves room for the operator's
        if len(self._queue) >= self.cfg.queue or mine >= max(1, self.cfg.queue // 8):
            self.stats.queue_full += 1
            self._quick_error(data, addr, now, err_bucket, "busy: request queue full, retry")
            return
        self._queue.append((data, addr))
        self._queued[src] = mine + 1

    def _to_lane(self, data: bytes, addr: Any, now: float, err_bucket: TokenBucket,
                 bad_bucket: TokenBucket) -> bool:
        """A datagram naming a safety command: into the lane if it is one, signed and its
        nonce new (True); refused if its MAC is bad, its nonce used or waiting, or the lane
        full (True; the replies within the source's error-reply bucket); else left to the
        general queue (False). A failed decoding or MAC takes a token of `bad_bucket`."""
        try:
            req = decode_request(data)
        except DecodeError:
            bad_bucket.take(now)
            return False
        if req.cmd not in SAFETY_COMMANDS:
            return False
        if not verify_request(self.cfg.secret, req):
            bad_bucket.take(now)
            self._refuse_quick(req, addr, now, err_bucket, "unauthenticated",
                               "unauthenticated: bad MAC (wrong secret?)")
            return True
        if req.nonce in self._lane_nonces or self.guard.used(req.nonce):
            self._refuse_quick(req, addr, now, err_bucket, "replayed",
                               "replayed request: nonce already used")
            return True
        if len(self._lane) >= self.cfg.priority_queue:
            self.stats.priority_full += 1
            self._refuse_quick(req, addr, now, err_bucket, "priority_full",
                               "busy: safety lane full, retry")
            return True
        self._lane.append((req, addr))
        self._lane_nonces.add(req.nonce)
        return True

    def _refuse_quick(self, req: ControlRequest, addr: Any, now: float,
                      bucket: TokenBucket, tag: str, reason: str) -> None:
        """Refuse a request read in the socket reader, the reply within `bucket`."""
        if bucket.take(now):
            self._refuse(addr, req.cmd, req.nonce, tag, reason, now)
        else:
            self.stats.refused[tag] = self.stats.refused.get(tag, 0) + 1
            self.stats.dropped += 1

    def _unverified_bucket(self, addr: Any, now: float) -> TokenBucket:
        return _tracked(self._unverified, addr, self.cfg.max_sources,
                        lambda: TokenBucket(self.cfg.unverified_per_s,
                                            self.cfg.unverified_burst, now))

    def _bucket(self, src: Any, now: float) -> tuple[TokenBucket, TokenBucket]:
        return _tracked(self._buckets, src, self.cfg.max_sources,
                        lambda: (TokenBucket(self.cfg.rate_per_s, self.cfg.burst, now),
                                 TokenBucket(self.cfg.error_replies_per_s,
                                             max(1.0, self.cfg.error_replies_per_s), now)))

    def _quick_error(self, data: bytes, addr: Any, now: float, bucket: TokenBucket,
                     reason: str) -> None:
        if not bucket.take(now):
            self.stats.dropped += 1
            return
        m = _NONCE_RE.search(data)
        c = _CMD_RE.search(data)
        self._reply(ControlReply(False, c.group(1).decode() if c else "",
                                 m.group(1).decode() if m else "", error=reason), addr)

    @property
    def pending(self) -> int:
        """Requests waiting in the general queue."""
        return len(self._queue)

    @property
    def pending_safety(self) -> int:
        """Signed safety requests waiting in their lane."""
        return len(self._lane)

    # -- per tick ----------------------------------------------------------------------------
    def process(self, now: float, wall: float, max_n: int | None = None,
                until: float | None = None,
                clock: Callable[[], float] | None = None) -> int:
        """Serve every request of the safety lane, then up to max_n (default max_per_tick)
        of the general queue; returns how many of the general queue. With `until` and
        `clock`: after the first of them, no further one once clock() has passed until (a
        status reply costs a few hundred us; a flood of valid requests must not push the
        next tick late)."""
        while self._lane:
            req, addr = self._lane.popleft()
            self._lane_nonces.discard(req.nonce)
            self.stats.priority += 1
            self._fresh_then_serve(req, addr, now, wall)
        if self.journal is not None:
            self.journal.compact(self.guard, wall)
        n = 0
        limit = self.cfg.max_per_tick if max_n is None else max_n
        while self._queue and n < limit:
            if n and until is not None and clock is not None and clock() >= until:
                break
            data, addr = self._queue.popleft()
            src = addr[0] if self._by_ip else addr
            left = self._queued.get(src, 1) - 1
            if left > 0:
                self._queued[src] = left
            else:
                self._queued.pop(src, None)
            self._handle(data, addr, now, wall)
            n += 1
        return n

    def _refuse(self, addr: Any, cmd: str, nonce: str, tag: str, reason: str,
                now: float) -> None:
        self.stats.refused[tag] = self.stats.refused.get(tag, 0) + 1
        if now - self._last_log.get(tag, -1e9) >= 1.0:
            self._last_log[tag] = now
            log.warning("control request from %s refused (%s): %s", _fmt(addr), tag, reason)
        self._reply(ControlReply(False, cmd, nonce, error=reason), addr)

    def _handle(self, data: bytes, addr: Any, now: float, wall: float) -> None:
        try:
            req = decode_request(data)
        except DecodeError as exc:
            self._unverified_bucket(addr, now).take(now)
            c = _CMD_RE.search(data)
            m = _NONCE_RE.search(data)
            self._refuse(addr, c.group(1).decode() if c else "",
                         m.group(1).decode() if m else "", exc.reason, str(exc), now)
            return
        if not verify_request(self.cfg.secret, req):
            self._unverified_bucket(addr, now).take(now)
            self._refuse(addr, req.cmd, req.nonce, "unauthenticated",
                         "unauthenticated: bad MAC (wrong secret?)", now)
            return
        self._fresh_then_serve(req, addr, now, wall)

    def _fresh_then_serve(self, req: ControlRequest, addr: Any, now: float,
                          wall: float) -> None:
        """A signed request: freshness and replay (journalled), then the handler."""
        stale = self.guard.check(req, wall)
        if stale is not None:
            self._refuse(addr, req.cmd, req.nonce,
                         "replayed" if stale.startswith("replayed") else "stale", stale, now)
            return
        if self.journal is not None and self.guard.accepted is not None \
                and not self.journal.add(*self.guard.accepted,
                                         stream=self.guard.accepted_stream):
            self.stats.journal_errors += 1
        if abs(req.ts - wall) > self.guard.window:
            log.warning("control kill from %s accepted with a timestamp %+.1f s off the "
                        "server clock (check the operator PC's clock)", _fmt(addr),
                        req.ts - wall)
        self.stats.accepted += 1
        try:
            ok, result = self.handler(req.cmd, dict(req.args), now)
        except Exception as exc:
            log.exception("control handler failed for %s", req.cmd)
            ok, result = False, f"internal error: {type(exc).__name__}: {exc}"
        if req.cmd not in ("status", "list", "queue"):
            log.info("control %s %s from %s -> %s", req.cmd, req.args or "", _fmt(addr),
                     "ok" if ok else result)
        if ok:
            rep = ControlReply(True, req.cmd, req.nonce,
                               result=jsonable(result if isinstance(result, dict) else {}))
        else:
            rep = ControlReply(False, req.cmd, req.nonce, error=str(result))
        self._reply(rep, addr)

    def _reply(self, rep: ControlReply, addr: Any) -> None:
        rep = dataclasses.replace(rep, ts=round(self.wall_clock(), 6))
        data = encode_reply(rep, self.cfg.secret)
        if len(data) > MAX_REPLY:
            data = encode_reply(ControlReply(False, rep.cmd, rep.nonce, ts=rep.ts,
                                             error=f"reply too large ({len(data)} bytes)"),
                                self.cfg.secret)
        self.stats.answered += 1
        try:
            self.send(data, addr)
        except OSError:
            self.stats.send_errors += 1


def _tracked(table: collections.OrderedDict[Any, _T], key: Any, limit: int,
             make: Callable[[], _T]) -> _T:
    """table[key], made by make() when absent; the oldest entry forgotten beyond `limit`."""
    v = table.get(key)
    if v is None:
        v = table[key] = make()
        if len(table) > limit:
            table.popitem(last=False)
    return v


def _fmt(addr: Any) -> str:
    if isinstance(addr, tuple) and len(addr) >= 2:
        return f"{addr[0]}:{addr[1]}"
    return str(addr)


class ControlServer:
    """The UDP socket of a `ControlPort`, read by the flight server in the slack after a
    tick (`read`), never by a loop reader: a flood of datagrams then costs at most the slack
    it is given, never the tick's schedule, and what the slack cannot read the kernel drops
    once the socket buffer (`rcvbuf` bytes; None: the system default) is full."""

    def __init__(self, port: ControlPort, clock: Callable[[], float] = time.monotonic,
                 max_per_read: int = 16, rcvbuf: int | None = None) -> None:
        self.port = port
        self.clock = clock
        self.max_per_read = max_per_read
        host, p = port.cfg.bind
        fam = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(fam, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        if rcvbuf is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.bind((host, p))
        port.send = self._send

    def _send(self, data: bytes, addr: Any) -> None:
        try:
            self.sock.sendto(data, addr)
        except BlockingIOError:
            self.port.stats.send_errors += 1

    def read(self, until: float = math.inf) -> int:
        """Read queued datagrams into the port: at most `max_per_read`, and after the first
        none once clock() has passed `until` (s). Returns how many were read."""
        sock = self.sock
        clock = self.clock
        n = 0
        for i in range(self.max_per_read):
            if i and clock() >= until:
                break
            try:
                data, addr = sock.recvfrom(8192)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable from an earlier reply
                continue
            n += 1
            self.port.on_datagram(data, addr, clock())
        return n

    def readable(self) -> None:
        """`read` without a time limit (for a loop reader or a test)."""
        self.read()

    def close(self) -> None:
        self.sock.close()
        if self.port.journal is not None:
            self.port.journal.close()
