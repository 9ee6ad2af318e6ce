"""An authenticated DAC link in lockstep ([dac_link]; protocol.dac_auth): the server and the
emulator's DAC seal and check every datagram. Forged syncs (no tag, another key) and a
replayed run of the DAC's own earlier syncs change nothing while the robot hovers, where the
same replay on a plain link aborts the flight; replayed commands never reach the amplitudes;
a DAC restart (a new session) is still seen as one."""

from __future__ import annotations

import dataclasses
from typing import Any

from flight_server.core import build_core
from hil import Step, make_pair, run_lockstep
from hil.lockstep import DEFAULT_CONFIG
from plant_emulator.core import SyncDelivery
from protocol import DacSync, encode_dac_sync, seal

KEY = b"dac-link-lockstep-key-0123456789"
T_FORGE = (4.0, 5.0)
"""s of virtual time during which the attacker sends (the robot hovers from ~2.5 s)."""


def _hover(key: bytes | None, attack: str | None, seed: int = 4) -> Any:
    """A baseline take-off and hover for 8 s on a link with `key` (None: plain). attack:
    "forged" (plain and wrong-key syncs 8000 cycles back, one per tick), "replay" (the
    link's own syncs of 1.0-1.2 s sent again, in order, one per tick), "commands" (the
    commands of 2.0-2.1 s sent again), during T_FORGE."""
    core = build_core(DEFAULT_CONFIG)
    core.cfg = dataclasses.replace(core.cfg, dac_key=key)
    core, plant = make_pair(seed=seed, core=core)
    captured: list[bytes] = []
    commands: list[bytes] = []
    receive = plant.receive_command

    def tap(data: bytes, now: float) -> None:
        if 2.0 <= now < 2.1:
            commands.append(data)
        receive(data, now)

    plant.receive_command = tap  # type: ignore[method-assign]

    def deliver(d: Any) -> bool:
        if isinstance(d, SyncDelivery) and 1.0 <= d.deliver_at < 1.2:
            captured.append(d.data)
        return True

    sent, replayed = [0], [0]

    def on_tick(now: float, core: Any, plant: Any) -> None:
        if attack is None or not T_FORGE[0] <= now < T_FORGE[1]:
            return
        i = sent[0]
        sent[0] += 1
        if attack == "forged":
            k = max(core.phase._last_cycle - 8000, 0)
            msg = encode_dac_sync(DacSync(cycle=k, dac_time=0.0))
            core.on_dac_sync(msg if i % 2 else seal(b"not-the-rig-key-0123456789", msg, 7),
                             now)
        elif attack == "replay" and i < len(captured):
            core.on_dac_sync(captured[i], now)
        elif attack == "commands" and i < len(commands):
            plant.receive_command(commands[i], now)
            replayed[0] += 1

    res = run_lockstep(core, plant, [Step(0.3, "arm"), Step(0.6, "takeoff")], 8.0,
                       on_tick=on_tick, deliver=deliver)
    res.sent = sent[0]  # type: ignore[attr-defined]
    res.captured = len(captured)  # type: ignore[attr-defined]
    res.replayed = replayed[0]  # type: ignore[attr-defined]
    return res


def _modes(core: Any) -> list[str]:
    return [e["to"] for e in core.events if e.get("to")]


def test_an_authenticated_link_flies_like_a_plain_one() -> None:
    res = _hover(KEY, None)
    core = res.core
    assert str(core.modes.state) == "HOVER" and "RECOVERY" not in _modes(core)
    assert core.counters["dac_auth_rejected"] == 0 and core.counters["dac_replayed"] == 0
    assert core.sync_guard.session == res.plant.dac_session
    assert res.plant.bad_commands == {}
    c = core.phase.dac_counters()
    assert c["applied"] > 2000 and c["missed"] < 0.01 * c["applied"], c


def test_forged_syncs_are_dropped_before_the_phase_lock() -> None:
    res = _hover(KEY, "forged")
    core = res.core
    assert res.sent == 1000
    assert core.counters["dac_auth_rejected"] == 1000
    assert core.phase.restarts == 0 and core.phase.restart_unconfirmed == 0
    assert str(core.modes.state) == "HOVER" and "RECOVERY" not in _modes(core)


def test_a_replayed_run_of_syncs_is_refused_where_a_plain_link_aborts() -> None:
    sealed = _hover(KEY, "replay")
    core = sealed.core
    assert sealed.captured >= 60     # 0.2 s of syncs at 330 Hz
    assert core.counters["dac_replayed"] == sealed.captured
    assert core.phase.restarts == 0
    assert str(core.modes.state) == "HOVER" and "RECOVERY" not in _modes(core)
    plain = _hover(None, "replay")   # the same attack on a plain link: read as a DAC restart
    assert plain.core.phase.restarts >= 1 and "RECOVERY" in _modes(plain.core)


def test_replayed_commands_never_reach_the_amplitudes() -> None:
    res = _hover(KEY, "commands")
    assert res.plant.bad_commands == {"replayed": res.replayed} and res.replayed >= 90
    assert str(res.core.modes.state) == "HOVER" and "RECOVERY" not in _modes(res.core)


def test_a_dac_restart_is_a_new_session_and_still_lands_the_robot() -> None:
    core = build_core(DEFAULT_CONFIG)
    core.cfg = dataclasses.replace(core.cfg, dac_key=KEY)
    core, plant = make_pair(seed=5, core=core)
    first = plant.dac_session
    done = [False]

    def on_tick(now: float, core: Any, plant: Any) -> None:
        if now >= 4.0 and not done[0]:
            done[0] = True
            plant.restart(now)

    res = run_lockstep(core, plant, [Step(0.3, "arm"), Step(0.6, "takeoff")], 9.0,
                       on_tick=on_tick)
    assert plant.dac_session != first and res.core.sync_guard.session == plant.dac_session
    assert res.core.sync_guard.restarts == 1 and res.core.counters["dac_restarts"] == 1
    assert "RECOVERY" in _modes(res.core) and str(res.core.modes.state) == "LANDED"
    assert res.plant.crash is None
