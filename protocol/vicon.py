"""Vicon Tracker UDP Object Stream.

Little-endian. Header: uint32 frame number, uint8 item count. Each item: uint8 item id,
uint16 data size, then `size` bytes. Item id 0 is an object: char[24] name (NUL-padded),
3 doubles translation in mm, 3 doubles rotation in rad (Euler XYZ, see
`robot_model.attitude.euler_xyz_to_quat`), 72 bytes. Unknown item ids are skipped by their
size. Tracker pads datagrams to a fixed block (1024 bytes by default) with zeros; trailing
zeros after the last item are accepted. No timestamp: the receiver stamps on arrival.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from protocol.errors import DecodeError

HEADER = struct.Struct("<IB")
ITEM_HEADER = struct.Struct("<BH")
OBJECT = struct.Struct("<24s6d")
OBJECT_ITEM_ID = 0
OBJECT_SIZE = OBJECT.size  # 72
MAX_DATAGRAM = 65507
DEFAULT_BLOCK = 1024
# Plausibility of raw values: a lab arena is a few metres; Euler angles are within +-2 pi.
MAX_TRANSLATION_MM = 1.0e6
MAX_ROTATION_RAD = 4.0 * math.pi


@dataclass(frozen=True)
class ViconObject:
    """One tracked rigid body: name, translation (mm), Euler XYZ rotation (rad)."""

    name: str
    translation_mm: tuple[float, float, float]
    rotation_rad: tuple[float, float, float]


@dataclass(frozen=True)
class ViconPacket:
    """One datagram: frame number and its objects (unknown items already skipped)."""

    frame: int
    objects: tuple[ViconObject, ...]

    def find(self, name: str) -> ViconObject | None:
        for obj in self.objects:
            if obj.name == name:
                return obj
        return None


def encode_vicon(packet: ViconPacket, pad_to: int | None = DEFAULT_BLOCK) -> bytes:
    """Encode a packet; zero-pad to `pad_to` bytes when given (and when it fits)."""
    if not 0 <= packet.frame <= 0xFFFFFFFF:
        raise ValueError(f"frame number out of range: {packet.frame}")
    if len(packet.objects) > 255:
        raise ValueError("at most 255 items per packet")
    parts = [HEADER.pack(packet.frame, len(packet.objects))]
    for obj in packet.objects:
        name = obj.name.encode("ascii")
        if len(name) > 24:
            raise ValueError(f"object name longer than 24 bytes: {obj.name!r}")
        parts.append(ITEM_HEADER.pack(OBJECT_ITEM_ID, OBJECT_SIZE))
        parts.append(OBJECT.pack(name, *obj.translation_mm, *obj.rotation_rad))
    data = b"".join(parts)
    if pad_to is not None and len(data) < pad_to:
        data += bytes(pad_to - len(data))
    return data


def decode_vicon(data: bytes) -> ViconPacket:
    """Decode one datagram; raise DecodeError on anything malformed."""
    n = len(data)
    if n < HEADER.size:
        raise DecodeError("short", f"{n} bytes, header needs {HEADER.size}")
    if n > MAX_DATAGRAM:
        raise DecodeError("oversized", f"{n} bytes")
    frame, count = HEADER.unpack_from(data, 0)
    off = HEADER.size
    objects = []
    for i in range(count):
        if off + ITEM_HEADER.size > n:
            raise DecodeError("truncated", f"item {i} header at byte {off} of {n}")
        item_id, size = ITEM_HEADER.unpack_from(data, off)
        off += ITEM_HEADER.size
        if off + size > n:
            raise DecodeError("truncated", f"item {i} of {size} bytes at byte {off} of {n}")
        if item_id == OBJECT_ITEM_ID:
            if size != OBJECT_SIZE:
                raise DecodeError("bad_item_size", f"object item {i} has size {size}, not 72")
            raw_name, tx, ty, tz, rx, ry, rz = OBJECT.unpack_from(data, off)
            name_bytes = raw_name.split(b"\0", 1)[0]
            try:
                name = name_bytes.decode("ascii")
            except UnicodeDecodeError as exc:
                raise DecodeError("bad_name", f"item {i} name is not ASCII") from exc
            vals = (tx, ty, tz, rx, ry, rz)
            if not all(math.isfinite(v) for v in vals):
                raise DecodeError("non_finite", f"object {name!r}")
            if max(abs(tx), abs(ty), abs(tz)) > MAX_TRANSLATION_MM:
                raise DecodeError("out_of_range", f"object {name!r} translation {vals[:3]}")
            if max(abs(rx), abs(ry), abs(rz)) > MAX_ROTATION_RAD:
                raise DecodeError("out_of_range", f"object {name!r} rotation {vals[3:]}")
            objects.append(ViconObject(name, (tx, ty, tz), (rx, ry, rz)))
        off += size
    if data[off:].strip(b"\0"):
        raise DecodeError("trailing_garbage", f"{n - off} bytes after the last item not zero")
    return ViconPacket(frame, tuple(objects))
