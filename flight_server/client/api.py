"""A Python client of the control port, for scripts and notebooks.

    from flight_server.client import FlightClient
    fc = FlightClient("configs/emulator.toml")
    fc.arm(); fc.takeoff(); fc.wait_for("HOVER", timeout=10.0)
    fc.land(); fc.wait_for("LANDED", timeout=15.0)

Every request is signed with the config's secret (protocol.control) and only a reply
signed with it for one of the request's nonces is believed. `call` is the one request path
(flightctl uses it too): an unanswered request is re-sent with a fresh nonce and timestamp
(`retries` times, a late reply to an earlier attempt counts), a "busy" or "rate limited"
reply is retried after a back-off for up to `busy_for` s. A refusal raises `ControlError`
with the server's reason; no verified reply raises `NoReply`.

Every request of a process belongs to one stream (`protocol.RequestStream`: a random id and
a counter the server holds it to, so a captured request never replays) and is stamped with
the server's clock as this process knows it: each verified reply carries the server's time,
and `ClockOffset` keeps the difference, so an operator PC whose clock is off by minutes
still passes the server's 5 s freshness window. A "stale" refusal (the offset not yet
known, or the clock stepped) and a counter refusal (two requests of the stream reordered
on the wire) are re-sent once at once, with the corrected stamp and a new counter.
"""

from __future__ import annotations

import hmac
import os
import socket
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from flight_server.shell import Address, ControlConfig
from protocol import (
    COUNTER_REPLAY,
    ControlReply,
    DecodeError,
    RequestStream,
    decode_reply,
    encode_request,
    make_request,
    verify_reply,
)

BUSY_FOR = 5.0  # s; how long "busy" / "rate limited" replies are retried
BUSY_BACKOFF = (0.02, 0.25)  # s; first and largest wait before a retry on "busy"
RETRY_ON = ("busy", "rate limited")
RESEND_ONCE = ("stale request", COUNTER_REPLAY)
"""Refusals a new attempt answers (the stamp and the counter are new), re-sent once."""


class ClockOffset:
    """The server's Unix clock minus this host's (s), from verified replies: the reply's
    `ts` against the midpoint of the request's send and the reply's arrival (good to half
    the round trip, ~ms, against a 5 s window)."""

    def __init__(self) -> None:
        self.offset = 0.0
        self.samples = 0

    def now(self) -> float:
        """This host's clock, corrected to the server's (Unix s)."""
        return time.time() + self.offset

    def learn(self, server_ts: float, sent: float, received: float) -> None:
        """One reply: `server_ts` its stamp, `sent`/`received` this host's clock (s)."""
        self.offset = server_ts - 0.5 * (sent + received)
        self.samples += 1


_lock = threading.Lock()
_stream: tuple[int, RequestStream] | None = None
_clocks: dict[Address, ClockOffset] = {}


def process_stream() -> RequestStream:
    """This process's request stream (a new one after a fork)."""
    global _stream
    with _lock:
        if _stream is None or _stream[0] != os.getpid():
            _stream = (os.getpid(), RequestStream())
        return _stream[1]


def server_clock(address: Address) -> ClockOffset:
    """What this process knows of the clock of the server at `address`."""
    with _lock:
        c = _clocks.get(address)
        if c is None:
            c = _clocks[address] = ClockOffset()
        return c


class NoReply(Exception):
    """The server did not answer any attempt (with a reply signed with the secret)."""


class ControlError(Exception):
    """The server refused a request: `cmd` and the server's `reason`."""

    def __init__(self, cmd: str, reason: str) -> None:
        super().__init__(f"{cmd} refused: {reason}")
        self.cmd = cmd
        self.reason = reason


class WaitTimeout(TimeoutError):
    """`wait_for` saw no wanted mode in time; `status` is the last status seen."""

    def __init__(self, message: str, status: dict[str, Any]) -> None:
        super().__init__(message)
        self.status = status


def _is_busy(rep: ControlReply) -> bool:
    return not rep.ok and (rep.error or "").startswith(RETRY_ON)


def call(address: Address, secret: bytes, cmd: str, args: dict[str, Any] | None = None, *,
         timeout: float = 0.5, retries: int = 2, busy_for: float = BUSY_FOR,
         forged: list[int] | None = None) -> ControlReply:
    """Send one request; retry with a fresh nonce on timeout (`retries` times) and on a
    "busy" / "rate limited" reply (for `busy_for` s, backing off). Only replies signed with
    `secret` for one of the attempts' nonces count; others are ignored (their number is
    added to forged[0] when given). Returns the last reply; raises NoReply."""
    host, port = address
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    nonces: set[str] = set()
    busy_until = time.monotonic() + busy_for
    backoff = BUSY_BACKOFF[0]
    last_busy: ControlReply | None = None
    bad = 0
    resent = False
    stream = process_stream()
    clock = server_clock(address)
    with socket.socket(fam, socket.SOCK_DGRAM) as sock:
        sock.connect((host, port))
        attempt = 0
        while attempt <= retries:
            rep = _attempt(sock, secret, cmd, args, timeout, nonces, stream, clock)
            if isinstance(rep, int):
                bad += rep
                attempt += 1
                continue
            if not resent and not rep.ok and (rep.error or "").startswith(RESEND_ONCE):
                resent = True
                continue
            if not _is_busy(rep):
                if forged is not None:
                    forged[0] += bad
                return rep
            last_busy = rep
            if time.monotonic() + backoff > busy_until:
                break
            time.sleep(backoff)
            backoff = min(BUSY_BACKOFF[1], 2.0 * backoff)
    if forged is not None:
        forged[0] += bad
    if last_busy is not None:
        return last_busy
    extra = (f"; {bad} reply(ies) not signed with this config's secret ignored (a wrong "
             f"secret, or forged)") if bad else ""
    raise NoReply(f"no reply from {host}:{port} to {cmd!r} after {retries + 1} "
                  f"attempt(s){extra}")


def _attempt(sock: socket.socket, secret: bytes, cmd: str, args: dict[str, Any] | None,
             timeout: float, nonces: set[str], stream: RequestStream,
             clock: ClockOffset) -> ControlReply | int:
    """One request and its wait: the first authentic reply to any of `nonces` (its `ts`
    teaches `clock`), else the number of unauthenticated replies seen before the timeout."""
    bad = 0
    with stream.lock:  # sent in counter order, whichever thread asks
        req = make_request(secret, cmd, args or {}, ts=clock.now(), stream=stream.id,
                           ctr=stream.next())
        nonces.add(req.nonce)
        sent = time.time()
        try:
            sock.send(encode_request(req))
        except OSError:
            failed = True
        else:
            failed = False
    if failed:
        time.sleep(timeout)
        return bad
    end = time.monotonic() + timeout
    while (left := end - time.monotonic()) > 0:
        sock.settimeout(left)
        try:
            data = sock.recv(70000)
        except TimeoutError:
            break
        except OSError:  # ICMP port unreachable: nobody listens (yet)
            time.sleep(max(0.0, min(left, 0.05)))
            continue
        try:
            rep = decode_reply(data)
        except DecodeError:
            bad += 1
            continue
        if not verify_reply(secret, data):
            bad += 1
            continue
        if rep.nonce in nonces:
            if rep.ts is not None and rep.nonce == req.nonce:  # this attempt's round trip
                clock.learn(rep.ts, sent, time.time())
            return rep
    return bad


def client_address(address: Address) -> Address:
    """Where a client sends: a wildcard bind address (0.0.0.0, ::) means this host."""
    if address[0] in ("0.0.0.0", "::"):
        return ("127.0.0.1", address[1])
    return address


def base_mode(mode: str) -> str:
    """'TRACKING(saccade)' -> 'TRACKING'."""
    return mode.split("(", 1)[0]


class FlightClient:
    """The control port of one flight server, as methods.

    config_path: a server config; its [network].control and [control] secret are used.
    timeout: s per attempt. retries: re-sends on timeout. busy_for: s of retrying "busy".
    Every command method returns the server's result (a dict) or raises ControlError or
    NoReply. Safe to share between threads (each request has its own socket).
    """

    def __init__(self, config_path: str | Path, *, address: Address | None = None,
                 timeout: float = 0.5, retries: int = 2, busy_for: float = BUSY_FOR) -> None:
        cfg = ControlConfig.load(config_path)
        self.address: Address = client_address(address or cfg.address)
        self._secret = cfg.secret
        self.timeout = timeout
        self.retries = retries
        self.busy_for = busy_for

    @classmethod
    def connect(cls, address: Address, secret: bytes, **kw: Any) -> FlightClient:
        """A client for `address` with `secret`, without a config file."""
        self = cls.__new__(cls)
        self.address = client_address(address)
        self._secret = secret
        self.timeout = float(kw.pop("timeout", 0.5))
        self.retries = int(kw.pop("retries", 2))
        self.busy_for = float(kw.pop("busy_for", BUSY_FOR))
        if kw:
            raise TypeError(f"unknown argument(s) {sorted(kw)}")
        return self

    def uses_secret(self, secret: bytes) -> bool:
        """Whether requests are signed with `secret` (constant time)."""
        return hmac.compare_digest(self._secret, secret)

    def __repr__(self) -> str:
        return f"FlightClient({self.address[0]}:{self.address[1]})"

    # -- requests ------------------------------------------------------------------------------
    def reply(self, cmd: str, args: dict[str, Any] | None = None) -> ControlReply:
        """The verified reply to one request (ok or not); raises NoReply."""
        return call(self.address, self._secret, cmd, args, timeout=self.timeout,
                    retries=self.retries, busy_for=self.busy_for)

    def request(self, cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
        """The result of one request; raises ControlError on a refusal, NoReply."""
        rep = self.reply(cmd, args)
        if not rep.ok:
            raise ControlError(cmd, rep.error or "error")
        return rep.result or {}

    # -- commands ------------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """Mode, timing, mocap, DAC and estimate (SI units; docs/protocol.md)."""
        return self.request("status")

    def list(self) -> list[dict[str, Any]]:
        """The trajectory library: one dict per trajectory (name, duration_s, policy ...)."""
        res = self.request("list")
        items = res.get("trajectories", [])
        return [x if isinstance(x, dict) else {"name": str(x)} for x in items]

    def mode(self) -> str:
        """The current mode, e.g. 'HOVER' or 'TRACKING(saccade)'."""
        return str(self.status().get("mode", ""))

    def arm(self) -> dict[str, Any]:
        return self.request("arm")

    def disarm(self) -> dict[str, Any]:
        return self.request("disarm")

    def takeoff(self) -> dict[str, Any]:
        return self.request("takeoff")

    def hover(self) -> dict[str, Any]:
        return self.request("hover")

    def fly(self, name: str, *more: str, controller: str | None = None,
            rate_hz: int | None = None) -> dict[str, Any]:
        """Fly library trajectory `name` (controller 'nn' or 'baseline'; the server's
        default when None) at `rate_hz` (Hz; the server's default when None). From HOVER
        it flies the trajectory's airborne part from the hover point; `more` names queue
        after it (`fly("saccade", "flip", "circle")`)."""
        args: dict[str, Any] = {"name": " ".join((name, *more))}
        if controller is not None:
            args["controller"] = controller
        if rate_hz is not None:
            args["rate_hz"] = rate_hz
        return self.request("fly", args)

    def queue(self) -> dict[str, Any]:
        """The primitive flying now ("current", None) and the names queued after it."""
        return self.request("queue")

    def reload(self) -> dict[str, Any]:
        """Read the server's references and policies folders again (refused unless the robot
        is on the ground and disarmed): {"added", "removed", "changed", "references",
        "policies"}, trajectory names."""
        return self.request("reload")

    def land(self) -> dict[str, Any]:
        return self.request("land")

    def heartbeat(self) -> dict[str, Any]:
        """Tell the server's operator watchdog the operator is there ({"mode",
        "operator_timeout_s"}; with `[watchdogs] operator_timeout_ms` set, a flight lands
        when no request but status, list or queue came for that long)."""
        return self.request("heartbeat")

    def abort(self) -> dict[str, Any]:
        return self.request("abort")

    def kill(self) -> dict[str, Any]:
        return self.request("kill")

    def reset(self) -> dict[str, Any]:
        return self.request("reset")

    def wait_for(self, mode: str | Iterable[str], timeout: float = 30.0,
                 poll: float = 0.05) -> dict[str, Any]:
        """Poll `status` every `poll` s until the mode is `mode` (or one of them; 'TRACKING'
        matches 'TRACKING(saccade)'); returns that status. Raises WaitTimeout after
        `timeout` s, NoReply when the server stops answering."""
        wanted = {mode} if isinstance(mode, str) else set(mode)
        end = time.monotonic() + timeout
        while True:
            st = self.status()
            m = str(st.get("mode", ""))
            if m in wanted or base_mode(m) in wanted:
                return st
            if time.monotonic() >= end:
                raise WaitTimeout(f"mode {m} after {timeout:g} s, waiting for "
                                  f"{', '.join(sorted(wanted))}", st)
            time.sleep(poll)


__all__ = [
    "BUSY_BACKOFF",
    "BUSY_FOR",
    "RETRY_ON",
    "ControlError",
    "FlightClient",
    "NoReply",
    "WaitTimeout",
    "base_mode",
    "call",
    "client_address",
]
