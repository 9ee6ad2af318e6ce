"""Flight mode state machine: an explicit transition table with guards.

Modes: IDLE, ARMED, TAKEOFF, HOVER, TRACKING(trajectory), RECOVERY, LANDING, LANDED, KILLED.
Events come from operators (arm, disarm, takeoff, hover, fly NAME, land, abort, kill, reset)
and from the system (takeoff done, trajectory done, tube exit, mocap lost, geofence,
recovered, landed, dac lost). `transition` is a pure function of (state, event, conditions,
now); every event that the table does not allow, or whose guard fails, is refused with a
reason that names the current mode, and the state is left unchanged.

Policy decisions written down here (the paper leaves them open):
- `kill` is accepted in every mode, KILLED included (an operator's kill is never refused).
- `mocap lost` while flying (raised by the core after a configured outage; shorter gaps are
  coasted on the UKF) goes to RECOVERY: damp rotation and restore upright on the coasting
  estimate, then land; if poses stay away the core descends blind and finally kills (the
  robot has no onboard sensing, so the estimate is worthless after a second or two).
  On the ground (ARMED, LANDED) it disarms (-> IDLE).
- `dac lost` likewise: KILLED when flying (commands no longer reach the actuators; the DAC
  watchdog ramps them down), IDLE on the ground.
- `abort` while flying -> RECOVERY (the fallback: damp rotation, restore upright, then land);
  on the ground (ARMED, LANDED) it disarms. `geofence` while flying (except RECOVERY, which is
  already the fallback) -> RECOVERY.
- `mocap blind` (no pose past the blind-descent time, or the filter has stopped coasting
  first) ends RECOVERY in LANDING, flown blind
  by the core; `crash` (the robot lies tipped over on the floor) kills from any flying mode.
- RECOVERY ends by itself (`recovered` -> LANDING); operator hover / land / fly requests are
  refused until then, since position control is not yet safe.
- `fly NAME` on the ground (ARMED or LANDED) flies the whole library trajectory, as the
  paper flies them: takeoff and landing included, the policy was trained on exactly that;
  the core also checks the robot rests at the trajectory's start. From HOVER it flies the
  trajectory's airborne part as a primitive, from the hover point
  (flight_server.core.primitives; the core checks the robot is settled, the path keeps
  clear of the geofence and the state is inside the policy's tube at the hand-over).
  `trajectory done` (a trajectory or primitive that ends in the air) -> HOVER at its end
  point; `landed` ends any flight (LANDED).
- LANDED is still armed: `takeoff` flies again, `disarm` -> IDLE. `reset` leaves KILLED only.
- `land` while LANDING is accepted and changes nothing (the landing goes on as it was): an
  operator's client retries `land` with a fresh nonce when its reply is lost, and the
  retry must not come back as a refusal of a landing that is under way.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum


class Mode(Enum):
    IDLE = "IDLE"
    ARMED = "ARMED"
    TAKEOFF = "TAKEOFF"
    HOVER = "HOVER"
    TRACKING = "TRACKING"
    RECOVERY = "RECOVERY"
    LANDING = "LANDING"
    LANDED = "LANDED"
    KILLED = "KILLED"


FLYING = frozenset({Mode.TAKEOFF, Mode.HOVER, Mode.TRACKING, Mode.RECOVERY, Mode.LANDING})
"""Modes in which the actuators are driven by a controller."""
FLYING_NAMES = frozenset(m.value for m in FLYING)
"""The flying modes by name, as a status or a flight log spells them (without a trajectory)."""


class Event(Enum):
    # operator commands
    ARM = "arm"
    DISARM = "disarm"
    TAKEOFF = "takeoff"
    HOVER = "hover"
    FLY = "fly"
    LAND = "land"
    ABORT = "abort"
    KILL = "kill"
    RESET = "reset"
    # system events
    TAKEOFF_DONE = "takeoff_done"
    TRAJECTORY_DONE = "trajectory_done"
    TUBE_EXIT = "tube_exit"
    MOCAP_LOST = "mocap_lost"
    GEOFENCE = "geofence"
    RECOVERED = "recovered"
    LANDED = "landed"
    DAC_LOST = "dac_lost"
    MOCAP_BLIND = "mocap_blind"
    CRASH = "crash"


OPERATOR_EVENTS = frozenset({Event.ARM, Event.DISARM, Event.TAKEOFF, Event.HOVER, Event.FLY,
                             Event.LAND, Event.ABORT, Event.KILL, Event.RESET})


@dataclass(frozen=True)
class ModeState:
    """The current mode; trajectory is the name flown in TRACKING (None otherwise);
    since: s, time of entry (the caller's clock)."""

    mode: Mode = Mode.IDLE
    trajectory: str | None = None
    since: float = 0.0

    def __str__(self) -> str:
        return f"TRACKING({self.trajectory})" if self.mode is Mode.TRACKING else self.mode.value


@dataclass(frozen=True)
class Conditions:
    """What the guards look at. estimate_healthy: the state estimate is valid and fresh.
    flyable: trajectory names that can be flown now (policy and reference loaded)."""

    estimate_healthy: bool = False
    flyable: frozenset[str] = frozenset()


@dataclass(frozen=True)
class Transition:
    """Outcome of one event: accepted or refused (with the reason); `after` is the new state
    (equal to `before` when refused)."""

    accepted: bool
    event: Event
    before: ModeState
    after: ModeState
    reason: str = ""

    @property
    def changed(self) -> bool:
        return self.after.mode is not self.before.mode or \
            self.after.trajectory != self.before.trajectory


Guard = Callable[[Conditions, str | None], str | None]
"""A guard returns None when the transition may go ahead, else the reason it may not."""


def _healthy(c: Conditions, _: str | None) -> str | None:
    return None if c.estimate_healthy else "state estimate not healthy"


def _fly(c: Conditions, name: str | None) -> str | None:
    if not name:
        return "fly needs a trajectory name"
    if not c.estimate_healthy:
        return "state estimate not healthy"
    if name not in c.flyable:
        known = ", ".join(sorted(c.flyable)) or "none"
        return f"trajectory {name!r} has no loaded policy/reference (available: {known})"
    return None


_ALL = tuple(Mode)
_GROUND_ARMED = (Mode.ARMED, Mode.LANDED)
_AIR = (Mode.TAKEOFF, Mode.HOVER, Mode.TRACKING, Mode.RECOVERY, Mode.LANDING)

_Row = tuple[Mode, Guard | None]
TABLE: dict[tuple[Mode, Event], _Row] = {}


def _add(sources: tuple[Mode, ...] | Mode, event: Event, target: Mode,
         guard: Guard | None = None) -> None:
    for s in (sources,) if isinstance(sources, Mode) else sources:
        TABLE[(s, event)] = (target, guard)


_add(_ALL, Event.KILL, Mode.KILLED)
_add(Mode.KILLED, Event.RESET, Mode.IDLE)
_add(Mode.IDLE, Event.ARM, Mode.ARMED, _healthy)
_add(_GROUND_ARMED, Event.DISARM, Mode.IDLE)
_add(_GROUND_ARMED, Event.ABORT, Mode.IDLE)
_add(_GROUND_ARMED, Event.TAKEOFF, Mode.TAKEOFF, _healthy)
_add(_GROUND_ARMED, Event.MOCAP_LOST, Mode.IDLE)
_add(_GROUND_ARMED, Event.DAC_LOST, Mode.IDLE)
_add(Mode.TAKEOFF, Event.TAKEOFF_DONE, Mode.HOVER)
_add((Mode.TAKEOFF, Mode.TRACKING), Event.HOVER, Mode.HOVER)
_add(Mode.LANDING, Event.HOVER, Mode.HOVER, _healthy)
_add((Mode.ARMED, Mode.LANDED, Mode.HOVER), Event.FLY, Mode.TRACKING, _fly)
_add(Mode.TRACKING, Event.TRAJECTORY_DONE, Mode.HOVER)
_add(Mode.TRACKING, Event.TUBE_EXIT, Mode.RECOVERY)
_add((Mode.TAKEOFF, Mode.HOVER, Mode.TRACKING, Mode.LANDING), Event.LAND, Mode.LANDING)
_add((Mode.TAKEOFF, Mode.HOVER, Mode.TRACKING, Mode.LANDING), Event.ABORT, Mode.RECOVERY)
_add((Mode.TAKEOFF, Mode.HOVER, Mode.TRACKING, Mode.LANDING), Event.GEOFENCE, Mode.RECOVERY)
_add(Mode.RECOVERY, Event.RECOVERED, Mode.LANDING)
_add((Mode.TRACKING, Mode.RECOVERY, Mode.LANDING), Event.LANDED, Mode.LANDED)
_add((Mode.TAKEOFF, Mode.HOVER, Mode.TRACKING, Mode.LANDING), Event.MOCAP_LOST, Mode.RECOVERY)
_add(_AIR, Event.DAC_LOST, Mode.KILLED)
_add(Mode.RECOVERY, Event.MOCAP_BLIND, Mode.LANDING)
_add(_AIR, Event.CRASH, Mode.KILLED)


def _refusal(state: ModeState, event: Event) -> str:
    mode = state.mode
    if mode is Mode.KILLED:
        return f"{event.value} refused in mode {state}: reset first"
    if event is Event.DISARM and mode in FLYING:
        return f"disarm refused in mode {state}: flying, land first (or kill)"
    if mode is Mode.RECOVERY and event in (Event.HOVER, Event.LAND, Event.FLY, Event.ABORT,
                                           Event.GEOFENCE):
        return f"{event.value} refused in mode {state}: recovery in progress, it lands by itself"
    if event is Event.FLY:
        return (f"fly refused in mode {state}: fly starts on the ground (ARMED, LANDED) or "
                f"from HOVER")
    return f"{event.value} not allowed in mode {state}"


def transition(state: ModeState, event: Event, cond: Conditions, now: float,
               trajectory: str | None = None) -> Transition:
    """Apply one event (with the trajectory name for `fly`); pure function."""
    row = TABLE.get((state.mode, event))
    if row is None:
        return Transition(False, event, state, state, _refusal(state, event))
    target, guard = row
    if guard is not None:
        why = guard(cond, trajectory)
        if why is not None:
            return Transition(False, event, state, state,
                              f"{event.value} refused in mode {state}: {why}")
    after = ModeState(target, trajectory if target is Mode.TRACKING else None, now)
    return Transition(True, event, state, after)


class ModeMachine:
    """The state machine with its state held: `handle` applies `transition` and keeps the
    result; `history` is not kept here (the core logs transitions)."""

    def __init__(self, now: float = 0.0) -> None:
        self.state = ModeState(Mode.IDLE, None, now)

    @property
    def mode(self) -> Mode:
        return self.state.mode

    def handle(self, event: Event, cond: Conditions, now: float,
               trajectory: str | None = None) -> Transition:
        tr = transition(self.state, event, cond, now, trajectory)
        self.state = tr.after
        return tr
