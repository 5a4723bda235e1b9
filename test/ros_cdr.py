"""Exact CDR bytes for messages that tests write into logs (``serialize_cdr``).

The recorder never needs this: it stores the bytes that arrive from the wire.
"""
from __future__ import annotations

from typing import Optional

__all__ = ["cdr_size", "serialize_cdr"]

# Sizes of IDL basic types in classic CDR (XCDR1, what ROS 2 Jazzy sends:
# encapsulation 0x0001 = CDR little endian); alignment = size.
_BASIC_SIZE = {
    "boolean": 1, "octet": 1, "char": 1, "int8": 1, "uint8": 1,
    "int16": 2, "uint16": 2, "short": 2, "unsigned short": 2,
    "int32": 4, "uint32": 4, "long": 4, "unsigned long": 4, "float": 4,
    "int64": 8, "uint64": 8, "long long": 8, "unsigned long long": 8, "double": 8,
}


class _SizeUnknown(Exception):
    """A type whose encoding we do not size (wstring, wchar, long double)."""


def _align(pos: int, n: int) -> int:
    return pos + (-pos % n)


def _value_end(t, value, pos: int) -> int:
    from rosidl_parser.definition import (
        AbstractSequence, AbstractString, AbstractWString, Array, BasicType, NamespacedType)

    if isinstance(t, BasicType):
        size = _BASIC_SIZE.get(t.typename)
        if size is None:
            raise _SizeUnknown(t.typename)
        return _align(pos, size) + size
    if isinstance(t, AbstractWString):
        raise _SizeUnknown("wstring")
    if isinstance(t, AbstractString):
        return _align(pos, 4) + 4 + len(value.encode("utf-8")) + 1  # length incl. NUL
    if isinstance(t, NamespacedType):
        return _struct_end(value, pos)
    if isinstance(t, (Array, AbstractSequence)):
        if isinstance(t, AbstractSequence):
            pos = _align(pos, 4) + 4  # element count
        n = len(value)
        vt = t.value_type
        if isinstance(vt, BasicType) and n:
            size = _BASIC_SIZE.get(vt.typename)
            if size is None:
                raise _SizeUnknown(vt.typename)
            return _align(pos, size) + n * size
        for item in value:
            pos = _value_end(vt, item, pos)
        return pos
    raise _SizeUnknown(type(t).__name__)


def _struct_end(msg, pos: int) -> int:
    types = type(msg).SLOT_TYPES
    if not types:
        return pos + 1  # empty structs carry one uint8 placeholder
    for t, name in zip(types, type(msg).get_fields_and_field_types()):
        pos = _value_end(t, getattr(msg, name), pos)
    return pos


def cdr_size(msg) -> Optional[int]:
    """Exact CDR length (4-byte encapsulation header included) of a message,
    or None for types this does not size (wstring, wchar, long double)."""
    try:
        return 4 + _struct_end(msg, 0)
    except _SizeUnknown:
        return None


def serialize_cdr(msg) -> bytes:
    """``rclpy.serialization.serialize_message`` cut to the exact CDR length.

    With rmw_fastrtps (Jazzy) ``serialize_message`` returns the *estimated*
    size, which for some types (e.g. sensor_msgs/JointState, std_msgs/Bool)
    leaves up to several junk bytes after the message; the same message
    received from the wire has none.  Decoders ignore them, but rosbags
    rejects more than 3 trailing bytes ("CDR message size mismatch").  The
    bytes kept are exactly serialize_message's; only the tail is dropped, so
    a log written from this matches what rosbag2 records off the wire.
    """
    from rclpy.serialization import serialize_message

    data = serialize_message(msg)
    n = cdr_size(msg)
    return data[:n] if n is not None and n <= len(data) else data
