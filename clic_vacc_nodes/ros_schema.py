"""ROS 2 type and QoS information for MCAP logs, the way rosbag2 (Jazzy) gets it.

* ``message_definition`` / ``message_schema``: the full ``ros2msg`` text that
  rosbag2's ``LocalMessageDefinitionSource`` builds from the installed
  ``<prefix>/share/<pkg>/msg/<Type>.msg`` files.
* ``type_hash``: the ``RIHS01_`` type hash from ``<Type>.json`` next to it
  (the same value rclpy reports as ``TopicEndpointInfo.topic_type_hash``).
* ``qos_to_dict`` / ``qos_from_dict``: rclpy ``QoSProfile`` <-> the dicts
  rosbag2 stores in ``offered_qos_profiles`` (metadata version 9).
* ``recording_qos`` / ``playback_qos``: rosbag2's rules for the QoS a recorder
  requests and a player offers.

Only ament_index_python and rclpy.qos/duration are imported (no node or
context is needed).
"""
from __future__ import annotations

import json
import os
import re
from functools import lru_cache
from typing import Iterable, Mapping, Optional, Sequence

from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

__all__ = [
    "SEPARATOR",
    "DefinitionNotFoundError",
    "message_definition",
    "message_schema",
    "type_hash",
    "normalize_type_name",
    "import_message_type",
    "cdr_size",
    "serialize_cdr",
    "qos_to_dict",
    "qos_from_dict",
    "recording_qos",
    "playback_qos",
    "DEFAULT_HISTORY_DEPTH",
]

SEPARATOR = "=" * 80

# rosbag2's list; note that it has no "wstring": a wstring field makes rosbag2
# look for a message named wstring, fail, and fall back to the IDL text.  We do
# the same so both produce identical schemas.
_PRIMITIVE_TYPES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8",
    "int16", "uint16", "int32", "uint32", "int64", "uint64", "string",
})
# Field types in a .msg: first word of a line, optional array suffix, then
# whitespace ("foo_msgs/Bar" in "foo_msgs/Bar[] bar").  The same pattern as
# rosbag2, applied to the raw file (comments start with '#', so never match).
_MSG_FIELD_TYPE_RE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_IDL_INCLUDE_RE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)')
_NAME = r"[a-zA-Z][a-zA-Z0-9_]*"
_TYPE_RE = re.compile(rf"^({_NAME})/(?:({_NAME})/)?({_NAME})$")
_MAX_DEPTH = 50


class DefinitionNotFoundError(LookupError):
    """No .msg (nor .idl) file for a type in any share directory."""


def _split(type_name: str) -> tuple[str, str, str]:
    m = _TYPE_RE.match(type_name)
    if not m:
        raise ValueError(f"not a ROS type name (pkg/Type or pkg/msg/Type): {type_name!r}")
    return m.group(1), m.group(2) or "msg", m.group(3)


def normalize_type_name(type_name: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type``."""
    pkg, ns, name = _split(type_name)
    return f"{pkg}/{ns}/{name}"


def _interface_path(type_name: str, ext: str) -> str:
    pkg, ns, name = _split(type_name)
    try:
        share = get_package_share_directory(pkg)
    except PackageNotFoundError:
        raise DefinitionNotFoundError(
            f"package {pkg!r} of {type_name} not in the ament index "
            f"(AMENT_PREFIX_PATH={os.environ.get('AMENT_PREFIX_PATH', '')!r})") from None
    return os.path.join(share, ns, name + ext)


@lru_cache(maxsize=None)
def _read_interface(type_name: str, ext: str) -> str:
    path = _interface_path(type_name, ext)
    try:
        # newline="": keep the file byte for byte, as rosbag2 does.
        with open(path, encoding="utf-8", newline="") as fh:
            return fh.read()
    except FileNotFoundError:
        raise DefinitionNotFoundError(f"no {ext} file for {type_name}: {path}") from None


def _msg_dependencies(text: str, package: str) -> list[str]:
    deps = set()
    for m in _MSG_FIELD_TYPE_RE.finditer(text):
        t = m.group(1)
        if t in _PRIMITIVE_TYPES:
            continue
        if "/" not in t:
            # A bare name is a type of the same package (ROS 2 rule).  The one
            # exception kept from ROS 1 is Header -> std_msgs/Header, used only
            # when the package has no Header of its own (rosbag2 would look
            # for <pkg>/Header, fail and fall back to IDL).
            if t == "Header" and not os.path.isfile(_safe_path(f"{package}/Header", ".msg")):
                t = "std_msgs/Header"
            else:
                t = f"{package}/{t}"
        deps.add(t)
    return sorted(deps)  # std::set<std::string> order in rosbag2


def _safe_path(type_name: str, ext: str) -> str:
    try:
        return _interface_path(type_name, ext)
    except DefinitionNotFoundError:
        return ""


def _full_text(root: str, fmt: str) -> str:
    ext = ".msg" if fmt == "MSG" else ".idl"
    seen: set[str] = set()

    def append(type_name: str, depth: int) -> str:
        if depth <= 0:
            raise RecursionError(f"max recursion depth resolving definition of {root}")
        text = _read_interface(type_name, ext)
        if fmt == "MSG":
            deps = _msg_dependencies(text, _split(type_name)[0])
        else:
            deps = sorted(set(_IDL_INCLUDE_RE.findall(text)))
        out = [text]
        # Depth first: each dependency, the first time it is met, right
        # after a separator, followed by its own dependencies.  Names are
        # written as they appear in the field (e.g. "std_msgs/Header").
        for dep in deps:
            if dep not in seen:
                seen.add(dep)
                out.append(f"\n{SEPARATOR}\n{fmt}: {dep}\n")
                out.append(append(dep, depth - 1))
        return "".join(out)

    body = append(root, _MAX_DEPTH)
    if fmt == "IDL":
        # rosbag2 puts a separator before the root only for IDL.
        return f"{SEPARATOR}\nIDL: {root}\n{body}"
    return body


@lru_cache(maxsize=None)
def message_schema(type_name: str) -> tuple[str, str]:
    """``(schema_encoding, full_definition_text)`` for a message type.

    ``ros2msg`` from the .msg files; if any .msg in the tree is missing, the
    whole definition is rebuilt from .idl files as ``ros2idl``, exactly like
    rosbag2.  ``type_name`` is ``pkg/msg/Type`` or ``pkg/Type``; rosbag2 uses
    the topic's type string (``pkg/msg/Type``) only to find the root file.
    """
    _split(type_name)  # validate early, with a clear message
    try:
        return "ros2msg", _full_text(type_name, "MSG")
    except DefinitionNotFoundError as msg_err:
        try:
            return "ros2idl", _full_text(type_name, "IDL")
        except DefinitionNotFoundError:
            raise msg_err from None


def message_definition(type_name: str) -> str:
    """Full rosbag2-style definition text for ``type_name``.

    The root type's .msg text verbatim, then every type it uses (recursively,
    each once), each preceded by a line of 80 ``=`` and ``MSG: pkg/Type``::

        std_msgs/Header header
        DiagnosticStatus[] status
        ================================================================================
        MSG: diagnostic_msgs/DiagnosticStatus
        ...
    """
    return message_schema(type_name)[1]


@lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """``RIHS01_<sha256>`` of the type, from the ``<Type>.json`` rosidl installs.

    This is the hash rclpy/rmw report for a topic of this type (Jazzy).
    """
    full = normalize_type_name(type_name)
    path = _interface_path(full, ".json")
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise DefinitionNotFoundError(f"no type description for {full}: {path}") from None
    for entry in data.get("type_hashes", []):
        if entry.get("type_name") == full:
            return entry["hash_string"]
    # Files put the root type first; fall back to that.
    return data["type_hashes"][0]["hash_string"]


def import_message_type(type_name: str):
    """The Python message class for ``pkg/msg/Type`` (like rosidl_runtime_py's get_message)."""
    import importlib

    pkg, ns, name = _split(type_name)
    module = importlib.import_module(f"{pkg}.{ns}")
    try:
        return getattr(module, name)
    except AttributeError:
        raise ImportError(f"{pkg}.{ns} has no type {name}") from None


# ---------------------------------------------------------------------------
# CDR bytes
# ---------------------------------------------------------------------------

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


# ---------------------------------------------------------------------------
# QoS
# ---------------------------------------------------------------------------

# rosbag2's default depth (rclcpp::QoS(10)) for requests and offers.
DEFAULT_HISTORY_DEPTH = 10
_NS_PER_S = 1_000_000_000
_INFINITE_NS = 0x7FFF_FFFF_FFFF_FFFF
# "Infinity" values older RMWs reported (Foxy bags); rosbag2 reads them as
# RMW_DURATION_INFINITE, and so do we.
_LEGACY_INFINITE = {(0x7FFFFFFF, 0xFFFFFFFF), (0x7FFFFFFF, 0x7FFFFFFF),
                    (_INFINITE_NS // _NS_PER_S, _INFINITE_NS % _NS_PER_S)}


def _time_dict(d: Duration) -> dict:
    ns = int(d.nanoseconds)
    # rmw_time_t {sec, nsec}; RMW_DURATION_INFINITE (INT64_MAX ns) becomes
    # {9223372036, 854775807}, exactly what rosbag2 writes.
    return {"sec": ns // _NS_PER_S, "nsec": ns % _NS_PER_S}


def _time_from(d: Mapping) -> Duration:
    sec, nsec = int(d["sec"]), int(d["nsec"])
    if (sec, nsec) in _LEGACY_INFINITE:
        return Duration(nanoseconds=_INFINITE_NS)
    return Duration(nanoseconds=min(sec * _NS_PER_S + nsec, _INFINITE_NS))


def _policy_key(value) -> str:
    # rclpy's short keys are rmw's strings (rmw_qos_*_policy_to_str):
    # keep_last, reliable, transient_local, automatic, system_default,
    # best_available; "unknown" as rosbag2 writes for UNKNOWN.
    return value.short_key


def _policy_from(enum_cls, value):
    if isinstance(value, int):  # metadata version <= 8 stored the enum value
        return enum_cls(value)
    return enum_cls[str(value).upper()]


def qos_to_dict(qos: QoSProfile) -> dict:
    """rclpy QoSProfile -> rosbag2 ``offered_qos_profiles`` entry (version 9).

    Keys and order as rosbag2's ``Rosbag2QoS`` YAML encoder; durations as
    ``{sec, nsec}``.
    """
    return {
        "history": _policy_key(qos.history),
        "depth": int(qos.depth),
        "reliability": _policy_key(qos.reliability),
        "durability": _policy_key(qos.durability),
        "deadline": _time_dict(qos.deadline),
        "lifespan": _time_dict(qos.lifespan),
        "liveliness": _policy_key(qos.liveliness),
        "liveliness_lease_duration": _time_dict(qos.liveliness_lease_duration),
        "avoid_ros_namespace_conventions": bool(qos.avoid_ros_namespace_conventions),
    }


def qos_from_dict(d: Mapping) -> QoSProfile:
    """rosbag2 QoS dict (version 9 strings or version <= 8 integers) -> QoSProfile.

    A faithful conversion: an ``unknown`` history stays unknown (what RMWs
    report for publishers); use ``playback_qos`` for a profile to publish with.
    """
    history = _policy_from(HistoryPolicy, d["history"])
    return QoSProfile(
        history=history,
        depth=int(d.get("depth", 0)),
        reliability=_policy_from(ReliabilityPolicy, d["reliability"]),
        durability=_policy_from(DurabilityPolicy, d["durability"]),
        deadline=_time_from(d["deadline"]),
        lifespan=_time_from(d["lifespan"]),
        liveliness=_policy_from(LivelinessPolicy, d["liveliness"]),
        liveliness_lease_duration=_time_from(d["liveliness_lease_duration"]),
        avoid_ros_namespace_conventions=bool(d.get("avoid_ros_namespace_conventions", False)),
    )


def recording_qos(offered: Iterable[QoSProfile], depth: int = DEFAULT_HISTORY_DEPTH) -> QoSProfile:
    """QoS for a recording subscription that matches every publisher.

    rosbag2's ``adapt_request_to_offers``: reliable only if all publishers are
    reliable (else best effort, which also receives from reliable ones);
    transient_local only if all are transient_local (so latched messages are
    received), else volatile.  Deadline, lifespan and liveliness stay at their
    defaults, compatible with any offer.  ``depth`` is the subscription queue.
    """
    offered = list(offered)
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth)
    if offered and all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered):
        qos.reliability = ReliabilityPolicy.RELIABLE
    elif offered:
        qos.reliability = ReliabilityPolicy.BEST_EFFORT
    if offered and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered):
        qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
    else:
        qos.durability = DurabilityPolicy.VOLATILE
    return qos


def _effectively_same(a: QoSProfile, b: QoSProfile) -> bool:
    # The policies that decide compatibility (history and lifespan do not).
    return (a.reliability == b.reliability and a.durability == b.durability
            and a.deadline == b.deadline and a.liveliness == b.liveliness
            and a.liveliness_lease_duration == b.liveliness_lease_duration)


def playback_qos(recorded: Sequence[Mapping], depth: int = DEFAULT_HISTORY_DEPTH) -> QoSProfile:
    """QoS to republish a recorded topic with (rosbag2's ``adapt_offer_to_recorded_offers``).

    If all recorded publishers offered effectively the same QoS, that profile
    with history reset to keep_last(``depth``) (publishers report history as
    unknown); otherwise, or with nothing recorded, rosbag2's default offer:
    keep_last(10), reliable, volatile.
    """
    profiles = [qos_from_dict(d) for d in recorded]
    if profiles and all(_effectively_same(profiles[0], p) for p in profiles[1:]):
        qos = profiles[0]
        qos.history = HistoryPolicy.KEEP_LAST
        qos.depth = depth
        return qos
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
