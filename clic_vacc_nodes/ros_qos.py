"""QoS for recording and replay, the way rosbag2 (Jazzy) handles it.

* ``qos_to_dict`` / ``qos_from_dict``: rclpy ``QoSProfile`` <-> the dicts
  rosbag2 stores in ``offered_qos_profiles`` (metadata version 9).
* ``qos_profiles_yaml``: the ``offered_qos_profiles`` channel-metadata string.
* ``recording_qos`` / ``playback_qos``: rosbag2's rules for the QoS a recorder
  requests and a player offers; ``receives_from``: whether a request matches
  an offer.

Only rclpy.qos/duration are imported (no node or context is needed).
"""
from __future__ import annotations

from typing import Iterable, Mapping, Sequence

import yaml
from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

__all__ = [
    "DEFAULT_HISTORY_DEPTH",
    "qos_to_dict",
    "qos_from_dict",
    "qos_profiles_yaml",
    "recording_qos",
    "receives_from",
    "playback_qos",
]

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


def qos_profiles_yaml(profiles: Sequence[Mapping]) -> str:
    """The ``offered_qos_profiles`` channel-metadata string for a list of QoS dicts.

    Each dict has rosbag2's keys in rosbag2's order (``qos_to_dict``)::

        - history: keep_last
          depth: 10
          reliability: reliable
          durability: volatile
          deadline:
            sec: 9223372036
            nsec: 854775807
          ...
          avoid_ros_namespace_conventions: false

    rosbag2 produces this with yaml-cpp's ``YAML::Dump`` (block style, no
    trailing newline); an empty list dumps as ``[]``.
    """
    profiles = [dict(p) for p in profiles]
    if not profiles:
        return "[]"
    # sort_keys=False keeps rosbag2's key order; block style like yaml-cpp.
    return yaml.safe_dump(profiles, sort_keys=False, default_flow_style=False).rstrip("\n")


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


def receives_from(requested: QoSProfile, offered: QoSProfile) -> bool:
    """Whether a subscription with ``requested`` QoS matches a publisher
    offering ``offered``, for a request made by ``recording_qos`` (default
    deadline, lifespan and liveliness, which match any offer): a reliable
    request needs a reliable offer, a transient_local one a transient_local
    offer."""
    if (requested.reliability == ReliabilityPolicy.RELIABLE
            and offered.reliability != ReliabilityPolicy.RELIABLE):
        return False
    return not (requested.durability == DurabilityPolicy.TRANSIENT_LOCAL
                and offered.durability != DurabilityPolicy.TRANSIENT_LOCAL)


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
