"""The core's DAC-restart watchdog in lockstep: a lone DAC sync far behind (a forged or stray
datagram from an accepted sender) does not abort a flight; only a restart the phase lock
confirmed does (flight_server.core.watchdogs, flight_server.sync.phaselock). The confirmed
restart's hand-over is tests/hil/test_faults_lockstep.py's emulator-restart flights. The
DAC's own counters (its watchdog tripped, too few cycles applied on a lossy link) abort to the
fallback, and a link that loses a third of the commands does not."""

from __future__ import annotations

from typing import Any

from flight_server.core import build_core
from hil.evaluate import FLY_AT, fly
from hil.lockstep import DEFAULT_CONFIG
from hil.run import load_library_reference
from protocol import DacSync, encode_dac_sync

T_STRAY = FLY_AT + 2.0
"""s of virtual time at which the stray sync arrives (2 s into the saccade)."""


def _flight_with_syncs(cycles_back: list[int]) -> tuple[Any, Any]:
    """A baseline saccade with extra syncs, `cycles_back[i]` cycles behind the newest count,
    delivered on consecutive ticks from T_STRAY on. Returns (flight, core)."""
    core = build_core(DEFAULT_CONFIG)
    tick = core.tick
    sent: list[int] = []

    def tick_with_stray(now: float) -> Any:
        if now >= T_STRAY and len(sent) < len(cycles_back):
            k = core.phase._last_cycle - cycles_back[len(sent)]
            core.on_dac_sync(encode_dac_sync(DacSync(cycle=max(k, 0), dac_time=0.0)), now)
            sent.append(k)
        return tick(now)

    core.tick = tick_with_stray  # type: ignore[method-assign]
    f = fly(load_library_reference("saccade"), core=core, flown_by="baseline", seed=3)
    assert len(sent) == len(cycles_back)
    return f, core


def _modes(core: Any) -> list[str]:
    return [e["to"] for e in core.events if e.get("to")]


def test_a_lone_sync_far_behind_does_not_abort_the_flight() -> None:
    f, core = _flight_with_syncs([5000])
    assert core.counters["dac_restarts"] == 0
    assert core.phase.restart_unconfirmed >= 1
    assert "RECOVERY" not in _modes(core), _modes(core)
    assert f.metrics["success"]


# ------------------------------------------------------------------ the DAC's own counters
def _hover_with_lossy_link(drop: float, t0: float, t1: float, seed: int = 0) -> Any:
    """A baseline take-off and hover; commands from t0 to t1 (s) reach the DAC with
    probability 1 - drop (a seeded draw per command). Returns the lockstep result."""
    import numpy as np

    from hil import Step, make_pair, run_lockstep

    core, plant = make_pair(seed=seed)
    rng = np.random.default_rng(seed)
    accept = plant.dac.on_command
    clock = {"now": 0.0}

    def lossy(cmd: Any, t: float) -> bool:
        if t0 <= clock["now"] < t1 and rng.random() < drop:
            return False
        return accept(cmd, t)

    plant.dac.on_command = lossy  # type: ignore[method-assign]

    def on_tick(now: float, core: Any, plant: Any) -> None:
        clock["now"] = now

    return run_lockstep(core, plant, [Step(0.3, "arm"), Step(0.6, "takeoff")], 9.0,
                        on_tick=on_tick)


def test_a_dac_link_that_loses_most_commands_aborts_to_the_fallback() -> None:
    res = _hover_with_lossy_link(0.95, 4.0, 4.5)
    core = res.core
    assert core.counters["dac_link"] == 1
    aborts = [e for e in core.events if e.get("to", "").startswith("RECOVERY")]
    assert aborts and "DAC applied" in aborts[0].get("why", ""), core.events
    assert 4.0 < aborts[0]["t"] < 4.3
    assert res.plant.crash is None and str(core.modes.state).startswith("LANDED")


def test_a_dac_watchdog_trip_aborts_to_the_fallback() -> None:
    res = _hover_with_lossy_link(1.0, 4.0, 4.08)   # 80 ms without a command: > 50 ms
    core = res.core
    assert core.counters["dac_watchdog"] >= 1
    aborts = [e for e in core.events if e.get("to", "").startswith("RECOVERY")]
    assert aborts and "DAC watchdog tripped" in aborts[0]["why"], core.events
    trip = res.plant.dac.trips[0]
    assert 0.0 <= aborts[0]["t"] - trip.t < 0.01   # seen at the next sync, not later
    assert res.plant.crash is None and str(core.modes.state).startswith("LANDED")


def test_a_sound_link_raises_no_dac_event() -> None:
    res = _hover_with_lossy_link(0.3, 4.0, 6.0)   # a third lost: each cycle gets 3 tries
    core = res.core
    assert core.counters["dac_link"] == 0 and core.counters["dac_watchdog"] == 0
    assert not [e for e in core.events if e.get("to", "").startswith("RECOVERY")]


# ------------------------------------------------------------------ the operator's heartbeat
def _hover_with_heartbeats(timeout: float | None, beats: list[float], polls: list[float],
                           duration: float = 8.0) -> Any:
    """A baseline take-off at 0.6 s and hover with [watchdogs] operator_timeout_ms =
    1000 x timeout (None: the shipped config, off); `heartbeat` requests at `beats` (s) and
    `status` requests at `polls`. Returns the lockstep result."""
    import dataclasses

    from hil import Step, make_pair, run_lockstep

    core, plant = make_pair(seed=2)
    if timeout is not None:
        core.cfg = dataclasses.replace(core.cfg, operator_timeout=timeout)
    steps = [Step(0.3, "arm"), Step(0.6, "takeoff")]
    steps += [Step(t, "heartbeat") for t in beats] + [Step(t, "status") for t in polls]
    return run_lockstep(core, plant, steps, duration)


def _lands(core: Any) -> list[dict[str, Any]]:
    return [e for e in core.events if e.get("to", "").startswith("LANDING")]


def test_no_heartbeat_for_the_timeout_lands_the_robot() -> None:
    beats = [0.6 + 0.2 * i for i in range(1, 13)]             # the last at 3.0 s
    res = _hover_with_heartbeats(0.5, beats, [])
    core = res.core
    lands = _lands(core)
    assert len(lands) == 1 and "no operator heartbeat" in lands[0]["why"], core.events
    last = max(t for t, cmd, _ok, _r in res.replies if cmd == "heartbeat")
    assert abs(last - 3.0) < 1.5e-3
    assert last + 0.5 - 1e-9 <= lands[0]["t"] <= last + 0.5 + 1.5e-3   # the next tick
    assert core.counters["operator_lost"] == 1
    assert str(core.modes.state).startswith("LANDED") and res.plant.crash is None
    assert all(ok for _t, cmd, ok, _r in res.replies if cmd == "heartbeat")


def test_status_polls_are_not_a_heartbeat() -> None:
    res = _hover_with_heartbeats(0.5, [], [0.65 + 0.1 * i for i in range(40)])
    lands = _lands(res.core)
    assert len(lands) == 1 and 1.1 - 1e-9 <= lands[0]["t"] <= 1.1 + 1.5e-3  # takeoff + 0.5


def test_steady_heartbeats_keep_it_flying_and_the_watchdog_is_off_by_default() -> None:
    fed = _hover_with_heartbeats(0.5, [0.6 + 0.2 * i for i in range(1, 40)], [])
    off = _hover_with_heartbeats(None, [], [])
    for res in (fed, off):
        assert not _lands(res.core) and res.core.counters["operator_lost"] == 0
        assert str(res.core.modes.state).startswith("HOVER")
    assert off.core.cfg.operator_timeout == 0.0
    assert off.core.status(8.0)["operator"] == {"timeout_s": 0.0, "age_s": 8.0 - 0.6}


def test_operator_timeout_config() -> None:
    import pytest

    from flight_server.core.config import core_config_from
    from protocol import ConfigError, Section

    def wd(ms: float) -> float:
        return core_config_from(Section({"watchdogs": {"operator_timeout_ms": ms}},
                                        "server.toml"), 1000).operator_timeout
    assert wd(0.0) == 0.0 and wd(750.0) == 0.75
    with pytest.raises(ConfigError, match=r"operator_timeout_ms: 0 \(off\) or at least 100 ms"):
        wd(50.0)
