"""Vicon Tracker UDP Object Stream codec: round trips and malformed datagrams."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import (
    DEFAULT_BLOCK,
    HEADER,
    ITEM_HEADER,
    MAX_DATAGRAM,
    MAX_ROTATION_RAD,
    MAX_TRANSLATION_MM,
    OBJECT,
    DecodeError,
    ViconObject,
    ViconPacket,
    decode_vicon,
    encode_vicon,
)
from robot_model import euler_xyz_to_quat, quat_to_euler_xyz, quat_to_rotmat

ROBOT = ViconObject("robot", (12.5, -300.25, 1000.0), (0.1, -0.2, 3.0))
WAND = ViconObject("wand", (-1.0, 2.0, 3.0), (0.0, 0.0, -1.5))

names = st.text(alphabet=st.characters(min_codepoint=1, max_codepoint=127), max_size=24)
mm = st.floats(-MAX_TRANSLATION_MM, MAX_TRANSLATION_MM, allow_nan=False)
rad = st.floats(-MAX_ROTATION_RAD, MAX_ROTATION_RAD, allow_nan=False)
objects = st.builds(ViconObject, names, st.tuples(mm, mm, mm), st.tuples(rad, rad, rad))
packets = st.builds(ViconPacket, st.integers(0, 2**32 - 1),
                    st.lists(objects, max_size=12).map(tuple))


def _item(item_id: int, payload: bytes) -> bytes:
    return ITEM_HEADER.pack(item_id, len(payload)) + payload


def _obj_bytes(obj: ViconObject) -> bytes:
    return OBJECT.pack(obj.name.encode(), *obj.translation_mm, *obj.rotation_rad)


def _raw(frame: int, items: list[bytes], pad_to: int = 0) -> bytes:
    data = HEADER.pack(frame, len(items)) + b"".join(items)
    return data + bytes(max(0, pad_to - len(data)))


@settings(max_examples=300, deadline=None, derandomize=True)
@given(packets, st.sampled_from([None, 0, DEFAULT_BLOCK, 2048]))
def test_round_trip(packet: ViconPacket, pad_to: int | None) -> None:
    data = encode_vicon(packet, pad_to=pad_to)
    if pad_to:
        assert len(data) == max(pad_to, 5 + 75 * len(packet.objects))
    assert decode_vicon(data) == packet


def test_sizes_and_layout() -> None:
    one = encode_vicon(ViconPacket(7, (ROBOT,)), pad_to=None)
    assert len(one) == 80  # 5-byte header + 3-byte item header + 72
    two = encode_vicon(ViconPacket(7, (ROBOT, WAND)), pad_to=None)
    assert len(two) == 155
    assert struct.unpack_from("<IBBH", one) == (7, 1, 0, 72)
    assert one[8:13] == b"robot" and one[13:32] == bytes(19)
    assert struct.unpack_from("<6d", one, 32) == (*ROBOT.translation_mm, *ROBOT.rotation_rad)
    assert len(encode_vicon(ViconPacket(7, (ROBOT,)))) == DEFAULT_BLOCK


def test_second_object_and_find() -> None:
    pkt = decode_vicon(encode_vicon(ViconPacket(42, (WAND, ROBOT))))
    assert pkt.frame == 42 and len(pkt.objects) == 2
    assert pkt.find("robot") == ROBOT
    assert pkt.find("wand") == WAND
    assert pkt.find("nothing") is None


def test_unknown_items_are_skipped_by_size() -> None:
    data = _raw(9, [_item(5, b"\x01" * 17), _item(0, _obj_bytes(ROBOT)), _item(200, b""),
                    _item(3, b"\xff" * 300), _item(0, _obj_bytes(WAND))], pad_to=1024)
    pkt = decode_vicon(data)
    assert pkt.objects == (ROBOT, WAND)


def test_trailing_zero_padding_accepted_garbage_rejected() -> None:
    base = _raw(1, [_item(0, _obj_bytes(ROBOT))])
    assert decode_vicon(base + bytes(944)).objects == (ROBOT,)
    assert decode_vicon(base + bytes(MAX_DATAGRAM - len(base))).objects == (ROBOT,)
    for garbage in (b"\x01", bytes(100) + b"\x07" + bytes(10), b"junk"):
        with pytest.raises(DecodeError) as exc:
            decode_vicon(base + garbage)
        assert exc.value.reason == "trailing_garbage"
    # an item the count does not announce is garbage too
    with pytest.raises(DecodeError, match="trailing_garbage"):
        decode_vicon(_raw(1, [_item(0, _obj_bytes(ROBOT))]) + _item(0, _obj_bytes(WAND)))


@pytest.mark.parametrize("n", [0, 1, 4])
def test_short(n: int) -> None:
    with pytest.raises(DecodeError) as exc:
        decode_vicon(bytes(n))
    assert exc.value.reason == "short"


def test_oversized() -> None:
    with pytest.raises(DecodeError) as exc:
        decode_vicon(bytes(MAX_DATAGRAM + 1))
    assert exc.value.reason == "oversized"


def test_empty_packet_is_valid() -> None:
    assert decode_vicon(bytes(5)) == ViconPacket(0, ())
    assert decode_vicon(bytes(1024)) == ViconPacket(0, ())


@pytest.mark.parametrize("cut", [1, 3, 8, 40, 75])
def test_truncated_items(cut: int) -> None:
    data = encode_vicon(ViconPacket(3, (ROBOT, WAND)), pad_to=None)
    with pytest.raises(DecodeError) as exc:
        decode_vicon(data[:-cut])
    assert exc.value.reason == "truncated"


def test_count_larger_than_items() -> None:
    data = bytearray(encode_vicon(ViconPacket(3, (ROBOT,)), pad_to=1024))
    data[4] = 2  # announces a second item; the zero padding reads as id 0 size 0
    with pytest.raises(DecodeError) as exc:
        decode_vicon(bytes(data))
    assert exc.value.reason == "bad_item_size"
    data = bytearray(encode_vicon(ViconPacket(3, (ROBOT,)), pad_to=None))
    data[4] = 2
    with pytest.raises(DecodeError, match="truncated"):
        decode_vicon(bytes(data))


@pytest.mark.parametrize("size", [0, 71, 73, 144])
def test_object_item_with_wrong_size(size: int) -> None:
    data = _raw(1, [_item(0, (_obj_bytes(ROBOT) * 2)[:size])], pad_to=1024)
    with pytest.raises(DecodeError) as exc:
        decode_vicon(data)
    assert exc.value.reason == "bad_item_size"


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("index", range(6))
def test_non_finite_values(bad: float, index: int) -> None:
    vals = [*ROBOT.translation_mm, *ROBOT.rotation_rad]
    vals[index] = bad
    data = _raw(1, [_item(0, OBJECT.pack(b"robot", *vals))], pad_to=1024)
    with pytest.raises(DecodeError) as exc:
        decode_vicon(data)
    assert exc.value.reason == "non_finite"


@pytest.mark.parametrize(("index", "value"), [(0, 1.0e6 + 1), (2, -2e6), (3, 4 * math.pi + 1e-6),
                                              (5, -13.0)])
def test_out_of_range_values(index: int, value: float) -> None:
    vals = [*ROBOT.translation_mm, *ROBOT.rotation_rad]
    vals[index] = value
    with pytest.raises(DecodeError) as exc:
        decode_vicon(_raw(1, [_item(0, OBJECT.pack(b"robot", *vals))]))
    assert exc.value.reason == "out_of_range"


def test_non_ascii_name() -> None:
    with pytest.raises(DecodeError) as exc:
        decode_vicon(_raw(1, [_item(0, OBJECT.pack(b"rob\xc3\xb6t", 0, 0, 0, 0, 0, 0))]))
    assert exc.value.reason == "bad_name"


def test_name_is_cut_at_the_first_nul() -> None:
    pkt = decode_vicon(_raw(1, [_item(0, OBJECT.pack(b"robot\0junk", 0, 0, 0, 0, 0, 0))]))
    assert pkt.objects[0].name == "robot"


def test_big_endian_packet_is_rejected() -> None:
    """A sender that forgets '<' writes the size 72 as 0x0048: read little-endian it is 18432."""
    obj = struct.pack(">24s6d", b"robot", *ROBOT.translation_mm, *ROBOT.rotation_rad)
    be = struct.pack(">IB", 7, 1) + struct.pack(">BH", 0, 72) + obj
    for pad in (len(be), 1024, MAX_DATAGRAM):
        with pytest.raises(DecodeError) as exc:
            decode_vicon(be + bytes(pad - len(be)))
        assert exc.value.reason in ("truncated", "bad_item_size")


def test_encoder_refuses_what_it_cannot_send() -> None:
    with pytest.raises(ValueError, match="24 bytes"):
        encode_vicon(ViconPacket(1, (ViconObject("x" * 25, (0, 0, 0), (0, 0, 0)),)))
    with pytest.raises(ValueError, match="frame"):
        encode_vicon(ViconPacket(2**32, ()))
    with pytest.raises(ValueError, match="255"):
        encode_vicon(ViconPacket(1, (ROBOT,) * 256))


def test_attitude_through_the_stream(rng: np.random.Generator) -> None:
    """Quaternion -> Euler XYZ on the wire -> quaternion reproduces the rotation."""
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    for qi in q:
        ang = quat_to_euler_xyz(qi)
        obj = ViconObject("robot", (0.0, 0.0, 0.0), (float(ang[0]), float(ang[1]), float(ang[2])))
        back = decode_vicon(encode_vicon(ViconPacket(1, (obj,)))).objects[0]
        q2 = euler_xyz_to_quat(np.array(back.rotation_rad))
        np.testing.assert_allclose(quat_to_rotmat(q2), quat_to_rotmat(qi), atol=1e-12)


@settings(max_examples=500, deadline=None, derandomize=True)
@given(st.binary(max_size=2048))
def test_random_bytes_only_decode_error(blob: bytes) -> None:
    try:
        pkt = decode_vicon(blob)
    except DecodeError:
        return
    assert isinstance(pkt, ViconPacket)
    for obj in pkt.objects:
        assert all(math.isfinite(v) for v in obj.translation_mm + obj.rotation_rad)
