"""Authentication of the DAC link (optional): a per-rig key, a DAC session, a MAC per datagram.

With a key (`[dac_link]` secret, secret_file or secret_env), every DAC command and DAC sync
travels sealed:

    sealed = message || session (8 bytes, big-endian) || tag (16 bytes)
    tag    = HMAC-SHA256(key, DOMAIN || message || session)[:16]

`message` is the plain msgpack of protocol.dac. `session` is a random 64-bit number the DAC
draws when it starts (each restart draws a new one): its syncs carry it, and the server's
commands carry the session of the syncs it locked to. A receiver with a key drops (and
counts) a datagram without a valid tag before decoding it. Replays are refused by content:

- the server (`SyncGuard`) takes a sync of the current session only if its cycle is newer
  than every cycle accepted before; a sync of a new session (the DAC restarted) starts it;
  a sync of a session seen before and left is a replay;
- the DAC (`CommandGuard`) takes a command only for its own session and only if its
  `sent_at` (the server's monotonic clock) is later than the last one accepted, so an old
  command sent again never replaces a newer one; a server restart on the same host keeps
  its monotonic clock (after a host reboot, restart the DAC too).

The tag is 128 bits (MAVLink 2 signs with 48; a DAC datagram is worth forging for one cycle
only, the key never leaves the two ends). Without a key the link is plain (the emulator's
default; docs/protocol.md).
"""

from __future__ import annotations

import hashlib
import hmac
from collections import OrderedDict

from protocol.errors import DecodeError

DOMAIN = b"dac-link\x00"
TAG = 16
SESSION = 8
OVERHEAD = SESSION + TAG
"""Bytes a sealed datagram adds to its message."""
MAX_SESSIONS = 64
"""Past DAC sessions a SyncGuard remembers (their syncs are replays)."""


def tag(key: bytes, message: bytes, session: int) -> bytes:
    """The 16-byte tag of `message` in DAC session `session` (u64)."""
    return hmac.new(key, DOMAIN + message + session.to_bytes(SESSION, "big"),
                    hashlib.sha256).digest()[:TAG]


def seal(key: bytes, message: bytes, session: int) -> bytes:
    """`message` sealed for session `session` (u64): message || session || tag."""
    s = session.to_bytes(SESSION, "big")
    return message + s + hmac.new(key, DOMAIN + message + s, hashlib.sha256).digest()[:TAG]


def unseal(key: bytes, data: bytes) -> tuple[bytes, int]:
    """(message, session) of a sealed datagram; DecodeError("unauthenticated") when it is
    too short or its tag does not verify (compared in constant time)."""
    if len(data) <= OVERHEAD:
        raise DecodeError("unauthenticated", f"{len(data)} bytes: no room for the session "
                          "and tag of an authenticated DAC link")
    message, s, t = data[:-OVERHEAD], data[-OVERHEAD:-TAG], data[-TAG:]
    expected = hmac.new(key, DOMAIN + message + s, hashlib.sha256).digest()[:TAG]
    if not hmac.compare_digest(expected, t):
        raise DecodeError("unauthenticated", "bad tag (wrong key, or not from the DAC link)")
    return message, int.from_bytes(s, "big")


class SyncGuard:
    """The server's view of the DAC's sessions: which authenticated syncs are new.

    `check(session, cycle)` -> None (accept: the newest sync of the current session, or the
    first of a new session) or the reason it is a replay. `session` is the session of the
    newest accepted sync (None before the first): the server seals its commands with it.
    """

    def __init__(self) -> None:
        self.session: int | None = None
        self.newest = -1
        self._past: OrderedDict[int, None] = OrderedDict()
        self.restarts = 0

    def check(self, session: int, cycle: int) -> str | None:
        if session == self.session:
            if cycle <= self.newest:
                return (f"replayed sync: cycle {cycle} is not after {self.newest} of this DAC "
                        "session")
            self.newest = cycle
            return None
        if session in self._past:
            return "replayed sync: a DAC session that has ended"
        if self.session is not None:
            self._past[self.session] = None
            while len(self._past) > MAX_SESSIONS:
                self._past.popitem(last=False)
            self.restarts += 1
        self.session, self.newest = session, cycle
        return None


class CommandGuard:
    """The DAC's check of authenticated commands: its own session, `sent_at` increasing.

    `check(session, sent_at)` -> None (accept) or the reason it is refused.
    """

    def __init__(self, session: int) -> None:
        self.session = session
        self.last_sent_at = float("-inf")

    def check(self, session: int, sent_at: float) -> str | None:
        if session != self.session:
            return "command for another DAC session (sent before the DAC restarted?)"
        if not sent_at > self.last_sent_at:
            return "replayed command: sent_at not after the last command accepted"
        self.last_sent_at = sent_at
        return None
