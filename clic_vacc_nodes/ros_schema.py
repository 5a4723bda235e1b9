"""ROS 2 type and QoS information for MCAP logs, the way rosbag2 (Jazzy) gets it.

* ``message_definition`` / ``message_schema``: the full ``ros2msg`` text that
  rosbag2's ``LocalMessageDefinitionSource`` builds from the installed
  ``<prefix>/share/<pkg>/msg/<Type>.msg`` files.
* ``type_hash``: the ``RIHS01_`` type hash from ``<Type>.json`` next to it
  (the same value rclpy reports as ``TopicEndpointInfo.topic_type_hash``).
* ``import_message_type``: the Python class of a type name.

The QoS side (``offered_qos_profiles``, recording/playback QoS) is
``clic_vacc_nodes.ros_qos``.  Only ament_index_python is imported (no node or
context is needed).
"""
from __future__ import annotations

import json
import os
import re
from functools import lru_cache

from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

__all__ = [
    "SEPARATOR",
    "DefinitionNotFoundError",
    "message_definition",
    "message_schema",
    "type_hash",
    "normalize_type_name",
    "import_message_type",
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
