"""DAC command and DAC cycle-sync codecs (msgpack): round trips and malformed input."""

from __future__ import annotations

import math
from collections.abc import Callable

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import (
    FLAG_ENABLE,
    FLAG_KILL,
    FLAG_LAND,
    I63,
    MAX_AMPLITUDE_V,
    MAX_MESSAGE,
    U32,
    DacCommand,
    DacSync,
    DecodeError,
    decode_dac_command,
    decode_dac_sync,
    encode_dac_command,
    encode_dac_sync,
)
from protocol.dac import VERSION

amps = st.floats(0.0, MAX_AMPLITUDE_V)
commands = st.builds(
    DacCommand,
    seq=st.integers(0, U32),
    cycle=st.integers(0, I63),
    amplitudes=st.tuples(amps, amps, amps, amps),
    flags=st.sampled_from([0, FLAG_ENABLE, FLAG_KILL, FLAG_LAND, FLAG_ENABLE | FLAG_LAND, 7]),
    sent_at=st.floats(allow_nan=False, allow_infinity=False),
)
counters = st.integers(0, I63)
syncs = st.builds(DacSync, cycle=counters,
                  dac_time=st.floats(allow_nan=False, allow_infinity=False),
                  applied=counters, late=counters, missed=counters, watchdog=counters,
                  seq=st.integers(-1, U32))

CMD = ["C", VERSION, 5, 1000, [1500.0, 1400.0, 1450.5, 0.0], FLAG_ENABLE, 12.5]
SYNC = ["S", VERSION, 1000, 3.0303, 990, 3, 7, 0, 5]


def _pack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _with(base: list, index: int, value: object) -> bytes:
    obj = list(base)
    obj[index] = value
    return _pack(obj)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(commands)
def test_command_round_trip(cmd: DacCommand) -> None:
    data = encode_dac_command(cmd)
    assert len(data) <= MAX_MESSAGE
    assert decode_dac_command(data) == cmd


@settings(max_examples=300, deadline=None, derandomize=True)
@given(syncs)
def test_sync_round_trip(sync: DacSync) -> None:
    data = encode_dac_sync(sync)
    assert len(data) <= MAX_MESSAGE
    assert decode_dac_sync(data) == sync


def test_integer_amplitudes_and_times_are_accepted_as_floats() -> None:
    cmd = decode_dac_command(_with(CMD, 4, [1500, 0, 1, 2]))
    assert cmd.amplitudes == (1500.0, 0.0, 1.0, 2.0)
    assert all(isinstance(a, float) for a in cmd.amplitudes)
    assert decode_dac_sync(_with(SYNC, 3, 3)).dac_time == 3.0


def test_command_and_sync_are_not_interchangeable() -> None:
    with pytest.raises(DecodeError) as exc:
        decode_dac_command(_pack(SYNC))
    assert exc.value.reason == "wrong_type"
    with pytest.raises(DecodeError) as exc:
        decode_dac_sync(_pack(CMD))
    assert exc.value.reason == "wrong_type"


@pytest.mark.parametrize("decode", [decode_dac_command, decode_dac_sync])
def test_short_oversized_and_malformed(decode: Callable[[bytes], object]) -> None:
    cases = {
        b"": "short",
        bytes(MAX_MESSAGE + 1): "oversized",
        b"\xc1": "malformed",  # never-used msgpack byte
        b"\x93\x01": "malformed",  # truncated array
        _pack({"C": 1}): "malformed",
        _pack(5): "malformed",
        _pack(["C"]): "malformed",
        _pack(CMD) + b"\x00": "malformed",  # trailing bytes
        _pack(list(range(17))): "malformed",  # longer than any message
        _pack(["C" * 9, 1]): "malformed",  # string longer than any tag
        _pack([b"C", 1]): "malformed",  # binary where a tag should be
    }
    for data, reason in cases.items():
        with pytest.raises(DecodeError) as exc:
            decode(data)
        assert exc.value.reason == reason, (data, exc.value)


@pytest.mark.parametrize("version", [0, 2, -1, 1.0, True, "1", None])
def test_wrong_version(version: object) -> None:
    for base, decode in ((CMD, decode_dac_command), (SYNC, decode_dac_sync)):
        with pytest.raises(DecodeError) as exc:
            decode(_with(base, 1, version))
        assert exc.value.reason == "wrong_version"


def test_wrong_field_count() -> None:
    with pytest.raises(DecodeError, match="fields"):
        decode_dac_command(_pack([*CMD, 0]))
    with pytest.raises(DecodeError, match="fields"):
        decode_dac_sync(_pack(SYNC[:-1]))


@pytest.mark.parametrize(("index", "value", "reason"), [
    (2, -1, "out_of_range"), (2, U32 + 1, "out_of_range"), (2, 1.5, "bad_field"),
    (2, True, "bad_field"), (3, -1, "out_of_range"), (3, "x", "bad_field"),
    (4, [1.0, 2.0, 3.0], "bad_field"), (4, [1.0, 2.0, 3.0, 4.0, 5.0], "bad_field"),
    (4, 1500.0, "bad_field"), (4, [1.0, 2.0, 3.0, math.nan], "non_finite"),
    (4, [1.0, math.inf, 3.0, 4.0], "non_finite"), (4, [-0.1, 2.0, 3.0, 4.0], "out_of_range"),
    (4, [1.0, 2.0, 3.0, MAX_AMPLITUDE_V + 1], "out_of_range"),
    (4, [1.0, 2.0, "3", 4.0], "bad_field"), (4, [1.0, 2.0, False, 4.0], "bad_field"),
    (5, 8, "bad_field"), (5, -1, "out_of_range"), (5, 1.0, "bad_field"),
    (6, math.nan, "non_finite"), (6, -math.inf, "non_finite"), (6, None, "bad_field"),
])
def test_bad_command_fields(index: int, value: object, reason: str) -> None:
    with pytest.raises(DecodeError) as exc:
        decode_dac_command(_with(CMD, index, value))
    assert exc.value.reason == reason


@pytest.mark.parametrize(("index", "value", "reason"), [
    (2, -1, "out_of_range"), (2, 2**63, "out_of_range"), (3, math.nan, "non_finite"),
    (3, math.inf, "non_finite"), (3, "t", "bad_field"), (4, -1, "out_of_range"),
    (5, 0.5, "bad_field"), (6, None, "bad_field"), (7, -3, "out_of_range"),
    (8, -2, "out_of_range"), (8, U32 + 1, "out_of_range"), (8, False, "bad_field"),
])
def test_bad_sync_fields(index: int, value: object, reason: str) -> None:
    with pytest.raises(DecodeError) as exc:
        decode_dac_sync(_with(SYNC, index, value))
    assert exc.value.reason == reason


def test_ext_types_are_refused() -> None:
    ts = msgpack.Timestamp(1, 0)
    with pytest.raises(DecodeError):
        decode_dac_sync(_with(SYNC, 3, ts))
    with pytest.raises(DecodeError):
        decode_dac_command(_with(CMD, 6, msgpack.ExtType(5, b"x")))


@settings(max_examples=500, deadline=None, derandomize=True)
@given(st.binary(max_size=300))
def test_random_bytes_only_decode_error(blob: bytes) -> None:
    for decode in (decode_dac_command, decode_dac_sync):
        try:
            decode(blob)
        except DecodeError:
            pass


_msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**64), 2**64 - 1) | st.floats()
    | st.text(max_size=10) | st.binary(max_size=10),
    lambda children: st.lists(children, max_size=6), max_leaves=10)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.lists(_msgpack_values, max_size=10), st.sampled_from(["C", "S"]))
def test_random_arrays_only_decode_error(fields: list, tag: str) -> None:
    try:
        data = _pack([tag, VERSION, *fields])
    except (OverflowError, ValueError):
        return
    for decode in (decode_dac_command, decode_dac_sync):
        try:
            decode(data)
        except DecodeError:
            pass
