"""The DAC as an external target drives it: the emulator applies the amplitudes it reports.

With a DAC target (firmware/dac_target, docs/embedded.md) the target receives the server's
commands, latches them and sends the syncs; it reports every cycle it starts to the emulator
as an amplitude message (below). `TargetDac` stands in for `DacModel` in the core: its cycle
starts are these reports, at their host times, so the core's latch path (saturation, lift
maps, the delayed actuator filter) runs unchanged. It decodes no command and sends no sync.

Amplitude message (target -> emulator, msgpack):
  ["A", 1, cycle, dac_time, [V1..V4], state, flags, applied, late, missed, watchdog]
  cycle: index of the cycle that just started; dac_time: DAC clock (s) at its start;
  V1..V4: the amplitudes (V) it drives from then on (latched, or ramped by the watchdog);
  state: "idle", "active", "tripped" or "killed" (DacModel.state); flags: those of the command
  applied last; applied, late, missed, watchdog: the sync message's counters.

Clocks: cycle k starts at host time epoch + dac_time_k. The epoch is known when the target
runs on this host with `--epoch` (DAC time = CLOCK_MONOTONIC - epoch, the same clock as the
emulator's host time); otherwise it is fitted as the smallest (arrival - dac_time) over the
last `window` reports (the early edge: delays only add), which follows a drifting remote clock
and places each cycle start one minimal path latency late.

A report reaches the emulator a path latency after its cycle start; the core applies it at
that start (its filter input then changes delay later) unless the physics has already passed
that time (`late_for_physics`). When reports stop, the emulator holds the last amplitudes: the
target's watchdog ramps them down and its reports carry the ramp.
"""

from __future__ import annotations

import array
import math
from collections import deque
from dataclasses import dataclass

import msgpack
import numpy as np

from plant_emulator.actuation.dac import DacModel, DacScenario, WatchdogTrip
from protocol import FLAG_ENABLE, MAX_AMPLITUDE_V, DecodeError

AMPLITUDE_VERSION = 1
STATES = ("idle", "active", "tripped", "killed")
_MAX_MESSAGE = 256
_I63 = 2**63 - 1


@dataclass(frozen=True)
class AmplitudeReport:
    """One decoded amplitude message (see the module docstring); times in s, amplitudes in V."""

    cycle: int
    dac_time: float
    amplitudes: tuple[float, float, float, float]
    state: str = "active"
    flags: int = 0
    applied: int = 0
    late: int = 0
    missed: int = 0
    watchdog: int = 0


def encode_amplitude_report(r: AmplitudeReport) -> bytes:
    """The message as the target sends it."""
    return msgpack.packb(["A", AMPLITUDE_VERSION, r.cycle, float(r.dac_time),
                          [float(a) for a in r.amplitudes], r.state, r.flags, r.applied,
                          r.late, r.missed, r.watchdog], use_bin_type=True)


def _count(v: object, name: str, hi: int = _I63) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise DecodeError("bad_field", f"{name} must be an integer, got {type(v).__name__}")
    if not 0 <= v <= hi:
        raise DecodeError("out_of_range", f"{name}={v} outside [0, {hi}]")
    return v


def _number(v: object, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise DecodeError("bad_field", f"{name} must be a number, got {type(v).__name__}")
    x = float(v)
    if not math.isfinite(x):
        raise DecodeError("non_finite", f"{name}={x}")
    return x


def decode_amplitude_report(data: bytes) -> AmplitudeReport:
    """Validate and decode one amplitude message; raises protocol.DecodeError (its reasons)."""
    if len(data) > _MAX_MESSAGE:
        raise DecodeError("oversized", f"{len(data)} bytes > {_MAX_MESSAGE}")
    if not data:
        raise DecodeError("short", "empty datagram")
    try:
        obj = msgpack.unpackb(data, raw=False, max_array_len=16, max_map_len=0,
                              max_str_len=8, max_bin_len=0)
    except Exception as exc:  # msgpack raises several types; all mean "malformed"
        raise DecodeError("malformed", f"not msgpack: {type(exc).__name__}") from exc
    if not isinstance(obj, list) or len(obj) < 2:
        raise DecodeError("malformed", "expected a msgpack array")
    if obj[0] != "A":
        raise DecodeError("wrong_type", f"expected message type 'A', got {obj[0]!r}")
    if type(obj[1]) is not int or obj[1] != AMPLITUDE_VERSION:
        raise DecodeError("wrong_version", f"version {obj[1]!r}, expected {AMPLITUDE_VERSION}")
    if len(obj) != 11:
        raise DecodeError("malformed", f"{len(obj)} fields, expected 11")
    amps = obj[4]
    if not isinstance(amps, list) or len(amps) != 4:
        raise DecodeError("bad_field", "amplitudes must be a list of 4 numbers")
    a = [_number(x, f"amplitude[{i}]") for i, x in enumerate(amps)]
    if any(not 0.0 <= x <= MAX_AMPLITUDE_V for x in a):
        raise DecodeError("out_of_range", f"amplitudes {a} outside [0, {MAX_AMPLITUDE_V}]")
    if obj[5] not in STATES:
        raise DecodeError("bad_field", f"state {obj[5]!r} not one of {STATES}")
    return AmplitudeReport(
        cycle=_count(obj[2], "cycle"), dac_time=_number(obj[3], "dac_time"),
        amplitudes=(a[0], a[1], a[2], a[3]), state=str(obj[5]),
        flags=_count(obj[6], "flags", 0xFFFFFFFF), applied=_count(obj[7], "applied"),
        late=_count(obj[8], "late"), missed=_count(obj[9], "missed"),
        watchdog=_count(obj[10], "watchdog"))


class TargetClock:
    """Host time (s) of a DAC time (s): epoch + dac_time, the epoch known or fitted."""

    def __init__(self, epoch: float | None = None, window: int = 330) -> None:
        self.known = epoch is not None
        self.epoch = 0.0 if epoch is None else float(epoch)
        self.window = int(window)
        self._n = 0
        self._mins: deque[tuple[int, float]] = deque()  # increasing (index, arrival - dac_time)

    def observe(self, dac_time: float, arrival: float) -> None:
        """A report of the cycle that started at dac_time (s) arrived at host time arrival."""
        if self.known:
            return
        d = arrival - dac_time
        q = self._mins
        while q and q[-1][1] >= d:
            q.pop()
        q.append((self._n, d))
        while q[0][0] <= self._n - self.window:
            q.popleft()
        self._n += 1
        self.epoch = q[0][1]

    def host_time(self, dac_time: float) -> float:
        return self.epoch + dac_time

    def dac_time(self, t: float) -> float:
        return t - self.epoch


@dataclass
class LinkCounters:
    """The reports as the emulator received them."""

    received: int = 0
    applied: int = 0
    stale: int = 0
    gaps: int = 0
    bad: int = 0
    late_for_physics: int = 0
    max_late_for_physics: float = 0.0  # s
    max_latency: float = 0.0  # s, arrival - host time of the cycle start


class TargetDac(DacModel):
    """DacModel's place in the core when an external target latches: the cycle starts are
    the target's reports (queued by `receive`, started at max(host cycle start, core time
    at receipt)); amplitudes, state and counters are the target's. Times in s (host)."""

    def __init__(self, period: float, v_limit: float, clock: TargetClock,
                 watchdog_timeout: float = 0.05, watchdog_ramp: float = 0.02,
                 max_lead_cycles: int = 330) -> None:
        self.clock = clock
        super().__init__(DacScenario(0.0, 0.0, 0.0, 0.0, watchdog_timeout, watchdog_ramp,
                                     max_lead_cycles), period, v_limit, 0.0)
        self.link = LinkCounters()
        self.latencies = array.array("d")  # s, arrival - host cycle start, per report
        self.flags = 0
        self.last_cycle = -1
        self.enabled_at: float | None = None
        self.killed_at: float | None = None
        self._queue: deque[tuple[float, float, AmplitudeReport]] = deque()

    def dac_time(self, t: float) -> float:
        return self.clock.dac_time(t)

    def cycle_host_time(self, k: int) -> float:
        return self.clock.host_time(k * self.period)

    @property
    def next_cycle_time(self) -> float:
        """Host time (s) at which the next received report is started, inf if none."""
        return self._queue[0][0] if self._queue else math.inf

    def receive(self, data: bytes, arrival: float, now: float) -> None:
        """A report datagram arrived at host time arrival (s); now: the core's time (s)."""
        lk = self.link
        lk.received += 1
        try:
            r = decode_amplitude_report(data)
        except DecodeError as exc:
            lk.bad += 1
            self.counters.bad[exc.reason] = self.counters.bad.get(exc.reason, 0) + 1
            return
        if r.cycle <= self.last_cycle:
            lk.stale += 1
            return
        if self.last_cycle >= 0 and r.cycle > self.last_cycle + 1:
            lk.gaps += r.cycle - self.last_cycle - 1
        self.last_cycle = r.cycle
        self.clock.observe(r.dac_time, arrival)
        t_k = self.clock.host_time(r.dac_time)
        late = arrival - t_k
        self.latencies.append(late)
        lk.max_latency = max(lk.max_latency, late)
        self._queue.append((max(t_k, now), t_k, r))

    def start_cycle(self) -> tuple[int, float, bool]:
        """Start the next received cycle. Returns (k, host time of its start, changed)."""
        _, t_k, r = self._queue.popleft()
        self.link.applied += 1
        old = self.amplitudes
        self.amplitudes = np.array(r.amplitudes)
        c = self.counters
        c.cycles += 1
        c.applied, c.late, c.missed = r.applied, r.late, r.missed
        self.k_next = r.cycle + 1
        if r.state == "tripped" and (self.state != "tripped" or r.watchdog > len(self.trips)):
            a = r.amplitudes  # held at the trip: the ramp starts from them
            self.trips.append(WatchdogTrip(t_k, r.cycle, r.dac_time,
                                           (float(a[0]), float(a[1]), float(a[2]),
                                            float(a[3]))))
        elif self.state == "tripped" and r.state != "tripped" and self.trips:
            self.trips[-1].recovered_at = t_k
        if r.state == "killed" and self.state != "killed":
            self.killed_at = t_k
            c.kills += 1
        if r.flags & FLAG_ENABLE and self.enabled_at is None:
            self.enabled_at = t_k
        self.state = r.state
        self.flags = r.flags
        return r.cycle, t_k, self.amplitudes.tolist() != old.tolist()

    def link_summary(self) -> dict[str, object]:
        """The reports' reception for the summary JSON (latencies in us)."""
        lk = self.link
        lat = np.frombuffer(self.latencies, dtype=float) * 1e6
        pct = ({"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                "max": float(lat.max())} if lat.size else None)
        return {"clock": "epoch" if self.clock.known else "fitted", "epoch": self.clock.epoch,
                "received": lk.received, "applied": lk.applied, "queued": len(self._queue),
                "stale": lk.stale,
                "gaps": lk.gaps, "bad": lk.bad, "latency_us": pct,
                "late_for_physics": lk.late_for_physics,
                "max_late_for_physics_us": 1e6 * lk.max_late_for_physics,
                "last_cycle": self.last_cycle, "state": self.state}
