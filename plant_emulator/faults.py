"""Fault injection: a schedule of faults, their triggers, the windows in which they act and
their firing.

A `Fault` (frozen) says what goes wrong (`kind`), when relative to its trigger (`at`, s) and for
how long (`duration`, s; `inf` is for good). Triggers:
- "time": `at` is seconds after the core's start time t0 (emulator host time - t0);
- "enable": seconds after the arrival of the first DAC command with FLAG_ENABLE;
- "takeoff": seconds after the first lift-off from the floor;
- "manual": armed, fired by `PlantCore.fire(name, now)` (lockstep) or the shell's control
  socket / signal (docs/emulator.md); `at` is then seconds after the firing.
`PlantCore.inject(fault, now)` starts any fault at now + fault.at regardless of its trigger.

Kinds and their parameters (unused parameters keep their defaults):
- mocap_outage: no Vicon datagram leaves for frames captured in the window (frame numbers go
  on, as when the Tracker keeps running and the link is down);
- mocap_loss: each frame captured in the window is dropped with `probability`;
- mocap_delay: frames captured in the window leave `delay` s later than usual; order is kept
  (a later frame never leaves before an earlier one), so the spike ends in a burst;
- mocap_duplicate: each frame in the window is sent `count` extra times, `delay` s apart;
- mocap_reorder: each frame in the window is held back by `delay` s with `probability`;
- second_body: a second rigid body `body_name` at `body_position` (m) appears in every packet
  during the window (listed first);
- dac_sync_lost: the DAC sends no cycle sync during the window but keeps applying commands;
- impulse: a force `force` (N, world) and torque `torque` (N m, body) act during the window;
- tether_snag: the tether catches during the window: an extra pull of `pull` (N) towards its
  anchor at the attachment, as its random snags do (plant_emulator.environment.tether), at a
  chosen time, strength and length (stress tests; no effect without a tether);
- emulator_restart: the emulator process goes down for `duration` s (no output, commands
  lost, DAC outputs zero, the robot keeps moving under gravity) and comes back: the DAC cycle
  counter restarts at 0 (new DAC clock epoch), Vicon frame numbers restart at frame_start.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from protocol import ConfigError, Section

KINDS = ("mocap_outage", "mocap_loss", "mocap_delay", "mocap_duplicate", "mocap_reorder",
         "second_body", "dac_sync_lost", "impulse", "tether_snag", "emulator_restart")
TRIGGERS = ("time", "enable", "takeoff", "manual")
MOCAP_KINDS = frozenset({"mocap_outage", "mocap_loss", "mocap_delay", "mocap_duplicate",
                         "mocap_reorder", "second_body"})
_EPS_T = 1e-12  # s: a restart ending within it of the downtime's end ends the downtime


@dataclass(frozen=True)
class Fault:
    """One scheduled fault. Times in s, force in N (world), torque in N m (body), pull in N
    (a tether snag's, towards the anchor)."""

    kind: str
    at: float = 0.0
    duration: float = 0.0
    trigger: str = "time"
    name: str = ""
    probability: float = 1.0
    delay: float = 0.0
    count: int = 1
    force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque: tuple[float, float, float] = (0.0, 0.0, 0.0)
    body_name: str = "robot_2"
    body_position: tuple[float, float, float] = (0.3, 0.3, 0.0)
    pull: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"fault.kind: expected one of {KINDS}, got {self.kind!r}")
        if self.trigger not in TRIGGERS:
            raise ConfigError(f"fault.trigger: expected one of {TRIGGERS}, got "
                              f"{self.trigger!r}")
        if not (self.at >= 0.0 and self.duration >= 0.0 and self.delay >= 0.0):
            raise ConfigError(f"fault {self.kind}: at, duration, delay must be >= 0, got "
                              f"{self.at}, {self.duration}, {self.delay}")
        if not 0.0 <= self.probability <= 1.0:
            raise ConfigError(f"fault {self.kind}: probability must be in [0, 1], got "
                              f"{self.probability}")
        if not 0.0 <= self.pull <= 0.1:
            raise ConfigError(f"fault {self.kind}: pull must be in [0, 0.1] N, got {self.pull}")
        if self.kind == "emulator_restart" and not math.isfinite(self.duration):
            raise ConfigError("fault emulator_restart: duration (downtime) must be finite")
        if not self.name:
            object.__setattr__(self, "name", self.kind)

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "name": self.name, "trigger": self.trigger, "at": self.at,
                "duration": self.duration}


_FAULT_KEYS = ("kind", "at", "duration", "trigger", "name", "probability", "delay", "count",
               "force", "torque", "body_name", "body_position", "pull")


def fault_from_dict(d: dict[str, Any], where: str) -> Fault:
    """Validate one [[fault]] table (errors name the key and value)."""
    s = Section(d, where)
    s.unknown_keys(_FAULT_KEYS)
    dflt = Fault("impulse")
    f3 = s.floats("force", 3, dflt.force)
    t3 = s.floats("torque", 3, dflt.torque)
    b3 = s.floats("body_position", 3, dflt.body_position)
    dur = s.table.get("duration", 0.0)
    if isinstance(dur, float) and math.isinf(dur) and dur > 0:
        duration = math.inf
    else:
        duration = s.float("duration", 0.0, lo=0.0)
    return Fault(
        kind=s.str("kind", choices=KINDS),
        at=s.float("at", 0.0, lo=0.0),
        duration=duration,
        trigger=s.str("trigger", "time", choices=TRIGGERS),
        name=s.str("name", ""),
        probability=s.float("probability", 1.0, lo=0.0, hi=1.0),
        delay=s.float("delay", 0.0, lo=0.0, hi=10.0),
        count=s.int("count", 1, lo=1, hi=100),
        force=(f3[0], f3[1], f3[2]),
        torque=(t3[0], t3[1], t3[2]),
        body_name=s.str("body_name", dflt.body_name),
        body_position=(b3[0], b3[1], b3[2]),
        pull=s.float("pull", 0.0, lo=0.0, hi=0.1),
    )


@dataclass(frozen=True)
class ActiveFault:
    """A fault with its window [start, end) in host time (s)."""

    fault: Fault
    start: float
    end: float

    def covers(self, t: float) -> bool:
        return self.start <= t < self.end


class FaultSchedule:
    """The faults of a scenario and those injected; tracks triggers and windows.

    Lookup by kind at a time is a scan of the few windows of that kind: cheap, and nothing is
    scanned while no fault of the kind was ever started.
    """

    def __init__(self, faults: tuple[Fault, ...], t0: float) -> None:
        self.t0 = float(t0)
        self.waiting: list[Fault] = []
        self.windows: dict[str, list[ActiveFault]] = {}
        self.log: list[dict[str, Any]] = []
        self.enable_time: float | None = None
        self.takeoff_time: float | None = None
        for f in faults:
            if f.trigger == "time":
                self.start(f, self.t0 + f.at)
            else:
                self.waiting.append(f)

    def start(self, f: Fault, start: float) -> ActiveFault:
        """Open the window of f at host time start (s)."""
        a = ActiveFault(f, start, start + f.duration)
        self.windows.setdefault(f.kind, []).append(a)
        self.log.append({**f.as_dict(), "start": start, "end": a.end})
        return a

    def _fire_waiting(self, trigger: str, t: float) -> list[ActiveFault]:
        out = []
        keep = []
        for f in self.waiting:
            if f.trigger == trigger:
                out.append(self.start(f, t + f.at))
            else:
                keep.append(f)
        self.waiting = keep
        return out

    def on_enable(self, t: float) -> list[ActiveFault]:
        """First FLAG_ENABLE command arrived at host time t: start the "enable" faults."""
        if self.enable_time is not None:
            return []
        self.enable_time = t
        return self._fire_waiting("enable", t)

    def on_takeoff(self, t: float) -> list[ActiveFault]:
        if self.takeoff_time is not None:
            return []
        self.takeoff_time = t
        return self._fire_waiting("takeoff", t)

    def fire(self, name: str, t: float) -> list[ActiveFault]:
        """Fire the waiting manual faults called `name` ("" fires every manual fault)."""
        out = []
        keep = []
        for f in self.waiting:
            if f.trigger == "manual" and (not name or f.name == name):
                out.append(self.start(f, t + f.at))
            else:
                keep.append(f)
        self.waiting = keep
        return out

    def active(self, kind: str, t: float) -> list[Fault]:
        """Faults of `kind` whose window covers host time t (s)."""
        ws = self.windows.get(kind)
        if not ws:
            return []
        return [a.fault for a in ws if a.covers(t)]

    def any_started(self, kinds: frozenset[str]) -> bool:
        return any(k in self.windows for k in kinds)

    def last_end(self, kind: str) -> float:
        """Latest window end of `kind` (s), -inf if none."""
        ws = self.windows.get(kind)
        return max((a.end for a in ws), default=-math.inf) if ws else -math.inf


class FaultFirer:
    """Fires the faults of a scenario and times the emulator restarts.

    Every fault started is announced to emit as a "fault" event (a dict). An emulator_restart
    queues two actions: "down" at the start of its window and "up" at its end. down_until
    (host time, s) is the end of the downtime, -inf before the first one. t0: host time (s)
    from which the "time" faults count.
    """

    def __init__(self, faults: tuple[Fault, ...], t0: float,
                 emit: Callable[[dict[str, object]], None]) -> None:
        self.schedule = FaultSchedule(faults, t0)
        self.down_until = -math.inf
        self._emit = emit
        self._actions: list[tuple[float, int, str, Fault]] = []
        self._seq = 0
        self.started([a for ws in self.schedule.windows.values() for a in ws])

    def started(self, actives: list[ActiveFault]) -> None:
        """Announce the faults just started and queue the actions of the restarts among them."""
        for a in actives:
            self._emit({"t": a.start, "kind": "fault", "fault": a.fault.kind,
                        "name": a.fault.name, "end": a.end})
            if a.fault.kind == "emulator_restart":
                self._seq += 1
                heapq.heappush(self._actions, (a.start, self._seq, "down", a.fault))
                self._seq += 1
                heapq.heappush(self._actions, (a.end, self._seq, "up", a.fault))

    def inject(self, fault: Fault, t: float) -> None:
        """Start `fault` at host time t + fault.at (s), whatever its trigger."""
        self.started([self.schedule.start(fault, t + fault.at)])

    def fire(self, name: str, t: float) -> int:
        """Fire the waiting manual faults called name ("" = all) at host time t (s).
        Returns how many started."""
        act = self.schedule.fire(name, t)
        self.started(act)
        return len(act)

    def on_enable(self, t: float) -> None:
        """A command with FLAG_ENABLE arrived at host time t (s)."""
        if self.schedule.enable_time is None:
            self.started(self.schedule.on_enable(t))

    def on_takeoff(self, t: float) -> None:
        """The robot lifted off the floor at host time t (s)."""
        if self.schedule.takeoff_time is None:
            self.started(self.schedule.on_takeoff(t))

    def next_action_time(self) -> float:
        """Host time (s) of the next queued action, inf if none."""
        return self._actions[0][0] if self._actions else math.inf

    def pop_action(self) -> str:
        """Take the next queued action, due at next_action_time().

        Returns "down" when the emulator goes down (down_until extended), "up" when it comes
        back, and "" for the end of a downtime a later restart extended.
        """
        t, _, what, fault = heapq.heappop(self._actions)
        if what == "down":
            self.down_until = max(self.down_until, t + fault.duration)
            return "down"
        if t < self.down_until - _EPS_T:
            return ""
        return "up"
