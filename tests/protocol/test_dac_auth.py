"""The DAC link's authentication (protocol.dac_auth): seal, unseal and the two guards."""

from __future__ import annotations

import pytest

from protocol import (
    CommandGuard,
    DacCommand,
    DacSync,
    DecodeError,
    SyncGuard,
    decode_dac_command,
    encode_dac_command,
    encode_dac_sync,
    seal,
    unseal,
)
from protocol.dac_auth import OVERHEAD, tag

KEY = b"dac-link-test-key-0123456789"


def test_seal_and_unseal_round_trip() -> None:
    msg = encode_dac_command(DacCommand(7, 1234, (1400.0, 1410.0, 1390.0, 1400.0), 1, 5.25))
    sealed = seal(KEY, msg, 0xDEADBEEF12345678)
    assert len(sealed) == len(msg) + OVERHEAD and sealed.startswith(msg)
    assert sealed.endswith(tag(KEY, msg, 0xDEADBEEF12345678))
    inner, session = unseal(KEY, sealed)
    assert inner == msg and session == 0xDEADBEEF12345678
    assert decode_dac_command(inner).cycle == 1234


@pytest.mark.parametrize("change", ["key", "message", "session", "tag", "plain", "short"])
def test_anything_changed_is_unauthenticated(change: str) -> None:
    msg = encode_dac_sync(DacSync(cycle=99, dac_time=0.3))
    sealed = seal(KEY, msg, 42)
    if change == "key":
        data = seal(b"another-key-0123456789abcd", msg, 42)
    elif change == "message":
        data = encode_dac_sync(DacSync(cycle=98, dac_time=0.3)) + sealed[len(msg):]
    elif change == "session":
        data = msg + (43).to_bytes(8, "big") + sealed[-16:]
    elif change == "tag":
        data = sealed[:-1] + bytes([sealed[-1] ^ 1])
    elif change == "plain":
        data = msg
    else:
        data = sealed[-OVERHEAD:]
    with pytest.raises(DecodeError) as err:
        unseal(KEY, data)
    assert err.value.reason == "unauthenticated"


def test_sync_guard_takes_each_cycle_once_and_a_new_session_as_a_restart() -> None:
    g = SyncGuard()
    assert g.session is None
    assert g.check(1, 10) is None and g.check(1, 11) is None and g.session == 1
    assert "replayed" in (g.check(1, 11) or "") and "replayed" in (g.check(1, 3) or "")
    assert g.check(2, 0) is None and g.session == 2 and g.restarts == 1   # the DAC restarted
    assert g.check(2, 1) is None
    assert "ended" in (g.check(1, 12) or "")            # the old session's syncs are replays
    assert g.session == 2 and g.newest == 1


def test_command_guard_takes_its_session_and_later_commands_only() -> None:
    g = CommandGuard(session=5)
    assert g.check(5, 1.000) is None and g.check(5, 1.001) is None
    assert "replayed" in (g.check(5, 1.001) or "") and "replayed" in (g.check(5, 0.5) or "")
    assert "another DAC session" in (g.check(6, 2.0) or "")
    assert g.check(5, 2.0) is None
