"""Loopback ports of a HIL run (hil.runconfig.free_udp_ports)."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from hil import runconfig
from hil.runconfig import free_udp_ports


def test_ports_are_distinct_free_and_outside_the_ephemeral_range() -> None:
    lo, hi = runconfig._ephemeral_range()
    for _ in range(20):
        ports = free_udp_ports(4)
        assert len(set(ports)) == 4
        assert all(not lo <= p <= hi for p in ports)
        for p in ports:
            for kind in (socket.SOCK_DGRAM, socket.SOCK_STREAM):
                s = socket.socket(socket.AF_INET, kind)
                s.bind(("127.0.0.1", p))
                s.close()


def test_a_port_taken_is_not_handed_out(monkeypatch: pytest.MonkeyPatch,
                                        tmp_path: Path) -> None:
    """A held port inside the pool (the range below a pretended ephemeral range that starts
    just above it) is never handed out, in many draws."""
    held = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    held.bind(("127.0.0.1", 11000))    # a port below the real ephemeral range
    port = 11000
    rng = tmp_path / "range"
    rng.write_text(f"{port + 1}\t65535\n")          # pool: 10000 .. port
    monkeypatch.setattr(runconfig, "EPHEMERAL_RANGE_FILE", rng)
    try:
        for _ in range(200):
            ports = free_udp_ports(3)
            assert len(set(ports)) == 3 and port not in ports
            assert all(10000 <= p <= port for p in ports)
    finally:
        held.close()
