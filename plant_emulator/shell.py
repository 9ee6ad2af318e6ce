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
"""

from __future__ import annotations

import array
import asyncio
import gc
import json
import math
import signal
import socket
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
    wakeups: int = 0


STALL_S = 1e-3
"""A send later than this (s) is a stall of the emulator's process (host scheduling)."""
MAX_STALLS_REPORTED = 1000


class EmulatorShell:
    """Owns the sockets, the timer and the truth log around one PlantCore."""

    def __init__(self, core: PlantCore, cfg: ShellConfig, mocap: tuple[str, int],
                 dac_command: tuple[str, int], dac_sync: tuple[str, int],
                 truth: TruthWriter | None = None, summary_path: Path | None = None,
                 extra_summary: dict[str, Any] | None = None,
                 control: tuple[str, int] | None = None) -> None:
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
        self.in_sock.bind(dac_command)
        self.in_sock.setblocking(False)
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

    def _on_command(self) -> None:
        """Hand every queued DAC command to the core with its arrival time."""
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
        return s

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
