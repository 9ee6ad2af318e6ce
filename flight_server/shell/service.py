"""The flight server process: sockets, 1 kHz scheduler, control port, flight log, live view.

Everything that decides is in the sans-I/O core (`flight_server.core.FlightCore`); this
shell only moves bytes and time:
- mocap and DAC-sync datagrams are read in the scheduler's spin just before each tick
  (time that is otherwise burnt), stamped with their kernel receive time (SO_TIMESTAMPNS,
  mapped to the monotonic clock) and handed to `core.on_mocap` / `core.on_dac_sync` when
  their sender is a configured one (`flight_server.shell.sources`; others are counted and
  dropped); a tick that is already late reads at most `LATE_TICK_READS` of each first;
- every tick calls `core.tick(now)`, sends the DAC command it returns, and queues the
  flight-log row (with the tick's lateness and compute time added) and the tick's /mocap and
  /dac messages;
- in the slack after the tick: control datagrams and a bounded number of requests (only
  there: a flood costs slack, never the schedule), log encoding within
  a time budget, the live view, the shutdown sequence;
- SIGINT/SIGTERM: land if flying and stop once on the ground (kill after `land_timeout`),
  a second signal kills at once; logs are flushed and the process exits 0.
"""

from __future__ import annotations

import asyncio
import datetime as _dt
import logging
import math
import signal
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from flight_server.core import FLYING_NAMES
from flight_server.shell.controlport import (
    Address,
    ControlConfig,
    ControlPort,
    ControlServer,
    parse_address,
)
from flight_server.shell.scheduler import Scheduler, SchedulerConfig
from flight_server.shell.sources import SourceFilter, SourceGate, link_filter
from flight_server.shell.telemetry import LiveView, TelemetryConfig
from protocol import (
    COMPRESSIONS,
    MOCAP_TOPIC,
    ConfigError,
    FlightLogConfig,
    FlightLogWriter,
    Section,
    load_toml,
)
from protocol.flightlog_sink import OpenMode
from realtime import RingStats, rxstamp, to_us

log = logging.getLogger(__name__)

INPUT_GUARD = 20e-6  # s; input reads stop this long before the tick deadline
HORIZON_MARGIN = 50e-6
"""s: a datagram's kernel stamp may precede its arrival in the socket queue by this much."""
CONTROL_GUARD = 400e-6  # s; control requests stop this long before the next timer arm
CONTROL_READ_GUARD = 50e-6  # s; control datagram reads stop this long before it
CONTROL_READS_PER_TICK = 256  # datagrams; a rate-limited one costs ~5-10 us, so time bounds it
READS_PER_CALL = 64  # datagrams one read of a sensor socket takes at most
LATE_TICK_READS = 16
"""Datagrams per sensor socket a late tick reads before it runs, whatever the clock says
(40 ms of mocap at 400 Hz, 48 ms of syncs): a stall's backlog is judged by its kernel stamps,
and a flood, forged or not, costs the late tick at most this many reads."""
SERVER_KEYS = ("tick_hz", "timer_arm_early_us", "cpus", "sched_fifo_priority", "lock_memory",
               "stats_window", "gc_slack_us", "gc_every_ticks", "log_dir", "log_chunk_kb",
               "log_flush_s", "log_fsync_s", "log_compression", "log_budget_us",
               "status_log_s", "land_timeout_s", "socket_rcvbuf_kb", "control_rcvbuf_kb",
               "phaselock")


class TickOutputLike(Protocol):
    @property
    def dac(self) -> bytes | None: ...
    @property
    def record(self) -> dict[str, Any]: ...


class CoreLike(Protocol):
    """The interface of flight_server.core.FlightCore that the shell uses."""

    def on_mocap(self, data: bytes, t_arrival: float) -> None: ...
    def on_dac_sync(self, data: bytes, t_arrival: float) -> None: ...
    def tick(self, now: float) -> TickOutputLike: ...
    def request(self, cmd: str, args: dict[str, Any],
                now: float) -> tuple[bool, dict[str, Any] | str]: ...
    def status(self, now: float) -> dict[str, Any]: ...


def mode_name(mode: Any) -> str:
    """'TRACKING(flip)', Mode.HOVER, 'hover' -> 'TRACKING', 'HOVER', 'HOVER'."""
    text = getattr(mode, "value", mode)
    return str(text).upper().split("(")[0].split(".")[-1].strip()


@dataclass(frozen=True)
class ServiceConfig:
    """The shell's configuration ([network], [server], [control], [telemetry])."""

    config_path: Path
    mocap: Address
    dac_command: Address
    dac_sync: Address
    control: ControlConfig
    scheduler: SchedulerConfig
    log: FlightLogConfig
    log_dir: Path | None
    log_budget: float = 150e-6
    status_log_interval: float = 1.0
    land_timeout: float = 15.0
    rcvbuf: int = 256 * 1024
    control_rcvbuf: int = 4096 * 1024
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    mocap_sources: SourceFilter = field(default_factory=lambda: SourceFilter.loopback("mocap"))
    dac_sync_sources: SourceFilter = field(
        default_factory=lambda: SourceFilter.loopback("dac_sync"))

    @classmethod
    def load(cls, config_path: str | Path) -> ServiceConfig:
        path = Path(config_path)
        root = Section(load_toml(path), path.name)
        net = root.sub("network")
        srv = root.sub("server", default_empty=True)
        srv.unknown_keys(SERVER_KEYS)
        log_dir_raw = srv.str("log_dir", "")
        log_dir = None
        if log_dir_raw:
            log_dir = Path(log_dir_raw)
            if not log_dir.is_absolute():
                log_dir = (path.parent / log_dir).resolve()
        mocap = parse_address(net.str("mocap"), f"{net.where}.mocap")
        dac_command = parse_address(net.str("dac_command"), f"{net.where}.dac_command")
        dac_sync = parse_address(net.str("dac_sync"), f"{net.where}.dac_sync")
        return cls(
            config_path=path,
            mocap=mocap,
            dac_command=dac_command,
            dac_sync=dac_sync,
            mocap_sources=link_filter(net.table.get("mocap_sources"),
                                      f"{net.where}.mocap_sources", mocap[0], "mocap"),
            dac_sync_sources=link_filter(net.table.get("dac_sync_sources"),
                                         f"{net.where}.dac_sync_sources", dac_sync[0],
                                         "dac_sync", default_hosts=(dac_command[0],)),
            control=ControlConfig.load(path),
            scheduler=SchedulerConfig.from_section(srv),
            log=FlightLogConfig(
                chunk_bytes=srv.int("log_chunk_kb", 256, lo=4, hi=65536) * 1024,
                flush_interval=srv.float("log_flush_s", 0.5, lo=0.01, hi=1.0),
                fsync_interval=srv.float("log_fsync_s", 1.0, lo=0.01, hi=60.0),
                compression=srv.str("log_compression", "none", choices=COMPRESSIONS),
            ),
            log_dir=log_dir,
            log_budget=srv.float("log_budget_us", 150.0, lo=10.0, hi=5000.0) * 1e-6,
            status_log_interval=srv.float("status_log_s", 1.0, lo=0.05),
            land_timeout=srv.float("land_timeout_s", 15.0, lo=0.0),
            rcvbuf=srv.int("socket_rcvbuf_kb", 256, lo=16) * 1024,
            control_rcvbuf=srv.int("control_rcvbuf_kb", 4096, lo=16) * 1024,
            telemetry=TelemetryConfig.from_section(root.sub("telemetry", default_empty=True)),
        )


def _udp(bind: Address | None, rcvbuf: int) -> socket.socket:
    host = bind[0] if bind else "127.0.0.1"
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    s = socket.socket(fam, socket.SOCK_DGRAM)
    s.setblocking(False)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    except OSError:
        pass
    if bind is not None:
        s.bind(bind)
    return s


def _or_fail(what: str, open_it: Callable[[], Any]) -> Any:
    """open_it(), an OSError turned into a one-line ConfigError naming `what`."""
    try:
        return open_it()
    except OSError as exc:
        raise ConfigError(f"{what}: {exc.strerror or exc}") from exc


class FlightService:
    """Runs a core in real time. `run()` returns the exit code; a socket or log that
    cannot be opened raises ConfigError (one line naming it) before the first tick."""

    def __init__(self, cfg: ServiceConfig, core: CoreLike, *, log_path: Path | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 wall: Callable[[], float] = time.time) -> None:
        self.cfg = cfg
        self.core = core
        self.clock = clock
        self.wall = wall
        self.scheduler = Scheduler(cfg.scheduler, self._on_tick, self._slack, clock=clock,
                                   pre_tick=self._pre_tick)
        self._inputs: list[Callable[[float, int], None]] = []
        events = getattr(core, "events", None)  # FlightCore's transition list, if any
        self._core_events: list[dict[str, Any]] | None = \
            events if isinstance(events, list) else None
        self._n_core_events = 0
        self.compute = RingStats(cfg.scheduler.stats_window)
        self.control = ControlPort(cfg.control, self.handle_request, lambda d, a: None)
        self.control_server: ControlServer | None = None
        self.log_path = log_path
        self.flightlog: FlightLogWriter | None = None
        self.live: LiveView | None = None
        self.counters = {"mocap_datagrams": 0, "sync_datagrams": 0, "dac_sent": 0,
                         "dac_send_errors": 0, "recv_errors": 0, "kernel_stamps": 0,
                         "mocap_rejected_source": 0, "sync_rejected_source": 0}
        self._gates = {"mocap": SourceGate(cfg.mocap_sources),
                       "sync": SourceGate(cfg.dac_sync_sources)}
        # kernel receive time stamps only make sense on the real monotonic clock
        self._kernel_stamps = clock is time.monotonic and sys.platform.startswith("linux")
        self._stamped: set[socket.socket] = set()
        self._rt_offset = 0.0
        self._slack_time = 0.0
        self._log_failed = False
        self._next_rt_refresh = 0.0
        self._socks: list[socket.socket] = []
        self._dac_sock: socket.socket | None = None
        self._started = 0.0
        self._mode = ""
        self._signals = 0
        self._land_requested_at: float | None = None
        self._stop_at: float | None = None
        self._next_status_log = 0.0
        self._next_mode_poll = 0.0
        self._exit_code = 0

    # -- control requests --------------------------------------------------------------------
    def status(self, now: float) -> dict[str, Any]:
        st = dict(self.core.status(now))
        st["tick"] = self.scheduler.stats.summary()
        p50, p99 = self.compute.percentiles((50.0, 99.0))
        st["compute_us"] = {"p50": to_us(p50), "p99": to_us(p99), "max": to_us(self.compute.max)}
        fl = self.flightlog
        st["server"] = {
            "uptime_s": round(now - self._started, 3) if self._started else 0.0,
            "tick_work_us": self.scheduler.stats.work_summary(),
            "realtime": self.scheduler.rt_status,
            "control": self.control.stats.as_dict(),
            **self.counters,
            "sources": {name: {"rejected": g.rejected, "last_rejected": g.last_rejected,
                               "allowed": g.filter.describe()}
                        for name, g in self._gates.items()},
            "log": None if fl is None else {"path": str(fl.path), "rows": fl.rows_written,
                                            "backlog": fl.backlog, "dropped": fl.dropped,
                                            "failed": fl.failed,
                                            "io_error": str(fl.io_error or "") or None},
            "live_view": None if self.live is None else {"port": self.live.port,
                                                         "published": self.live.published},
        }
        return st

    def handle_request(self, cmd: str, args: dict[str, Any],
                       now: float) -> tuple[bool, dict[str, Any] | str]:
        if cmd == "status":
            return True, self.status(now)
        if cmd == "reload":
            ok, result = self._reload(now)
        else:
            ok, result = self.core.request(cmd, args, now)
        if self.flightlog is not None:
            self.flightlog.log_event(now, "request", cmd=cmd, args=args, ok=ok,
                                     error=None if ok else str(result))
        if ok and cmd == "fly":
            self._log_path_of(str(args.get("name", "")), now)
        return ok, result

    def _reload(self, now: float) -> tuple[bool, dict[str, Any] | str]:
        """`reload`: read the references and policies folders again and hand the library to
        the core (refused while the robot may fly, before any file is read; a file that
        cannot be read refuses it and keeps the library flown so far)."""
        core: Any = self.core  # a FlightCore (CoreLike has no library to reload)
        if not hasattr(core, "reload") or getattr(core, "sources", None) is None:
            return False, "reload refused: this server was not built from library folders"
        why = core.reload_refusal()
        if why is not None:
            return False, why
        try:
            refs, pols = core.sources.load()
        except ConfigError as exc:
            return False, f"reload refused: {exc}"
        except OSError as exc:
            return False, f"reload refused: {exc.filename or ''}: {exc.strerror or exc}"
        ok, result = core.reload(refs, pols, now)
        if ok:
            log.info("library reloaded: %s", result)
        return ok, result

    def _log_path_of(self, name: str, now: float) -> None:
        """The desired path of the trajectory `fly` started, for the 3-D panels (every 10th
        reference sample, m world) in the flight log and the live view."""
        ref = getattr(self.core, "references", {}).get(name)
        if ref is None:
            return
        pts = ref.x[::10, 0:3]
        if self.flightlog is not None:
            self.flightlog.log_reference_path(now, name, pts)
        if self.live is not None:
            self.live.publish_path(name, pts)

    # -- I/O callbacks -----------------------------------------------------------------------
    def _reader(self, sock: socket.socket, deliver: Callable[[bytes, float], None],
                counter: str, read_until: Callable[[float], None] | None = None,
                gate: SourceGate | None = None, rejected: str = ""
                ) -> Callable[[float, int], None]:
        """A function that reads the queued datagrams (at most READS_PER_CALL; after
        `min_reads` of them, none once the clock passes `until`) and hands each to `deliver`
        with its arrival time: the kernel receive time when the socket has SO_TIMESTAMPNS
        (the true arrival, whenever the loop gets to it), else the time of the read. With a
        `gate`, a datagram from a sender it refuses is counted in `counters[rejected]` and
        not delivered (it still counts as read).

        `read_until(t)`, when given, learns how far the stream has been read: every datagram
        that arrived before t has been delivered (t: when the socket was found empty, less
        HORIZON_MARGIN; or the arrival time of the last datagram read when the read stopped
        with datagrams left)."""
        clock = self.clock
        counters = self.counters
        kernel = self._kernel_stamps and sock in self._stamped
        anc = rxstamp.ANCILLARY_SIZE
        kernel_time = rxstamp.kernel_time

        def readable(until: float = math.inf, min_reads: int = 0) -> None:
            t_last: float | None = None
            for i in range(READS_PER_CALL):
                if i >= min_reads and clock() >= until:
                    break
                t_check = clock()
                try:
                    if kernel:
                        data, cmsgs, _flags, addr = sock.recvmsg(65535, anc)
                    else:
                        data, addr = sock.recvfrom(65535)
                        cmsgs = []
                except (BlockingIOError, InterruptedError):
                    if read_until is not None:
                        read_until(t_check - HORIZON_MARGIN)
                    return
                except OSError:
                    counters["recv_errors"] += 1
                    continue
                t = clock()
                if gate is not None and not gate.check(addr, t):
                    counters[rejected] += 1
                    continue
                if cmsgs:
                    tk = kernel_time(cmsgs, self._rt_offset)
                    if tk is not None:
                        if tk < t:  # never in the future (offset refresh rounding)
                            t = tk
                        counters["kernel_stamps"] += 1
                counters[counter] += 1
                deliver(data, t)
                t_last = t
            if read_until is not None and t_last is not None:
                read_until(t_last)

        return readable

    def _refresh_rt_offset(self) -> None:
        """CLOCK_REALTIME - CLOCK_MONOTONIC (kernel stamps are realtime)."""
        self._rt_offset = rxstamp.realtime_offset()

    def _pre_tick(self, deadline: float) -> None:
        """In the spin before a tick: read mocap and sync until shortly before it. A tick
        that is already late (a stall) first reads up to LATE_TICK_READS of each: the
        watchdogs must judge the stream by its kernel stamps, not by how long the process
        was away, and a flood must not hold the tick (the rest is read in the slack)."""
        until = deadline - INPUT_GUARD
        late = self.clock() >= until
        for read in self._inputs:
            read(until, LATE_TICK_READS if late else 0)

    def _read_inputs_in_slack(self, until: float) -> None:
        """After a tick: read what arrived during it, one datagram per stream at least
        (progress when every tick overruns), more while time is left before `until`."""
        for read in self._inputs:
            read(until, 1)

    def _on_tick(self, now: float) -> None:
        out = self.core.tick(now)
        t1 = self.clock()
        dac = out.dac
        if dac is not None and self._dac_sock is not None:
            try:
                self._dac_sock.send(dac)
                self.counters["dac_sent"] += 1
            except OSError:
                self.counters["dac_send_errors"] += 1
        compute = t1 - now
        self.compute.add(compute)
        rec = out.record
        fl = self.flightlog
        if fl is not None or self.live is not None:
            row = dict(rec)
            row["t"] = now
            row["tick_late_us"] = (now - self.scheduler.deadline) * 1e6
            row["tick_compute_us"] = compute * 1e6
            row["tick_wake_us"] = self.scheduler.wake_late * 1e6
            row["slack_prev_us"] = self._slack_time * 1e6
            if fl is not None:
                fl.log_tick(now, row)
                # the poses accepted and the command sent (a core without them has none)
                for topic, msg in getattr(out, "logs", ()):
                    fl.log_message(topic, msg["t"], msg)
            if self.live is not None:
                self.live.publish(now, row)
                for topic, msg in getattr(out, "logs", ()):
                    if topic == MOCAP_TOPIC:
                        self.live.publish_mocap(now, msg)
        evs = self._core_events
        if evs is not None and len(evs) < self._n_core_events:  # the core trimmed its list
            self._n_core_events = len(evs)
        if evs is not None and len(evs) > self._n_core_events:
            # every transition, also those entered and left within one tick
            # (e.g. MOCAP_LOST -> RECOVERY, already upright -> LANDING)
            for e in evs[self._n_core_events:]:
                if e.get("from") == e.get("to"):
                    continue
                m = mode_name(e.get("to", ""))
                if fl is not None:
                    fl.log_event(float(e.get("t", now)), "mode", previous=self._mode or None,
                                 mode=m, state=str(e.get("to")), event=e.get("event"),
                                 why=e.get("why") or None)
                self._mode = m
            self._n_core_events = len(evs)
        mode = rec.get("mode")
        if mode is not None:
            m = mode_name(mode)
            if m != self._mode:
                if fl is not None:
                    fl.log_event(now, "mode", previous=self._mode or None, mode=m)
                self._mode = m

    def _slack(self, until: float) -> None:
        t_start = self.clock()
        self._read_inputs_in_slack(until - INPUT_GUARD)
        now = self.clock()
        if self._stamped and now >= self._next_rt_refresh:
            self._next_rt_refresh = now + 1.0
            self._refresh_rt_offset()
        # requests read in earlier slacks: one per tick always, more only while ~0.4 ms of
        # slack is left (a status reply costs a few hundred us)
        self.control.process(now, self.wall(), until=until - CONTROL_GUARD, clock=self.clock)
        fl = self.flightlog
        if fl is not None:
            now = self.clock()
            if fl.failed and not self._log_failed:
                # the disk is full or gone: the flight is no longer recorded, so it ends
                self._log_failed = True
                self.counters["log_write_failed"] = 1
                log.error("flight log %s stopped: %s; landing", fl.path, fl.io_error)
                ok, why = self.core.request("land", {}, now)
                if not ok:
                    log.error("land after the flight log failed: %s", why)
            if fl.backlog:
                fl.pump(until=min(until, now + self.cfg.log_budget), clock=self.clock)
            if now >= self._next_status_log:
                self._next_status_log = now + self.cfg.status_log_interval
                st = self.status(now)
                fl.log_status(now, st)
                if self.live is not None:
                    self.live.publish_status(st)
        # control datagrams with the rest of the slack (one per tick always): a flood is
        # read, bucketed and mostly dropped at the pace the slack allows, the kernel drops
        # what it cannot hold, and the tick's schedule never waits for it
        if self.control_server is not None:
            self.control_server.read(until - CONTROL_READ_GUARD)
        end = self.clock()
        self._shutdown_step(end)
        self._slack_time = end - t_start

    # -- signals and shutdown ---------------------------------------------------------------
    def _current_mode(self, now: float) -> str:
        if self._mode:
            return self._mode
        return mode_name(self.core.status(now).get("mode", ""))

    def on_signal(self, signum: int) -> None:
        now = self.clock()
        self._signals += 1
        try:
            name = signal.Signals(signum).name
        except ValueError:
            name = str(signum)
        mode = self._current_mode(now)
        if self.flightlog is not None:
            self.flightlog.log_event(now, "signal", signal=name, count=self._signals,
                                     mode=mode)
        if self._signals == 1:
            if mode in FLYING_NAMES:
                ok, res = self.core.request("land", {}, now)
                log.warning("%s while %s: landing (%s)", name, mode, "ok" if ok else res)
                self._land_requested_at = now
            else:
                if mode == "ARMED":
                    self.core.request("disarm", {}, now)
                log.info("%s in %s: stopping", name, mode or "startup")
                self._stop_at = now + 0.05  # a few ticks so the last commands go out
        else:
            ok, res = self.core.request("kill", {}, now)
            log.warning("%s again: kill (%s)", name, "ok" if ok else res)
            self._land_requested_at = None
            self._stop_at = now + 0.05

    def _shutdown_step(self, now: float) -> None:
        if self._land_requested_at is not None and now >= self._next_mode_poll:
            self._next_mode_poll = now + 0.02
            if self._current_mode(now) not in FLYING_NAMES:
                self._land_requested_at = None
                self._stop_at = now + 0.05
            elif now - self._land_requested_at > self.cfg.land_timeout:
                log.warning("not landed after %.1f s: kill", self.cfg.land_timeout)
                self.core.request("kill", {}, now)
                self._land_requested_at = None
                self._stop_at = now + 0.05
        if self._stop_at is not None and now >= self._stop_at:
            self._stop_at = None
            self.scheduler.stop()

    # -- lifecycle -----------------------------------------------------------------------------
    def _open(self, loop: asyncio.AbstractEventLoop) -> None:
        cfg = self.cfg
        mocap = _or_fail(f"[network].mocap {_addr(cfg.mocap)}: cannot listen",
                         lambda: _udp(cfg.mocap, cfg.rcvbuf))
        self._socks = [mocap]
        sync = _or_fail(f"[network].dac_sync {_addr(cfg.dac_sync)}: cannot listen",
                        lambda: _udp(cfg.dac_sync, cfg.rcvbuf))
        self._socks.append(sync)
        if self._kernel_stamps:
            self._refresh_rt_offset()
            for s in (mocap, sync):
                if rxstamp.enable(s):
                    self._stamped.add(s)
                else:
                    log.info("SO_TIMESTAMPNS not available: stamping on read")
        dac = _udp(None, cfg.rcvbuf)
        self._socks.append(dac)
        _or_fail(f"[network].dac_command {_addr(cfg.dac_command)}: cannot send there",
                 lambda: dac.connect(cfg.dac_command))
        self._dac_sock = dac
        # mocap and sync are read in the scheduler's spin before each tick (pre_tick), not
        # by loop readers: their processing (UKF queueing, phase-lock fit) then never delays
        # a timer wake-up, and the tick sees the newest data
        # the filter must not run past poses still in the socket: the core learns how far
        # the mocap stream has been read (FlightCore.mocap_read_until)
        self._inputs = [self._reader(mocap, self.core.on_mocap, "mocap_datagrams",
                                     getattr(self.core, "mocap_read_until", None),
                                     self._gates["mocap"], "mocap_rejected_source"),
                        self._reader(sync, self.core.on_dac_sync, "sync_datagrams", None,
                                     self._gates["sync"], "sync_rejected_source")]
        loop.add_reader(dac.fileno(), self._drain(dac))
        # control datagrams are read in the slack (`_slack`), not by a loop reader: a
        # reader runs whenever the loop wakes, also just before a deadline
        self.control_server = _or_fail(
            f"[control] {_addr(cfg.control.bind)}: cannot listen",
            lambda: ControlServer(self.control, clock=self.clock,
                                  max_per_read=CONTROL_READS_PER_TICK,
                                  rcvbuf=cfg.control_rcvbuf))
        exists: OpenMode = "refuse"  # --log FILE never replaces a file
        if self.log_path is None and cfg.log_dir is not None:
            stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
            self.log_path = cfg.log_dir / f"flight-{stamp}.mcap"
            exists = "unique"  # two runs in one second: flight-...-1.mcap
        if self.log_path is not None:
            path = self.log_path
            self.flightlog = _or_fail(f"flight log {path}: cannot create", lambda: FlightLogWriter(
                path, cfg.log, exists=exists,
                metadata={"config": str(cfg.config_path.resolve()),
                          "started": _dt.datetime.now().isoformat(timespec="seconds")}))
            self.log_path = self.flightlog.path
            log.info("flight log: %s", self.log_path)
        if cfg.telemetry.enabled:
            self.live = LiveView(cfg.telemetry)
            if not self.live.start():
                self.live = None

    def _warm_up(self) -> None:
        """First-call costs (status assembly, log channels and schemas, chunk set-up) are
        paid here, before the first tick, instead of in the slack of the first ticks."""
        now = self.clock()
        st = self.status(now)
        if self.flightlog is not None:
            self.flightlog.log_status(now, st)
            self.flightlog.pump()
            self.flightlog.flush(now)
        self._next_status_log = now + self.cfg.status_log_interval

    def _drain(self, sock: socket.socket) -> Callable[[], None]:
        """The DAC command socket only sends; drain ICMP errors / stray datagrams."""

        def readable() -> None:
            for _ in range(16):
                try:
                    sock.recv(2048)
                except (BlockingIOError, InterruptedError):
                    return
                except OSError:
                    continue

        return readable

    def _close(self, loop: asyncio.AbstractEventLoop) -> None:
        for s in self._socks:
            try:
                loop.remove_reader(s.fileno())
            except (ValueError, OSError):
                pass
            s.close()
        if self.control_server is not None:
            self.control_server.close()
        if self.live is not None:
            self.live.stop()
        if self.flightlog is not None:
            now = self.clock()
            self.flightlog.log_status(now, self.status(now))
            self.flightlog.log_event(now, "stop", exit_code=self._exit_code)
            self.flightlog.close()
            log.info("flight log closed: %d ticks in %s", self.flightlog.rows_written,
                     self.flightlog.path)

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        try:
            self._open(loop)
        except ConfigError:
            self._close(loop)
            raise
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.on_signal, sig)
        self._started = self.clock()
        if self.flightlog is not None:
            self.flightlog.log_event(self._started, "start", config=str(self.cfg.config_path))
        self._warm_up()
        log.info("flight server: mocap %s, DAC %s -> %s, control %s:%d", _addr(self.cfg.mocap),
                 _addr(self.cfg.dac_sync), _addr(self.cfg.dac_command),
                 *self.cfg.control.bind)
        try:
            await self.scheduler.run()
        except Exception:
            log.exception("tick loop failed")
            self._exit_code = 1
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
            self._close(loop)
        return self._exit_code


def _addr(a: Address) -> str:
    return f"{a[0]}:{a[1]}"
