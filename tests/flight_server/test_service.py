"""The service's input reader tells the core how far the mocap stream has been read, and the
core's filter never runs past that (poses that arrive between the read before a tick and
the tick are read after it; without the horizon a quarter of the loopback poses were stale)."""

from __future__ import annotations

import math
import socket
import time
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from flight_server.core import READ_HORIZON_MAX_S, FlightCore, build_core
from flight_server.shell import (
    HORIZON_MARGIN,
    LATE_TICK_READS,
    FlightService,
    ServiceConfig,
    SourceFilter,
)
from hil import DEFAULT_CONFIG
from protocol import ConfigError
from tests.support.netconfig import write_service_config


class _Core:
    def __init__(self) -> None:
        self.horizons: list[float] = []

    def mocap_read_until(self, t: float) -> None:
        self.horizons.append(t)

    def status(self, now: float) -> dict[str, object]:
        return {"mode": "IDLE"}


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


# ----------------------------------------------------------------------- sender checks
def test_source_entries_parse_and_match() -> None:
    f = SourceFilter.parse(["10.0.0.7", "10.0.1.0/24", "10.0.2.9:51001", "[fe80::1]:52001",
                            "::1"], "t")
    assert f.allows(("10.0.0.7", 1234)) and f.allows(("10.0.1.200", 9))
    assert f.allows(("10.0.2.9", 51001)) and not f.allows(("10.0.2.9", 51002))
    assert f.allows(("fe80::1", 52001, 0, 0)) and not f.allows(("fe80::1", 1, 0, 0))
    assert f.allows(("::1", 5)) and f.allows(("::ffff:10.0.0.7", 5))
    assert not f.allows(("10.0.0.8", 1234)) and not f.allows(("junk", 1))
    for bad in (["10.0.0.300"], ["10.0.0.7:0"], [], "10.0.0.7", [5], ["[fe80::1"]):
        with pytest.raises(ConfigError):
            SourceFilter.parse(bad, "[network].mocap_sources")


def _net_config(path: Path, extra: str = "", mocap: str = "127.0.0.1:51001",
                sync: str = "127.0.0.1:52001", dac: str = "127.0.0.1:52000") -> Path:
    path.write_text(f'[network]\nmocap = "{mocap}"\ndac_command = "{dac}"\n'
                    f'dac_sync = "{sync}"\ncontrol = "127.0.0.1:53000"\n{extra}'
                    '[control]\nsecret = "source-test-secret-0123456"\n')
    return path


def test_loopback_links_accept_loopback_senders_by_default(tmp_path: Path) -> None:
    cfg = ServiceConfig.load(_net_config(tmp_path / "a.toml"))
    assert cfg.mocap_sources.allows(("127.0.0.1", 40000))
    assert not cfg.mocap_sources.allows(("10.0.0.9", 40000))
    assert cfg.dac_sync_sources.allows(("127.0.0.1", 40001))


def test_a_link_open_to_a_network_must_name_its_senders(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="mocap_sources"):
        ServiceConfig.load(_net_config(tmp_path / "a.toml", mocap="0.0.0.0:51001"))
    # the DAC-sync list defaults to the DAC the commands go to
    cfg = ServiceConfig.load(_net_config(
        tmp_path / "b.toml", 'mocap_sources = ["192.168.10.10"]\n', mocap="0.0.0.0:51001",
        sync="0.0.0.0:52001", dac="192.168.10.20:52000"))
    assert cfg.dac_sync_sources.allows(("192.168.10.20", 52001))
    assert not cfg.dac_sync_sources.allows(("192.168.10.21", 52001))
    assert cfg.mocap_sources.allows(("192.168.10.10", 1))
    assert not cfg.mocap_sources.allows(("127.0.0.1", 1))   # an explicit list is all there is


def test_the_control_socket_gets_its_deep_buffer(tmp_path: Path) -> None:
    """[server] control_rcvbuf_kb reaches the control socket (4 MiB by default: a flood
    through a host stall), as far as net.core.rmem_max lets it."""
    from flight_server.shell import ControlPort, ControlServer

    cfg = ServiceConfig.load(_net_config(tmp_path / "a.toml"))
    assert cfg.control_rcvbuf == 4096 * 1024
    small = tmp_path / "c.toml"
    small.write_text(_net_config(tmp_path / "d.toml").read_text()
                     + "[server]\ncontrol_rcvbuf_kb = 64\n")
    cfg = ServiceConfig.load(small)
    assert cfg.control_rcvbuf == 64 * 1024
    port = ControlPort(cfg.control, lambda c, a, n: (True, {}), lambda d, a: None)
    rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    for want in (64 * 1024, 4096 * 1024):
        server = ControlServer(port, rcvbuf=want)
        try:
            got = server.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        finally:
            server.sock.close()
        assert got == 2 * min(want, rmem_max)   # Linux doubles it for its bookkeeping


def test_lab_config_names_its_senders() -> None:
    from protocol import REPO

    net = tomllib.loads((REPO / "configs" / "lab.toml").read_text())["network"]
    assert SourceFilter.parse(net["mocap_sources"], "mocap").rules
    assert SourceFilter.parse(net["dac_sync_sources"], "dac_sync").rules


@pytest.fixture
def gated(tmp_path: Path) -> Iterator[tuple[FlightService, socket.socket, list[bytes],
                                            Callable[[str, int], None]]]:
    """A service reading a loopback socket that accepts 127.0.0.1 only; send(host, n)
    queues n datagrams from host."""
    cfgp = _net_config(tmp_path / "g.toml", 'mocap_sources = ["127.0.0.1"]\n')
    svc = FlightService(ServiceConfig.load(cfgp), _Core())  # type: ignore[arg-type]
    got: list[bytes] = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        txs: dict[str, socket.socket] = {}

        def send(host: str, n: int) -> None:
            if host not in txs:
                txs[host] = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                txs[host].bind((host, 0))
            for i in range(n):
                txs[host].sendto(f"{host} {i}".encode(), rx.getsockname())
            time.sleep(0.05)    # loopback delivery

        svc._inputs = [svc._reader(rx, lambda d, t: got.append(d), "mocap_datagrams", None,
                                   svc._gates["mocap"], "mocap_rejected_source")]
        try:
            yield svc, rx, got, send
        finally:
            for s in txs.values():
                s.close()


def test_datagrams_from_unlisted_senders_are_counted_not_delivered(
        gated: tuple[FlightService, socket.socket, list[bytes], Callable[[str, int], None]],
        caplog: pytest.LogCaptureFixture) -> None:
    svc, _rx, got, send = gated
    send("127.0.0.2", 10)
    send("127.0.0.1", 3)
    send("127.0.0.2", 10)
    with caplog.at_level("WARNING", logger="flight_server.shell.sources"):
        svc._inputs[0](math.inf, 0)
    assert got == [f"127.0.0.1 {i}".encode() for i in range(3)]
    assert svc.counters["mocap_rejected_source"] == 20
    assert svc.counters["mocap_datagrams"] == 3
    lines = [r for r in caplog.records if "unlisted sender" in r.getMessage()]
    assert len(lines) == 1                    # rate-limited: one line per second per link
    src = svc.status(0.0)["server"]["sources"]["mocap"]
    assert src["rejected"] == 20 and src["last_rejected"].startswith("127.0.0.2:")


def test_a_late_tick_reads_a_bounded_number_first(
        gated: tuple[FlightService, socket.socket, list[bytes], Callable[[str, int], None]]
) -> None:
    """A tick already late reads LATE_TICK_READS datagrams per socket before it runs, not
    the whole queue (a flood, forged or not, must not hold it); the rest follows later."""
    svc, _rx, got, send = gated
    send("127.0.0.1", 40)
    svc._pre_tick(svc.clock() - 1.0)          # the deadline has passed: a late tick
    assert len(got) == LATE_TICK_READS
    svc._read_inputs_in_slack(math.inf)
    assert len(got) == 40


class _LandingCore(_Core):
    def __init__(self) -> None:
        super().__init__()
        self.requests: list[str] = []

    def request(self, cmd: str, args: dict, now: float) -> tuple[bool, dict]:
        self.requests.append(cmd)
        return True, {}


@dataclass
class _FailedLog:
    """A flight log whose disk filled up (protocol.FlightLogWriter.failed)."""

    path: Path
    failed: bool = True
    io_error: OSError = field(default_factory=lambda: OSError(28, "No space left on device"))
    backlog: int = 0
    rows_written: int = 10
    dropped: int = 3

    def log_status(self, t: float, status: dict) -> None:
        pass


def test_a_flight_log_that_stops_writing_lands_the_robot(tmp_path: Path) -> None:
    cfgp = tmp_path / "svc.toml"
    write_service_config(cfgp, "log-fail-test-secret-012345")
    core = _LandingCore()
    svc = FlightService(ServiceConfig.load(cfgp), core)  # type: ignore[arg-type]
    svc.flightlog = _FailedLog(tmp_path / "f.mcap")  # type: ignore[assignment]
    for _ in range(3):
        svc._slack(svc.clock() + 1e-3)
    assert core.requests == ["land"]  # once, not on every tick
    assert svc.counters["log_write_failed"] == 1
    st = svc.status(svc.clock())["server"]["log"]
    assert st["failed"] and "No space" in st["io_error"]
