"""The service's input reader tells the core how far the mocap stream has been read, and the
core's filter never runs past that (poses that arrive between the read before a tick and
the tick are read after it; without the horizon a quarter of the loopback poses were stale)."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from flight_server.core import READ_HORIZON_MAX_S, FlightCore, build_core
from flight_server.shell import HORIZON_MARGIN, FlightService, ServiceConfig
from hil import DEFAULT_CONFIG
from tests.support.netconfig import write_service_config


class _Core:
    def __init__(self) -> None:
        self.horizons: list[float] = []

    def mocap_read_until(self, t: float) -> None:
        self.horizons.append(t)


@dataclass
class _Bench:
    """A service's mocap reader on a loopback socket: `send(n)` queues n datagrams, `read`
    reads (arrival times in `got`), `horizons` what the core was told."""

    read: Callable[..., None]
    got: list[float]
    horizons: list[float]
    send: Callable[[int], None]


@pytest.fixture
def bench(tmp_path: Path) -> Iterator[_Bench]:
    cfgp = tmp_path / "svc.toml"
    write_service_config(cfgp, "reader-test-secret-0123456")
    core = _Core()
    svc = FlightService(ServiceConfig.load(cfgp), core)  # type: ignore[arg-type]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        got: list[float] = []

        def send(n: int) -> None:
            for _ in range(n):
                tx.sendto(b"x", rx.getsockname())
            time.sleep(0.05)    # loopback delivery

        yield _Bench(svc._reader(rx, lambda d, t: got.append(t), "mocap_datagrams",
                                 core.mocap_read_until), got, core.horizons, send)


def test_reader_reports_the_horizon_when_the_socket_is_empty(bench: _Bench) -> None:
    bench.send(3)
    t0 = time.monotonic()
    bench.read()
    t1 = time.monotonic()
    assert len(bench.got) == 3 and len(bench.horizons) == 1
    h = bench.horizons[0]
    # found empty after the three were read: the horizon is past them, before the call's end
    assert max(bench.got) - HORIZON_MARGIN <= h <= t1 - HORIZON_MARGIN
    assert h >= t0 - HORIZON_MARGIN
    bench.read()                # nothing queued: the horizon moves on
    assert len(bench.horizons) == 2 and bench.horizons[1] >= h


def test_reader_stopped_with_datagrams_left_reports_the_last_arrival(bench: _Bench) -> None:
    bench.send(70)
    bench.read()                # at most 64 per call
    assert len(bench.got) == 64 and bench.horizons == [bench.got[-1]]
    bench.read(until=0.0)       # past its deadline with no minimum: reads nothing, says nothing
    assert len(bench.got) == 64 and len(bench.horizons) == 1
    bench.read()
    assert len(bench.got) == 70 and bench.horizons[-1] > bench.got[-1] - HORIZON_MARGIN


def test_core_ignores_a_horizon_that_is_old_or_ahead() -> None:
    core: FlightCore = build_core(DEFAULT_CONFIG)
    assert core._read_horizon(1.0) is None                  # never told: run to the tick time
    core.mocap_read_until(0.9997)
    assert core._read_horizon(1.0) == 0.9997
    assert core._read_horizon(0.9990) is None               # at or past the tick: the tick time
    assert core._read_horizon(0.9997 + READ_HORIZON_MAX_S + 1e-4) is None   # stopped reading
    est = core.ukf
    est.step(np.zeros(3), 1.0, core._read_horizon(1.0))
    assert not est.initialized                              # no pose yet; the step is harmless
