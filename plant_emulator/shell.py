"""Real-time shell: runs a PlantCore against the wall clock and speaks UDP.

Every output of the core has an absolute host time (CLOCK_MONOTONIC); the shell sleeps until
the earliest one with a timerfd armed `timer_lead` early (uvloop's own timers round to
milliseconds), spins the rest, sends the outputs that are due (built when their capture or
cycle start was reached), then advances the core to the current time and sends what that
made due.
Deadlines come from the core, never from accumulated sleeps, so the schedule cannot drift.
DAC commands are stamped with their kernel receive time (SO_TIMESTAMPNS, on the monotonic
clock; the time of the read where the kernel cannot) and all queued ones are handed to the
core before every advance: a real DAC latches a command when it arrives, so the emulator's own
delays in reading (a busy step, a stall of this process) must not make a command late for
its cycle.

With a DAC target (plant_emulator.actuation.target) the socket that would take the commands
takes the target's amplitude reports instead (the target has the command port and sends the
syncs itself), and `DacTargetProcess` runs the firmware's POSIX build when the emulator starts
it (`--dac-target auto`): stopped with the emulator, its counters land in the summary.
"""

from __future__ import annotations

import array
import asyncio
import gc
import json
import math
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant_emulator.config import ShellConfig
from plant_emulator.core import MocapDelivery, PlantCore
from plant_emulator.faults import Fault, fault_from_dict
from plant_emulator.truth import TruthWriter
from realtime import TimerFd, percentile_summary, rxstamp


@dataclass
class ShellStats:
    mocap_sent: int = 0
    sync_sent: int = 0
    send_errors: int = 0
    commands_received: int = 0
    reports_received: int = 0
    wakeups: int = 0


TARGET_CHECK_S = 0.1
"""s between checks that a started DAC target process still runs."""
TARGET_DAC_KEYS = ("cycles", "commands", "applied", "late", "missed", "too_early", "superseded",
                   "ignored_killed", "kills", "bad", "state")
"""The summary's "dac" keys, taken from a DAC target's own counters when it reports them."""


class DacTargetProcess:
    """A DAC target firmware process (firmware/dac_target, POSIX build) started by the
    emulator. argv: its command line; it prints its counters as one JSON line at exit."""

    def __init__(self, argv: list[str], env: dict[str, str] | None = None) -> None:
        self.argv = list(argv)
        self.proc = subprocess.Popen(self.argv, stdout=subprocess.PIPE, stderr=None, text=True,
                                     env=env)
        self.counters: dict[str, Any] | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def poll(self) -> int | None:
        """Its exit code, None while it runs."""
        return self.proc.poll()

    def stop(self, timeout: float = 5.0) -> dict[str, Any] | None:
        """SIGINT, wait (then kill); the counters it printed, None without them."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            out, _ = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate(timeout=timeout)
        for line in reversed((out or "").splitlines()):
            try:
                got = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(got, dict):
                self.counters = got
                break
        return self.counters


def build_dac_target(src: Path) -> Path:
    """`make -C src` (its output to stderr); the POSIX target's executable. Raises
    OSError / subprocess.CalledProcessError when it cannot be built."""
    subprocess.run(["make", "-s", "-C", str(src)], check=True, stdout=sys.stderr, timeout=120)
    return src / "build" / "dac_target"


STALL_S = 1e-3
"""A send later than this (s) is a stall of the emulator's process (host scheduling)."""
MAX_STALLS_REPORTED = 1000


class EmulatorShell:
    """Owns the sockets, the timer and the truth log around one PlantCore."""

    def __init__(self, core: PlantCore, cfg: ShellConfig, mocap: tuple[str, int],
                 dac_command: tuple[str, int], dac_sync: tuple[str, int],
                 truth: TruthWriter | None = None, summary_path: Path | None = None,
                 extra_summary: dict[str, Any] | None = None,
                 control: tuple[str, int] | None = None,
                 dac_reports: tuple[str, int] | None = None) -> None:
        """dac_reports: where the DAC target's amplitude reports arrive (port 0: any free
        one, see `reports_address`); None: the emulator's own DAC takes the commands on
        dac_command. A started target process is set as `target` before `run`."""
        self.core = core
        self.cfg = cfg
        self.mocap_addr = mocap
        self.sync_addr = dac_sync
        self.truth = truth
        self.summary_path = summary_path
        self.extra = dict(extra_summary or {})
        self.stats = ShellStats()
        self.lateness = array.array("d")
        self.stalls: list[list[float]] = []  # [host time (s), lateness (s)] per stall episode
        self._stall_until = -math.inf
        self.busy = 0.0
        self._stop = False
        self.out_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.out_sock.setblocking(False)
        self.in_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.in_sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.in_sock.bind(dac_command if dac_reports is None else dac_reports)
        self.in_sock.setblocking(False)
        self.external = dac_reports is not None
        self.target: DacTargetProcess | None = None
        self.error: str | None = None
        self._target_rc: int | None = None
        self.rx = rxstamp.RxStamper()
        self._kernel_stamps = rxstamp.enable(self.in_sock)
        try:
            self.timer: TimerFd | None = TimerFd()
        except (OSError, AttributeError):
            self.timer = None
        self._wake: asyncio.Future[None] | None = None
        self.ctl_sock: socket.socket | None = None
        if control is not None:
            self.ctl_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.ctl_sock.bind(control)
            self.ctl_sock.setblocking(False)
        self.control_requests = 0

    def restart_now(self) -> None:
        """SIGHUP: the emulator restarts in place at once (plant_emulator.faults,
        emulator_restart with no downtime): DAC cycle counter from 0, robot state kept."""
        self.core.inject(Fault("emulator_restart", name="sighup"), time.monotonic())

    def handle_control(self, data: bytes, now: float) -> dict[str, Any]:
        """One fault-control request (JSON object), answered with a JSON object:
        {"fire": NAME} fires the scenario's manual faults called NAME ("" = all);
        {"inject": {fault table as in a scenario}} starts a fault at now + at;
        {"restart": DOWNTIME_S} is an emulator_restart with that downtime."""
        self.control_requests += 1
        try:
            req = json.loads(data)
            if not isinstance(req, dict):
                raise ValueError("expected a JSON object")
            if "fire" in req:
                n = self.core.fire(str(req["fire"]), now)
                return {"ok": True, "fired": n, "t": now}
            if "inject" in req:
                f = fault_from_dict(dict(req["inject"]), "control.inject")
                self.core.inject(f, now)
                return {"ok": True, "injected": f.name, "t": now}
            if "restart" in req:
                self.core.inject(Fault("emulator_restart", duration=float(req["restart"]),
                                       name="control"), now)
                return {"ok": True, "restart": float(req["restart"]), "t": now}
            raise ValueError("expected one of fire, inject, restart")
        except Exception as exc:  # a bad request is answered, never raised
            return {"ok": False, "error": str(exc)}

    def _on_control(self) -> None:
        sock = self.ctl_sock
        assert sock is not None
        while True:
            try:
                data, addr = sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            now = time.monotonic()
            reply = self.handle_control(data, now)
            try:
                sock.sendto(json.dumps(reply).encode(), addr)
            except OSError:
                pass

    def stop(self) -> None:
        self._stop = True
        if self._wake is not None and not self._wake.done():
            self._wake.set_result(None)

    @property
    def reports_address(self) -> tuple[str, int]:
        """The bound address of the socket that takes the DAC target's reports."""
        host, port = self.in_sock.getsockname()[:2]
        return str(host), int(port)

    def _check_target(self, now: float) -> None:
        """A started target that has exited: before its first report the emulator stops with
        an error; later the amplitudes it reported last are held (the physical DAC is gone)."""
        tgt = self.target
        if tgt is None or self._target_rc is not None:
            return
        rc = tgt.poll()
        if rc is None:
            return
        self._target_rc = rc
        if self.stats.reports_received == 0:
            self.error = f"the DAC target exited with code {rc} before its first report"
            self.stop()
        else:
            print(f"plant-emulator: the DAC target exited with code {rc}; holding its last "
                  "amplitudes", file=sys.stderr, flush=True)
        self.core.events.append({"t": now, "kind": "dac_target_exited", "code": rc})

    def _on_command(self) -> None:
        """Hand every queued DAC command (with a DAC target: amplitude report) to the core
        with its arrival time."""
        sock = self.in_sock
        rx = self.rx
        kernel = self._kernel_stamps
        while True:
            try:
                if kernel:
                    data, t = rx.recv(sock, 2048)
                else:
                    data = sock.recv(2048)
                    t = time.monotonic()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if self.external:
                self.stats.reports_received += 1
                self.core.receive_amplitudes(data, t)
            else:
                self.stats.commands_received += 1
                self.core.receive_command(data, t)

    def _on_timer(self) -> None:
        assert self.timer is not None
        self.timer.clear()
        if self._wake is not None and not self._wake.done():
            self._wake.set_result(None)

    async def _sleep_until(self, loop: asyncio.AbstractEventLoop, deadline: float,
                           precise: bool) -> None:
        """Sleep to deadline; spin the last `timer_lead` only when `precise`."""
        lead = self.cfg.timer_lead if precise else 0.0
        if deadline - time.monotonic() > lead:
            if self.timer is not None:
                self._wake = loop.create_future()
                self.timer.arm(deadline - lead)
                await self._wake
                self._wake = None
            else:
                await asyncio.sleep(max(0.0, deadline - lead - time.monotonic()))
        if precise:
            self._on_command()  # read what arrived before spinning
            while not self._stop and time.monotonic() < deadline:
                pass

    def _send(self, outs: list[Any]) -> None:
        sock = self.out_sock
        for o in outs:
            dest = self.mocap_addr if isinstance(o, MocapDelivery) else self.sync_addr
            try:
                sock.sendto(o.data, dest)
            except OSError:
                self.stats.send_errors += 1
                continue
            if isinstance(o, MocapDelivery):
                self.stats.mocap_sent += 1
            else:
                self.stats.sync_sent += 1
            late = time.monotonic() - o.deliver_at
            self.lateness.append(late)
            if late > STALL_S:  # one episode per stall, however many sends it delayed
                if o.deliver_at > self._stall_until:
                    self.stalls.append([o.deliver_at, late])
                else:
                    self.stalls[-1][1] = max(self.stalls[-1][1], late)
                self._stall_until = max(self._stall_until, o.deliver_at + late)

    async def run(self, duration: float | None = None) -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        loop.add_reader(self.in_sock.fileno(), self._on_command)
        if self.timer is not None:
            loop.add_reader(self.timer.fd, self._on_timer)
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self.stop)
            except (NotImplementedError, RuntimeError):
                pass
        try:
            loop.add_signal_handler(signal.SIGHUP, self.restart_now)
        except (NotImplementedError, RuntimeError, AttributeError):
            pass
        if self.ctl_sock is not None:
            loop.add_reader(self.ctl_sock.fileno(), self._on_control)
        if self.cfg.gc_freeze:
            gc.collect()
            gc.freeze()
        core = self.core
        wall0 = time.monotonic()
        cpu0 = time.process_time()
        sim0 = core.t
        truth_dt = 1.0 / self.cfg.truth_rate_hz
        next_truth = core.t
        next_flush = wall0 + self.cfg.truth_flush_interval
        end = None if duration is None else wall0 + duration
        next_check = wall0
        try:
            while not self._stop:
                now = time.monotonic()
                # outputs already created are sent on time (timer + spin); events that create
                # outputs (cycle starts, captures) only need a timer wake: their outputs leave
                # later (latency) and get their own precise wake
                t_out = core.next_output_time()
                t_src = min(core.next_source_time(), now + self.cfg.max_wake_interval)
                if end is not None:
                    t_src = min(t_src, end)
                if t_out <= t_src:
                    await self._sleep_until(loop, t_out, precise=True)
                else:
                    await self._sleep_until(loop, t_src, precise=False)
                if self._stop:
                    break
                b0 = time.perf_counter()
                self._send(core.pop_due(time.monotonic()))  # built already: send, then integrate
                self._on_command()  # what arrived while away, before the cycles it may target
                now = time.monotonic()
                self.rx.refresh(now)
                self.stats.wakeups += 1
                if self.target is not None and now >= next_check:
                    next_check = now + TARGET_CHECK_S
                    self._check_target(now)
                truth = self.truth
                while truth is not None and next_truth <= now:
                    if next_truth > core.t:
                        self._send(core.advance(next_truth))
                    truth.sample(core)
                    next_truth += truth_dt
                self._send(core.advance(now))
                if truth is not None:
                    for ev in core.drain_events():
                        truth.event(ev)
                    if now >= next_flush:
                        truth.flush()
                        next_flush = now + self.cfg.truth_flush_interval
                else:
                    core.drain_events()
                self.busy += time.perf_counter() - b0
                if end is not None and now >= end:
                    break
        finally:
            loop.remove_reader(self.in_sock.fileno())
            if self.ctl_sock is not None:
                loop.remove_reader(self.ctl_sock.fileno())
            if self.timer is not None:
                loop.remove_reader(self.timer.fd)
        wall = time.monotonic() - wall0
        cpu = time.process_time() - cpu0
        if self.target is not None:
            self.target.stop()
            self._on_command()  # the reports it sent since the last read: counted, not flown
        summary = self.summary(wall, cpu, core.t - sim0)
        self.close()
        if self.summary_path is not None:
            self.summary_path.write_text(json.dumps(summary, indent=2) + "\n")
        return summary

    def summary(self, wall: float, cpu: float, sim: float) -> dict[str, Any]:
        s: dict[str, Any] = dict(self.extra)
        s.update(self.core.summary())
        v = s["vicon"]
        s["packets"] = {"sent": self.stats.mocap_sent, "dropped": v["dropped"],
                        "duplicated": v["duplicated"], "reordered": v["reordered"],
                        "sync_sent": self.stats.sync_sent, "send_errors": self.stats.send_errors}
        s["commands_received"] = self.stats.commands_received
        s["commands_kernel_stamped"] = self.rx.kernel_stamps
        s["wall_time"] = wall
        s["real_time_factor"] = sim / wall if wall > 0 else None
        s["cpu_fraction"] = cpu / wall if wall > 0 else None
        s["busy_fraction"] = self.busy / wall if wall > 0 else None
        s["max_real_time_factor"] = sim / self.busy if self.busy > 0 else None
        s["send_lateness_us"] = percentile_summary(np.frombuffer(self.lateness, dtype=float), 1e6)
        s["stalls"] = {"over_us": STALL_S * 1e6, "count": len(self.stalls),
                       "episodes": self.stalls[-MAX_STALLS_REPORTED:]}
        s["wakeups"] = self.stats.wakeups
        s["truth_samples"] = 0 if self.truth is None else self.truth.samples
        s["control_requests"] = self.control_requests
        if self.external:
            self._target_summary(s)
        return s

    def _target_summary(self, s: dict[str, Any]) -> None:
        """The DAC target's part of the summary: "dac_target" (the reports' reception, the
        process and its exit counters); "dac" and the watchdog trips from those counters."""
        tgt = self.target
        got = None if tgt is None else tgt.counters
        info: dict[str, Any] = dict(s.get("dac_target") or {})
        info.update(reports_received=self.stats.reports_received,
                    reports_on=list(self.reports_address),
                    process=None if tgt is None else {"argv": tgt.argv, "pid": tgt.pid,
                                                       "returncode": tgt.poll()},
                    counters=got, error=self.error)
        s["dac_target"] = info
        if got is not None:
            s["dac"] = {k: got.get(k) for k in TARGET_DAC_KEYS} | {"source": "dac_target"}
            s["watchdog"]["trips"] = int(got.get("watchdog", 0))

    def close(self) -> None:
        if self.truth is not None:
            for ev in self.core.drain_events():
                self.truth.event(ev)
            self.truth.close()
        self.in_sock.close()
        self.out_sock.close()
        if self.ctl_sock is not None:
            self.ctl_sock.close()
        if self.timer is not None:
            self.timer.close()
            self.timer = None
