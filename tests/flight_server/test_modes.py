"""Mode state machine: every (mode, event) pair, allowed and refused, and every guard."""

from __future__ import annotations

import itertools

import pytest

from flight_server.core import (
    FLYING,
    TABLE,
    Conditions,
    Event,
    Mode,
    ModeMachine,
    ModeState,
    transition,
)

M, E = Mode, Event
AIR = (M.TAKEOFF, M.HOVER, M.TRACKING, M.RECOVERY, M.LANDING)

# The specification: (mode, event) -> target. Anything absent must be refused.
EXPECTED: dict[tuple[Mode, Event], Mode] = {
    **{(m, E.KILL): M.KILLED for m in Mode},
    (M.KILLED, E.RESET): M.IDLE,
    (M.IDLE, E.ARM): M.ARMED,
    (M.ARMED, E.DISARM): M.IDLE, (M.LANDED, E.DISARM): M.IDLE,
    (M.ARMED, E.ABORT): M.IDLE, (M.LANDED, E.ABORT): M.IDLE,
    (M.ARMED, E.TAKEOFF): M.TAKEOFF, (M.LANDED, E.TAKEOFF): M.TAKEOFF,
    (M.ARMED, E.MOCAP_LOST): M.IDLE, (M.LANDED, E.MOCAP_LOST): M.IDLE,
    (M.ARMED, E.DAC_LOST): M.IDLE, (M.LANDED, E.DAC_LOST): M.IDLE,
    (M.TAKEOFF, E.TAKEOFF_DONE): M.HOVER,
    (M.TAKEOFF, E.HOVER): M.HOVER, (M.TRACKING, E.HOVER): M.HOVER,
    (M.LANDING, E.HOVER): M.HOVER,
    (M.ARMED, E.FLY): M.TRACKING, (M.LANDED, E.FLY): M.TRACKING,
    (M.HOVER, E.FLY): M.TRACKING,
    (M.TRACKING, E.TRAJECTORY_DONE): M.HOVER,
    (M.TRACKING, E.TUBE_EXIT): M.RECOVERY,
    (M.TAKEOFF, E.LAND): M.LANDING, (M.HOVER, E.LAND): M.LANDING,
    (M.TRACKING, E.LAND): M.LANDING, (M.LANDING, E.LAND): M.LANDING,
    **{(m, E.ABORT): M.RECOVERY for m in (M.TAKEOFF, M.HOVER, M.TRACKING, M.LANDING)},
    **{(m, E.GEOFENCE): M.RECOVERY for m in (M.TAKEOFF, M.HOVER, M.TRACKING, M.LANDING)},
    (M.RECOVERY, E.RECOVERED): M.LANDING,
    (M.TRACKING, E.LANDED): M.LANDED, (M.RECOVERY, E.LANDED): M.LANDED,
    (M.LANDING, E.LANDED): M.LANDED,
    **{(m, E.MOCAP_LOST): M.RECOVERY for m in (M.TAKEOFF, M.HOVER, M.TRACKING, M.LANDING)},
    **{(m, E.DAC_LOST): M.KILLED for m in AIR},
    (M.RECOVERY, E.MOCAP_BLIND): M.LANDING,
    **{(m, E.CRASH): M.KILLED for m in AIR},
}

GOOD = Conditions(estimate_healthy=True, flyable=frozenset({"saccade", "flip"}))
BAD_ESTIMATE = Conditions(estimate_healthy=False, flyable=frozenset({"saccade"}))


def _state(mode: Mode) -> ModeState:
    return ModeState(mode, "saccade" if mode is M.TRACKING else None, 1.0)


def test_table_is_exactly_the_specification() -> None:
    assert {k: v[0] for k, v in TABLE.items()} == EXPECTED


@pytest.mark.parametrize(("mode", "event"), list(itertools.product(Mode, Event)),
                         ids=lambda x: x.value)
def test_every_pair(mode: Mode, event: Event) -> None:
    st = _state(mode)
    tr = transition(st, event, GOOD, now=2.0, trajectory="saccade")
    assert tr.before == st and tr.event is event
    if (mode, event) in EXPECTED:
        target = EXPECTED[(mode, event)]
        assert tr.accepted, tr.reason
        assert tr.after.mode is target
        assert tr.after.since == 2.0
        assert tr.after.trajectory == ("saccade" if target is M.TRACKING else None)
        assert tr.reason == ""
    else:
        assert not tr.accepted
        assert tr.after == st
        assert str(st) in tr.reason and event.value in tr.reason


GUARDED = [(M.IDLE, E.ARM), (M.ARMED, E.TAKEOFF), (M.LANDED, E.TAKEOFF),
           (M.LANDING, E.HOVER), (M.ARMED, E.FLY), (M.LANDED, E.FLY), (M.HOVER, E.FLY)]


@pytest.mark.parametrize(("mode", "event"), GUARDED, ids=lambda x: x.value)
def test_guards_need_a_healthy_estimate(mode: Mode, event: Event) -> None:
    tr = transition(_state(mode), event, BAD_ESTIMATE, 0.0, trajectory="saccade")
    assert not tr.accepted and tr.after.mode is mode
    assert mode.value in tr.reason and "estimate" in tr.reason


def test_unguarded_transitions_ignore_the_estimate() -> None:
    guarded = set(GUARDED)
    for (mode, event), target in EXPECTED.items():
        if (mode, event) in guarded:
            continue
        tr = transition(_state(mode), event, BAD_ESTIMATE, 0.0, trajectory="saccade")
        assert tr.accepted and tr.after.mode is target, (mode, event)


def test_fly_needs_a_loaded_trajectory_and_a_name() -> None:
    st = _state(M.ARMED)
    tr = transition(st, E.FLY, GOOD, 0.0, trajectory="circle")
    assert not tr.accepted and "circle" in tr.reason and "ARMED" in tr.reason
    assert "flip, saccade" in tr.reason
    tr = transition(st, E.FLY, GOOD, 0.0, trajectory=None)
    assert not tr.accepted and "name" in tr.reason and "ARMED" in tr.reason
    tr = transition(st, E.FLY, GOOD, 0.0, trajectory="flip")
    assert tr.accepted and tr.after.trajectory == "flip"
    assert str(tr.after) == "TRACKING(flip)" and tr.changed


def test_refusal_reasons_name_the_mode_and_explain() -> None:
    tr = transition(_state(M.TRACKING), E.DISARM, GOOD, 0.0)
    assert "TRACKING(saccade)" in tr.reason and "land first" in tr.reason
    tr = transition(_state(M.RECOVERY), E.LAND, GOOD, 0.0)
    assert "RECOVERY" in tr.reason and "recovery in progress" in tr.reason
    tr = transition(_state(M.KILLED), E.ARM, GOOD, 0.0)
    assert "KILLED" in tr.reason and "reset" in tr.reason
    tr = transition(_state(M.TAKEOFF), E.FLY, GOOD, 0.0, trajectory="saccade")
    assert "TAKEOFF" in tr.reason and "on the ground" in tr.reason and "HOVER" in tr.reason


def test_machine_flies_a_whole_mission_and_keeps_state_on_refusal() -> None:
    mm = ModeMachine(now=0.0)
    steps = [(E.ARM, M.ARMED), (E.TAKEOFF, M.TAKEOFF), (E.TAKEOFF_DONE, M.HOVER),
             (E.LAND, M.LANDING), (E.LANDED, M.LANDED),
             (E.FLY, M.TRACKING), (E.TUBE_EXIT, M.RECOVERY), (E.RECOVERED, M.LANDING),
             (E.LANDED, M.LANDED), (E.DISARM, M.IDLE)]
    for k, (ev, target) in enumerate(steps):
        tr = mm.handle(ev, GOOD, now=float(k), trajectory="saccade")
        assert tr.accepted and mm.mode is target
    tr = mm.handle(E.LAND, GOOD, now=11.0)
    assert not tr.accepted and mm.mode is M.IDLE and mm.state.since == 9.0
    assert mm.handle(E.KILL, GOOD, 12.0).accepted and mm.mode is M.KILLED
    assert mm.handle(E.RESET, GOOD, 13.0).accepted and mm.mode is M.IDLE


def test_flying_set() -> None:
    assert frozenset(AIR) == FLYING
