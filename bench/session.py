"""A flight server kept running while plant emulators come and go: the fault-case harness.

`Session` holds one server on 127.0.0.1 across emulator runs, starts and stops emulators per
case, and speaks to both control sockets. It is the harness of bench/soak.py,
bench/control_flood.py, bench/frame_clock.py, tests/system/test_faults_realtime.py and
tests/system/test_security.py.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from procstat import is_ready, tail

from flight_server.client import NoReply, call
from flight_server.shell import ControlConfig
from hil import (
    DEFAULT_RT_PRIORITY,
    FlightError,
    base_mode,
    dumps_toml,
    free_udp_ports,
    write_run_config,
)
from hil.live import _Procs, _realtime

END_MODES = frozenset({"LANDED", "KILLED", "IDLE"})
"""The modes a flight ends in: on the ground, landed or not."""


@dataclass
class EmulatorRun:
    """One plant-emulator process: its files and its Popen."""

    tag: str
    scenario: str
    truth: Path
    summary: Path
    out: Path
    proc: subprocess.Popen[bytes]
    started: float

    def read_summary(self) -> dict[str, Any] | None:
        try:
            return json.loads(self.summary.read_text())
        except (OSError, json.JSONDecodeError):
            return None


@dataclass
class Flight:
    """One flight flown by `Session.fly`: operator times (host monotonic s) and the modes
    seen by polling (the flight log has them all)."""

    name: str
    controller: str
    t_fly: float
    t_end: float
    final_mode: str
    polled_modes: list[str] = field(default_factory=list)


def set_keys(config: Path, values: dict[tuple[str, str], Any]) -> None:
    """Rewrite TOML keys of a generated config: {("server.phaselock", "lost_timeout_ms"): 200}."""
    with config.open("rb") as fh:
        doc = tomllib.load(fh)
    for (table, key), v in values.items():
        d = doc
        for part in table.split("."):
            d = d.setdefault(part, {})
        d[key] = v
    config.write_text(dumps_toml(doc, f"generated config with overrides {sorted(values)}"))


class Session:
    """A flight server kept running while emulators come and go (all on 127.0.0.1).

    workdir: run folder. overrides: config keys to change (set_keys). rt_priority: SCHED_FIFO
    of the server (the emulator gets one less), each pinned to its own core when there are
    two (refused quietly without the permission).
    """

    def __init__(self, workdir: Path, *, overrides: dict[tuple[str, str], Any] | None = None,
                 rt_priority: int = DEFAULT_RT_PRIORITY) -> None:
        self.dir = workdir.resolve()
        self.dir.mkdir(parents=True, exist_ok=True)
        self.two = (os.cpu_count() or 1) >= 2 and rt_priority > 0
        self.rt = rt_priority
        self.files = write_run_config(self.dir, rt_priority=rt_priority,
                                      server_cpus=[1] if self.two else None)
        if overrides:
            set_keys(self.files.config, overrides)
        self.ctl_cfg = ControlConfig.load(self.files.config)
        self.address = ("127.0.0.1", self.ctl_cfg.address[1])
        self.emu_control = ("127.0.0.1", free_udp_ports(1)[0])
        self.procs = _Procs()
        self.server: subprocess.Popen[bytes] | None = None
        self.emulator: EmulatorRun | None = None
        self.emulators: list[EmulatorRun] = []
        self.flight_log = self.files.flight_log
        self.server_out = self.files.server_out
        self.server_started = 0.0
        self.logs: list[Path] = []

    # -- processes ---------------------------------------------------------------------------
    def start_server(self, log: Path | None = None) -> None:
        if log is not None:
            self.flight_log = log
        self.flight_log.unlink(missing_ok=True)
        self.server_started = time.monotonic()
        self.server = self.procs.start(
            f"flight-server-{len(self.procs.procs)}",
            [sys.executable, "-m", "flight_server.shell.cli", "--config", str(self.files.config),
             "--log", str(self.flight_log)], self.server_out)

    def start_emulator(self, scenario: str = "nominal", *, seed: int = 1,
                       start_state: Path | None = None,
                       start_position: tuple[float, float, float] | None = (0.0, 0.0, 0.0)
                       ) -> EmulatorRun:
        """A new emulator process (the previous one must be stopped)."""
        n = len(self.emulators)
        tag = f"emu{n}"
        truth = self.dir / f"truth_{tag}.mcap"
        summary = self.dir / f"summary_{tag}.json"
        out = self.dir / f"{tag}.log"
        for f in (truth, summary):
            f.unlink(missing_ok=True)
        argv = [sys.executable, "-m", "plant_emulator.cli", "--config", str(self.files.config),
                "--scenario", scenario, "--summary", str(summary), "--truth", str(truth),
                "--seed", str(seed), "--control", f"{self.emu_control[0]}:{self.emu_control[1]}"]
        if start_state is not None:
            argv += ["--start-state", str(start_state)]
        if start_position is not None and start_state is None:
            argv += ["--start-position", *(str(v) for v in start_position)]
        proc = self.procs.start(f"plant-emulator-{tag}", argv, out)
        if self.rt > 0:
            _realtime(proc.pid, self.rt - 1 if self.rt > 1 else 1, {0} if self.two else None)
        run = EmulatorRun(tag, scenario, truth, summary, out, proc, time.monotonic())
        self.emulator = run
        self.emulators.append(run)
        return run

    def stop_emulator(self, sig: int = signal.SIGINT, timeout: float = 20.0
                      ) -> dict[str, Any] | None:
        """Stop the current emulator (SIGINT: it writes its summary); its summary or None."""
        run = self.emulator
        if run is None:
            return None
        if run.proc.poll() is None:
            run.proc.send_signal(sig)
        self.procs.stop(f"plant-emulator-{run.tag}", timeout)
        self.emulator = None
        return run.read_summary()

    def new_server_log(self) -> None:
        """Stop the server (on the ground) and start a new one with its own flight log
        (flight_N.mcap; the output goes on in the same file)."""
        if self.server is not None and self.server.poll() is None:
            self.stop_server()
        self.logs.append(self.flight_log)
        self.start_server(self.dir / f"flight_{len(self.logs)}.mcap")

    def restart_emulator(self, scenario: str = "nominal", *, seed: int = 1,
                         ready_timeout: float = 30.0, max_log_s: float | None = None,
                         **kw: Any) -> EmulatorRun:
        """Stop the current emulator (if any), wait until the server has seen the DAC go
        (phase lock lost) and start a new one; returns once the server has relocked to it
        with a healthy estimate. max_log_s: when the server's log is older than this, the
        server is restarted too (a new log file, so reading it back stays quick)."""
        fresh = False
        if max_log_s is not None and time.monotonic() - self.server_started > max_log_s:
            self.stop_emulator()
            self.emulator = None
            self.new_server_log()
            fresh = True
        if self.emulator is not None:
            self.stop_emulator()
        if self.emulators and not fresh:  # the last one is gone: the server must see it
            end = time.monotonic() + 5.0
            while not (self.status().get("dac") or {}).get("lost"):
                if time.monotonic() > end:
                    raise FlightError("the server did not notice the emulator stop")
                time.sleep(0.05)
        run = self.start_emulator(scenario, seed=seed, **kw)
        self.wait_ready(ready_timeout)
        return run

    def kill_server(self) -> float:
        """SIGKILL the server; returns the host time of the kill."""
        assert self.server is not None
        t = time.monotonic()
        self.server.kill()
        self.server.wait(10.0)
        return t

    def stop_server(self, timeout: float = 30.0) -> int | None:
        if self.server is None:
            return None
        for name, proc, *_ in self.procs.procs:
            if proc is self.server:
                return self.procs.stop(name, timeout)
        return None

    def close(self) -> None:
        self.procs.stop_all()

    def check_alive(self) -> None:
        if self.server is not None and self.server.poll() is not None:
            raise FlightError(f"flight-server exited with {self.server.returncode}:\n"
                              + tail(self.server_out))
        if self.emulator is not None and self.emulator.proc.poll() is not None:
            raise FlightError(f"plant-emulator exited with {self.emulator.proc.returncode}:\n"
                              + tail(self.emulator.out))

    # -- control -----------------------------------------------------------------------------
    def request(self, cmd: str, args: dict[str, Any] | None = None, *, timeout: float = 0.5,
                retries: int = 4) -> tuple[bool, Any]:
        for _ in range(20):  # "busy" (queue full under a flood) asks for a retry
            rep = call(self.address, self.ctl_cfg.secret, cmd, args or {}, timeout=timeout,
                       retries=retries)
            if rep.ok or not str(rep.error).startswith("busy"):
                break
            time.sleep(0.02)
        return rep.ok, (rep.result or {}) if rep.ok else rep.error

    def ctl(self, cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
        ok, res = self.request(cmd, args)
        if not ok:
            raise FlightError(f"{cmd} refused: {res}")
        return res

    def status(self) -> dict[str, Any]:
        return self.ctl("status")

    def mode(self) -> str:
        return base_mode(str(self.status().get("mode", "?")))

    def emu(self, req: dict[str, Any], timeout: float = 1.0) -> dict[str, Any]:
        """One fault-control request to the emulator ({"inject": {...}}, {"fire": NAME} ...)."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(timeout)
            s.sendto(json.dumps(req).encode(), self.emu_control)
            rep = json.loads(s.recvfrom(65536)[0])
        if not rep.get("ok"):
            raise FlightError(f"emulator refused {req}: {rep.get('error')}")
        return rep

    def wait_ready(self, timeout: float = 30.0) -> dict[str, Any]:
        """Until the estimate is healthy and the DAC phase locked; the status."""
        end = time.monotonic() + timeout
        st: dict[str, Any] = {}
        while time.monotonic() < end:
            self.check_alive()
            try:
                st = self.ctl("status")
            except NoReply:
                time.sleep(0.2)
                continue
            if is_ready(st):
                return st
            time.sleep(0.1)
        raise FlightError(f"not ready within {timeout:.0f} s: mode {st.get('mode')}, estimate "
                          f"{st.get('estimate')}, dac {st.get('dac')}")

    def wait_mode(self, modes: set[str] | frozenset[str], timeout: float,
                  poll: float = 0.05, seen: list[str] | None = None,
                  retry_lost: bool = False) -> str:
        """Poll `status` until the mode is one of `modes` (FlightError after `timeout` s).
        retry_lost: a `status` left unanswered through its attempts is asked again (under a
        flood only kill, land and abort pass the full general queue, docs/protocol.md)."""
        end = time.monotonic() + timeout
        while True:
            self.check_alive()
            try:
                m = self.mode()
            except NoReply:
                if not retry_lost or time.monotonic() > end:
                    raise
                continue
            if seen is not None and (not seen or seen[-1] != m):
                seen.append(m)
            if m in modes:
                return m
            if time.monotonic() > end:
                raise FlightError(f"mode {m} after {timeout:.1f} s, waiting for {sorted(modes)}")
            time.sleep(poll)

    def to_armed(self) -> None:
        """Whatever the mode on the ground (KILLED, LANDED, IDLE): back to ARMED."""
        m = self.mode()
        if m == "KILLED":
            self.ctl("reset")
            m = self.mode()
        if m == "LANDED":
            self.ctl("disarm")
            m = self.mode()
        if m != "ARMED":
            self.ctl("arm")

    def fly(self, name: str = "saccade", controller: str = "baseline", duration: float = 4.9,
            settle: float = 8.0, at_start: Any = None) -> Flight:
        """Arm (from any ground mode), fly NAME and wait for LANDED, KILLED or IDLE.
        at_start(t_fly) runs right after the fly request was accepted."""
        self.to_armed()
        time.sleep(0.2)
        self.ctl("fly", {"name": name, "controller": controller})
        t_fly = time.monotonic()
        seen: list[str] = ["TRACKING"]
        if at_start is not None:
            at_start(t_fly)
        final = self.wait_mode(END_MODES, timeout=duration + settle, seen=seen)
        return Flight(name, controller, t_fly, time.monotonic(), final, seen)


__all__ = ["END_MODES", "EmulatorRun", "Flight", "Session", "set_keys"]
