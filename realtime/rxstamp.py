"""Kernel receive time stamps of UDP datagrams (SO_TIMESTAMPNS) on the monotonic clock.

A busy loop reads a datagram some time after it arrived; judging it by the time of the read
charges the reader's own delays to the sender. With SO_TIMESTAMPNS the kernel stamps each
datagram on arrival (CLOCK_REALTIME); `RxStamper` maps the stamp to CLOCK_MONOTONIC with an
offset refreshed once a second (the tightest of three back-to-back readings) and never
returns a time later than the read. Shared by the flight server (mocap, DAC sync) and the
plant emulator (DAC commands). Linux; elsewhere `enable` returns False and reads are stamped
when read. Where no socket of the host had stamping on, the kernel turns it on through a
deferred work item: datagrams arriving before that are stamped when read (its own fallback),
so the first few after `enable` may carry read times, as without stamps.
"""

from __future__ import annotations

import socket
import struct
import sys
import time
from typing import Any

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux asm-generic value
SCM_TIMESTAMPNS = SO_TIMESTAMPNS
TIMESPEC = struct.Struct("@qq")  # struct timespec on 64-bit Linux
ANCILLARY_SIZE = socket.CMSG_SPACE(TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0


def enable(sock: socket.socket) -> bool:
    """Ask the kernel to stamp the datagrams of `sock`; False where it cannot."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def realtime_offset() -> float:
    """CLOCK_REALTIME - CLOCK_MONOTONIC (s), the tightest of a few back-to-back readings."""
    best = (float("inf"), 0.0)
    for _ in range(3):
        m0 = time.monotonic()
        r = time.clock_gettime(time.CLOCK_REALTIME)
        m1 = time.monotonic()
        if m1 - m0 < best[0]:
            best = (m1 - m0, r - 0.5 * (m0 + m1))
    return best[1]


def kernel_time(cmsgs: list[tuple[int, int, Any]], offset: float) -> float | None:
    """The monotonic arrival time (s) in a recvmsg ancillary list, None without a stamp."""
    for level, kind, raw in cmsgs:
        if level == socket.SOL_SOCKET and kind == SCM_TIMESTAMPNS and len(raw) >= TIMESPEC.size:
            sec, nsec = TIMESPEC.unpack_from(raw)
            return float(sec + nsec * 1e-9 - offset)
    return None


class RxStamper:
    """Reads datagrams with their arrival time on the monotonic clock."""

    def __init__(self, refresh_s: float = 1.0) -> None:
        self.refresh_s = refresh_s
        self.offset = realtime_offset()
        self._next_refresh = time.monotonic() + refresh_s
        self.kernel_stamps = 0

    def refresh(self, now: float) -> None:
        """Refresh the clock offset when it is due (now: monotonic s)."""
        if now >= self._next_refresh:
            self._next_refresh = now + self.refresh_s
            self.offset = realtime_offset()

    def recv(self, sock: socket.socket, bufsize: int) -> tuple[bytes, float]:
        """One datagram and its arrival time (s, monotonic; the read time without a kernel
        stamp). Raises what `recvmsg` raises (BlockingIOError when none is queued)."""
        data, cmsgs, _flags, _addr = sock.recvmsg(bufsize, ANCILLARY_SIZE)
        t = time.monotonic()
        tk = kernel_time(cmsgs, self.offset)
        if tk is not None:
            self.kernel_stamps += 1
            if tk < t:  # never in the future (offset refresh rounding)
                t = tk
        return data, t
