"""MCAP recorder node: ``ros2 bag record`` (MCAP storage) for clic_vacc.

Records a list of topics, every topic it discovers (``--all``) or the topics
a regular expression selects, into one rosbag2-compatible MCAP file per run
(written by ``clic_vacc_nodes.rosbag2_writer``; see docs/mcap_format.md)::

    recorder --all --log-dir out/logs                # out/logs/clic_vacc_<YYYYmmdd_HHMMSS>.mcap
    recorder -o run.mcap /clic/bpm/y /clic/layout    # or --topics /clic/bpm/y /clic/layout
    recorder -o run.mcap -e '^/clic/' -x '^/clic/truth/'

Topic selection is that of ``ros2 bag record`` (Jazzy): a topic is recorded
if it is listed (positional or ``--topics``), or ``--all``/``--all-topics``
is given, or it *contains* a match of ``--regex``/``-e`` (``re.search``, as
rosbag2's ``std::regex_search``); and then not if it is in
``--exclude-topics`` or contains a match of ``--exclude-regex``/``-x``
(``-x`` as in Humble).  ``--all`` overrides the list and ``--regex`` (a
warning says so); the exclusions need ``--all`` or ``--regex`` (rosbag2's
rule: an explicit list needs none).  Hidden topics (``/_x``) only with
``--include-hidden-topics``.  Patterns are Python ``re`` syntax (the same as
rosbag2's ECMAScript for the usual ``^ $ . * + ? | [] ()``); a pattern that
does not compile is an error (exit 2) before anything is recorded.
``--exclude REGEX...`` (full matches, several patterns) is this recorder's
older exclusion, kept.

Two options for the BPM streams (``.../clic/bpm/x``, ``.../clic/bpm/y``,
any namespace) make a correction run's log small (the demo uses the first; see
docs/mcap_format.md "Small logs"):

* ``--bpm-quantum METRES`` (the demo: 2**-30 m): the readings are stored
  rounded to that step, a power of two, so the stored float64 values end in
  zero bits that zstd compresses (3 times smaller); the state header (pulse
  id, stamp, tag) stays exact.
* ``--bpm-keep-per-state K`` with ``--bpm-every M`` (the demo used 2 and 50 before it ran with pulse_on_request):
  every pulse of the first state is stored (a corrector that connects reads
  the newest pulses of the state it finds), then a pulse is stored if it is
  one of the first K received under its machine state (the tag: population,
  energy offset and mode, chain scaling, corrector revision) or its pulse id
  is a multiple of M.  A consumer takes the first pulses under the state it
  asked for (msg_docs/topics.md "How to match a reading to a state"), so
  every pulse of a correction that takes fewer than K per state is kept; the
  repeats nobody asked for are not.  Not kept: the pulses a consumer that
  connects under a later state reads before its first request.

Both go into the BPM channels' metadata (``clic_vacc_bpm_quantum_m``,
``clic_vacc_bpm_keep_per_state``, ``clic_vacc_bpm_every``).

Behaviour follows rosbag2's recorder, with one addition (early subscription):

* Discovery polls the ROS graph every 0.1 s (rosbag2's default polling
  interval); a topic is subscribed once it has at least one publisher (its
  offered QoS is needed to choose ours).
* Early subscription: a wanted topic that has subscribers but no publisher
  yet (a machine listening for setpoints before any corrector runs) is
  subscribed at once, with the QoS its subscribers request (reliable if they
  all are, transient_local if they all are: every publisher they can hear,
  we hear).  A publisher that appears later is then matched by the recorder
  in the same discovery exchange as by those subscribers, so its first
  messages are recorded too; polling alone would lose what it publishes
  before the next poll plus the new subscription's matching (issue 8: 106 of
  280 setpoints).  The channel is written when the first publisher is seen
  (with its offered QoS) or the first message arrives; if a publisher
  offers QoS the early subscription cannot hear (best effort for a reliable
  request), the subscription is replaced by one adapted to the offers.
* A topic nobody subscribed to before its publisher appeared is recorded
  from the moment the recorder's subscription is matched: discovery of the
  publisher, at most one polling period, then matching (measured 10-100 ms
  after the publisher is created, see test_recorder_replay); messages a
  volatile publisher sends before that reach no recorder.  A recorder in
  its own process also discovers a new participant independently of the
  subscribers' processes: its first messages may go out before the recorder
  is matched (measured: none lost in 11 of 12 runs, 0.24 s once).
* Subscriptions are raw (``raw=True``): the CDR bytes are logged untouched,
  never deserialized.
* Requested QoS adapts to the offers: best effort if any publisher is best
  effort, transient_local if all publishers are (so latched messages already
  published are received), see ``ros_qos.recording_qos``.
* The publishers' offered QoS profiles and the type hash go into the channel
  metadata, so replay can offer the same QoS.
* SIGINT/SIGTERM end the recording cleanly: the file is closed with its
  summary.  A crash (SIGKILL) loses at most one flush interval (0.5 s)
  plus one flush-timer period (0.1 s); ``clic_vacc recover`` makes the cut
  file complete again.

The node can also be embedded, e.g. in a simulator process::

    rec = McapRecorder(output="run.mcap", topics=["/clic/bpm"])
    executor.add_node(rec)
    ...
    rec.close()          # or rec.destroy_node()
"""
from __future__ import annotations

import argparse
import datetime
import math
import os
import re
import sys
import threading
from dataclasses import dataclass, field
from typing import Any, Iterable, Optional, Sequence

import rclpy
import rclpy.utilities
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden

from clic_vacc_nodes import ros_qos, ros_schema
from clic_vacc_nodes.rosbag2_writer import DEFAULT_CHUNK_SIZE, DEFAULT_FLUSH_INTERVAL_S, Ros2McapWriter

__all__ = ["BpmThinning", "McapRecorder", "TopicSelection", "default_log_path", "main", "quantize_bpm_cdr", "quantum_step"]

# Subscription queue depth.  rosbag2 uses 10; a Python callback can fall
# behind a burst, and with keep_last a full queue drops the oldest samples,
# so we keep more.  Memory is only used while the recorder lags.
DEFAULT_QUEUE_DEPTH = 1000
DISCOVERY_PERIOD_S = 0.1
FLUSH_TIMER_PERIOD_S = 0.1  # flushes the last chunk when messages stop coming
_SEQ_UNSUPPORTED = (1 << 64) - 1  # RMW_MESSAGE_INFO_SEQUENCE_NUMBER_UNSUPPORTED
# BPM topics whose readings --bpm-quantum rounds (any namespace in front)
BPM_TOPIC_SUFFIXES = ("/clic/bpm/x", "/clic/bpm/y")
BPM_TYPE = "std_msgs/msg/Float64MultiArray"
QUANTUM_METADATA_KEY = "clic_vacc_bpm_quantum_m"
KEEP_METADATA_KEY = "clic_vacc_bpm_keep_per_state"
EVERY_METADATA_KEY = "clic_vacc_bpm_every"
MAX_BPM_QUANTUM_M = 1.0e-6  # a step above this would blur the 0.1 um BPM resolution


def compile_pattern(pattern: str, what: str) -> Optional[re.Pattern]:
    """A compiled regex ('' -> None); ValueError naming `what` if it does not compile."""
    if not pattern:
        return None
    try:
        return re.compile(pattern)
    except re.error as exc:
        raise ValueError(f"{what} {pattern!r} is not a valid regular expression: {exc}") from None


@dataclass
class TopicSelection:
    """Which topics a recording takes: ``ros2 bag record``'s rules (Jazzy).

    Included: listed in `topics`, or `all_topics`, or containing a match of
    `regex`. Then excluded: in `exclude_topics`, containing a match of
    `exclude_regex`, fully matching one of `exclude` (this recorder's older
    option), or hidden (``/_x``) unless `include_hidden`.
    """

    topics: Sequence[str] = ()
    all_topics: bool = False
    regex: str = ""
    exclude_regex: str = ""
    exclude_topics: Sequence[str] = ()
    exclude: Sequence[str] = ()
    include_hidden: bool = False

    def __post_init__(self):
        self.topics = list(self.topics)
        self.exclude_topics = list(self.exclude_topics)
        self._regex = compile_pattern(self.regex, "--regex")
        self._exclude_regex = compile_pattern(self.exclude_regex, "--exclude-regex")
        self._exclude = [compile_pattern(x, "--exclude") for x in self.exclude]
        if not (self.all_topics or self.topics or self._regex):
            raise ValueError("nothing to record: give topics, all_topics (--all) or a regex (--regex)")

    def resolved(self, resolve) -> "TopicSelection":
        """The same selection with the listed names resolved by `resolve`
        (relative names against a node's namespace)."""
        return TopicSelection([resolve(t) for t in self.topics], self.all_topics, self.regex,
                              self.exclude_regex, [resolve(t) for t in self.exclude_topics],
                              list(self.exclude), self.include_hidden)

    def wanted(self, topic: str) -> bool:
        if not (self.all_topics or topic in self.topics or (self._regex and self._regex.search(topic))):
            return False
        if topic in self.exclude_topics:
            return False
        if self._exclude_regex is not None and self._exclude_regex.search(topic):
            return False
        if any(rx.fullmatch(topic) for rx in self._exclude):
            return False
        return self.include_hidden or not topic_or_service_is_hidden(topic)


def quantum_step(quantum_m: float) -> float:
    """The power of two (m) at or below `quantum_m` that BPM readings are
    rounded to; 0 = no rounding. ValueError outside [0, MAX_BPM_QUANTUM_M]."""
    q = float(quantum_m)
    if not (math.isfinite(q) and 0.0 <= q <= MAX_BPM_QUANTUM_M):
        raise ValueError(f"BPM quantum {quantum_m!r} m outside [0, {MAX_BPM_QUANTUM_M:g}] m")
    return 0.0 if q == 0.0 else 2.0 ** math.floor(math.log2(q))


def _float64_data_offset(cdr: bytes) -> tuple[int, int] | None:
    """(byte offset, count) of the data sequence of a little-endian CDR
    std_msgs/Float64MultiArray, or None if the bytes are not laid out as one.

    Layout (XCDR1, alignment relative to the end of the 4-byte encapsulation
    header): dim count, per dim (label: length incl. NUL + bytes, padded to 4;
    size; stride), data_offset, data count, padding to 8, the doubles.
    """
    import struct

    if len(cdr) < 12 or cdr[0:2] != b"\x00\x01":  # CDR_LE
        return None
    try:
        off = 4
        (n_dims,) = struct.unpack_from("<I", cdr, off)
        off += 4
        for _ in range(n_dims):
            (n_label,) = struct.unpack_from("<I", cdr, off)
            off += 4 + n_label
            off += (-(off - 4)) % 4
            off += 8  # size, stride
        off += 4  # data_offset
        (count,) = struct.unpack_from("<I", cdr, off)
        off += 4
        off += (-(off - 4)) % 8
    except struct.error:
        return None
    return (off, count) if off + 8 * count <= len(cdr) else None


def quantize_bpm_cdr(cdr: bytes, step: float) -> bytes:
    """A /clic/bpm/* message (CDR) with its readings rounded to `step` (a
    power of two, m): x -> round(x / step) * step, both exact in binary, so
    the stored doubles end in zero bits; NaN (invalid) stays NaN. The state
    header (the first N_STATE values: pulse id, stamp, tag) is untouched.
    Bytes that are not a little-endian Float64MultiArray with more than the
    header are returned unchanged."""
    import numpy as np

    from clic_vacc_nodes.conversions import N_STATE

    where = _float64_data_offset(cdr)
    if where is None or where[1] <= N_STATE:
        return bytes(cdr)
    off, count = where
    out = bytearray(cdr)
    values = np.frombuffer(out, dtype="<f8", count=count, offset=off)[N_STATE:]
    values[:] = np.round(values / step) * step
    return bytes(out)


def bpm_header(cdr: bytes) -> tuple[float, ...] | None:
    """The state header (N_STATE values: pulse id, stamp, tag) of a /clic/bpm/*
    message (CDR), or None if it does not hold one."""
    import struct

    from clic_vacc_nodes.conversions import N_STATE

    where = _float64_data_offset(cdr)
    if where is None or where[1] < N_STATE:
        return None
    return struct.unpack_from(f"<{N_STATE}d", cdr, where[0])


class BpmThinning:
    """Which pulses of one BPM stream a log keeps: every pulse of the first
    state received (a consumer that connects reads the newest pulses of the
    state it finds, without a request of its own), then the first
    `keep_per_state` received under each later machine state (the tag after
    pulse id and stamp: a consumer takes the first pulses under the state it
    requested), and every pulse whose id is a multiple of `every` (0: none
    of those). A message without a state header is kept."""

    def __init__(self, keep_per_state: int, every: int = 0):
        if int(keep_per_state) < 1 or int(every) < 0:
            raise ValueError(f"BPM thinning: keep_per_state {keep_per_state} must be >= 1, every {every} >= 0")
        self.keep_per_state, self.every = int(keep_per_state), int(every)
        self._tag: tuple | None = None
        self._count = 0
        self._first_state = True  # still under the first state received
        self.dropped = 0

    def keep(self, cdr: bytes) -> bool:
        from clic_vacc_nodes.conversions import I_POPULATION

        header = bpm_header(cdr)
        if header is None:
            return True
        tag = header[I_POPULATION:]
        if tag != self._tag:
            self._first_state = self._tag is None
            self._tag, self._count = tag, 0
        self._count += 1
        if self._first_state or self._count <= self.keep_per_state or \
                (self.every and int(header[0]) % self.every == 0):
            return True
        self.dropped += 1
        return False


@dataclass
class _Recording:
    """One subscribed topic."""

    type_name: str
    schema: tuple            # (encoding, full definition text)
    installed_hash: str      # from <Type>.json; "" if not installed
    qos: Any                 # the QoSProfile subscribed with
    subscription: Any = None
    early: bool = False      # QoS chosen from the subscribers; no publisher seen yet
    registered: bool = False  # channel written to the log
    pending: list = field(default_factory=list)  # (data, info, log_time) before that


def default_log_path(log_dir: str = ".", prefix: str = "clic_vacc",
                     now: Optional[datetime.datetime] = None) -> str:
    """``<log_dir>/<prefix>_<YYYYmmdd_HHMMSS>.mcap``; a suffix ``_1``, ``_2``...
    is added if that file already exists (two runs in the same second)."""
    now = now or datetime.datetime.now()
    base = os.path.join(log_dir, f"{prefix}_{now:%Y%m%d_%H%M%S}")
    path, n = base + ".mcap", 0
    while os.path.exists(path):
        n += 1
        path = f"{base}_{n}.mcap"
    return path


class McapRecorder(Node):
    """Node that records topics to one MCAP file.

    :param output: file to write; default ``default_log_path(log_dir, prefix)``.
    :param topics: topics to record (relative names are resolved against the
        node's namespace).  Overridden by ``all_topics``.
    :param all_topics: record every discovered topic (``ros2 bag record -a``).
    :param regex: record the topics containing a match (``-e``).
    :param exclude_regex: not the topics containing a match (``-x``).
    :param exclude_topics: not these topics (resolved like ``topics``).
    :param exclude: regexes; topics fully matching one are not recorded.
    :param include_hidden: also hidden topics (``/_x``).
    :param bpm_quantum_m: round the BPM readings to this step (m; a power of
        two at or below it is used); 0 = store them exactly.
    :param bpm_keep_per_state, bpm_every: store only the first K BPM pulses
        under each machine state and those whose id is a multiple of M
        (`BpmThinning`); 0 = store every pulse.
    (The selection rules: `TopicSelection`; a bad pattern raises ValueError.)
    :param queue_depth: subscription history depth.
    :param discovery_period_s: graph polling period.
    :param early_subscribe: subscribe to wanted topics that have subscribers
        but no publisher yet (see the module docstring).
    :param chunk_size, compression, flush_interval_s: passed to Ros2McapWriter.
    :param node_name, node_kwargs: for ``rclpy.node.Node`` (e.g. ``context=``,
        ``namespace=``, ``parameter_overrides=``).
    """

    def __init__(
        self,
        output: Optional[str] = None,
        *,
        topics: Iterable[str] = (),
        all_topics: bool = False,
        regex: str = "",
        exclude_regex: str = "",
        exclude_topics: Iterable[str] = (),
        exclude: Iterable[str] = (),
        include_hidden: bool = False,
        bpm_quantum_m: float = 0.0,
        bpm_keep_per_state: int = 0,
        bpm_every: int = 0,
        log_dir: str = ".",
        prefix: str = "clic_vacc",
        queue_depth: int = DEFAULT_QUEUE_DEPTH,
        discovery_period_s: float = DISCOVERY_PERIOD_S,
        early_subscribe: bool = True,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        node_name: str = "mcap_recorder",
        **node_kwargs,
    ):
        # checked before the node exists: a bad pattern records nothing
        selection = TopicSelection(list(topics), all_topics, regex, exclude_regex, list(exclude_topics),
                                   list(exclude), include_hidden)
        self.bpm_quantum = quantum_step(bpm_quantum_m)
        self.bpm_keep_per_state, self.bpm_every = int(bpm_keep_per_state), int(bpm_every)
        if self.bpm_keep_per_state:
            BpmThinning(self.bpm_keep_per_state, self.bpm_every)  # checks the numbers
        elif self.bpm_every:
            raise ValueError("bpm_every needs bpm_keep_per_state >= 1")
        super().__init__(node_name, **node_kwargs)
        self.selection = selection.resolved(self.resolve_topic_name)
        self.all_topics = all_topics
        self.requested_topics = self.selection.topics
        self.include_hidden = include_hidden
        self.queue_depth = int(queue_depth)
        self.early_subscribe = early_subscribe
        if output is None:
            os.makedirs(log_dir or ".", exist_ok=True)
            output = default_log_path(log_dir or ".", prefix)
        else:
            parent = os.path.dirname(os.path.abspath(output))
            os.makedirs(parent, exist_ok=True)
        self.path = output
        self._writer = Ros2McapWriter(output, chunk_size=chunk_size, compression=compression,
                                      flush_interval_s=flush_interval_s)
        self._recordings: dict[str, _Recording] = {}
        self._failed: dict[str, str] = {}  # topic -> type it could not be subscribed as
        self._lock = threading.RLock()     # discovery vs. callbacks in a multi-threaded executor
        self._warned: set[str] = set()
        self._quantized_topics: set[str] = set()  # BPM channels whose readings are rounded
        self._thinning: dict[str, BpmThinning] = {}  # BPM channel -> its pulse selection
        self.discovery_passes = 0  # looks at the graph so far (a test waits for one after a topic appeared)
        self.get_logger().info(f"recording to {self.path}")
        self._discover()  # at once: topics already up are not delayed a period
        # Housekeeping runs on the steady clock: with use_sim_time the node's
        # clock follows /clock, which stops with the machine (and runs 20x
        # faster than wall time for a free-running machine).
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._discovery_timer = self.create_timer(discovery_period_s, self._discover, clock=steady)
        # Also flushes when messages stop coming (writer flushes only on write).
        if flush_interval_s:
            self._flush_timer = self.create_timer(
                min(flush_interval_s, FLUSH_TIMER_PERIOD_S), self._writer.flush_if_due, clock=steady)

    # -- public ----------------------------------------------------------
    @property
    def recorded_topics(self) -> dict[str, str]:
        """topic -> type of the topics in the log so far (an early subscription
        counts once its first publisher or message is seen)."""
        return self._writer.topics

    @property
    def message_count(self) -> int:
        return self._writer.message_count

    def close(self) -> None:
        """Stop recording and close the file (summary written). Idempotent."""
        with self._lock:
            for topic, rec in list(self._recordings.items()):
                try:
                    self.destroy_subscription(rec.subscription)
                except Exception:
                    pass  # context may already be shut down (signal)
                if rec.pending and not self._writer.closed:
                    self._register(topic, rec, [])  # no publisher ever seen: no offered QoS
            self._recordings.clear()
            self._writer.close()

    def destroy_node(self):
        self.close()
        return super().destroy_node()

    # -- discovery -------------------------------------------------------
    def _wanted(self, topic: str) -> bool:
        return self.selection.wanted(topic)

    def _is_bpm(self, topic: str, type_name: str) -> bool:
        return type_name == BPM_TYPE and topic.endswith(BPM_TOPIC_SUFFIXES)

    @property
    def bpm_dropped(self) -> int:
        """BPM messages not stored (bpm_keep_per_state), both planes."""
        return sum(t.dropped for t in self._thinning.values())

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.get_logger().warning(text)

    def _discover(self) -> None:
        with self._lock:
            if self._writer.closed:
                return
            self.discovery_passes += 1
            for topic, types in self.get_topic_names_and_types():
                rec = self._recordings.get(topic)
                if rec is not None and not rec.early:
                    continue  # subscribed with the publishers' QoS: done
                if rec is None and (not self._wanted(topic) or self._failed.get(topic) == types[0]):
                    continue
                if len(types) != 1:
                    self._warn_once(topic, f"not recording {topic}: several types {types}")
                    continue
                try:
                    self._discover_topic(topic, types[0], rec)
                except Exception as exc:  # one bad topic must not stop the others
                    self._failed[topic] = types[0]
                    self._warn_once(topic, f"not recording {topic} ({types[0]}): {exc}")

    def _discover_topic(self, topic: str, type_name: str, rec: Optional[_Recording]) -> None:
        publishers = self.get_publishers_info_by_topic(topic)
        if rec is None:
            if publishers:
                self._subscribe(topic, type_name, publishers)
            elif self.early_subscribe:
                subscribers = self.get_subscriptions_info_by_topic(topic)
                if subscribers:
                    self._subscribe(topic, type_name, subscribers, early=True)
            return
        if not publishers:
            return  # early subscription, still no publisher
        offers = [p.qos_profile for p in publishers]
        if not all(ros_qos.receives_from(rec.qos, q) for q in offers):
            # e.g. a best-effort publisher on a topic whose subscribers asked for reliable
            self.destroy_subscription(rec.subscription)
            del self._recordings[topic]
            self._subscribe(topic, type_name, publishers, previous=rec)
            return
        rec.early = False
        if not rec.registered:
            self._register(topic, rec, publishers)

    def _subscribe(self, topic: str, type_name: str, endpoints: Sequence, early: bool = False,
                   previous: Optional[_Recording] = None) -> None:
        """Subscribe with the QoS that matches every endpoint: the publishers'
        offers, or for an early subscription the subscribers' requests."""
        msg_type = ros_schema.import_message_type(type_name)
        try:
            installed_hash = ros_schema.type_hash(type_name)
        except ros_schema.DefinitionNotFoundError:
            installed_hash = ""  # publishers report it (Jazzy)
        qos = ros_qos.recording_qos([e.qos_profile for e in endpoints], depth=self.queue_depth)
        rec = _Recording(type_name, ros_schema.message_schema(type_name), installed_hash, qos,
                         early=early)
        if previous is not None:  # replacing an early subscription: keep its channel
            rec.registered, rec.pending = previous.registered, previous.pending
        if not early and not rec.registered:
            self._register(topic, rec, endpoints)

        def callback(data: bytes, info: dict, _topic=topic) -> None:
            self._on_message(_topic, data, info)

        rec.subscription = self.create_subscription(msg_type, topic, callback, qos, raw=True)
        self._recordings[topic] = rec
        kind = "subscriber(s), no publisher yet" if early else "publisher(s)"
        self.get_logger().info(
            f"recording {topic} [{type_name}] ({qos.reliability.short_key}, "
            f"{qos.durability.short_key}; {len(endpoints)} {kind})")

    def _register(self, topic: str, rec: _Recording, publishers: Sequence) -> None:
        """Write the channel (offered QoS and type hash of ``publishers``), then
        any messages that arrived before."""
        encoding, definition = rec.schema
        # The hash the publisher's RMW reports is what rosbag2 records; the
        # installed .json gives the same for the same type version.
        reported = str(publishers[0].topic_type_hash or "") if publishers else ""
        type_hash = reported if reported.startswith("RIHS01_") else rec.installed_hash
        offered = [ros_qos.qos_to_dict(p.qos_profile) for p in publishers]
        extra = {}
        if self._is_bpm(topic, rec.type_name):
            if self.bpm_quantum:
                extra[QUANTUM_METADATA_KEY] = repr(self.bpm_quantum)
                self._quantized_topics.add(topic)
            if self.bpm_keep_per_state:
                extra[KEEP_METADATA_KEY], extra[EVERY_METADATA_KEY] = self.bpm_keep_per_state, self.bpm_every
                self._thinning[topic] = BpmThinning(self.bpm_keep_per_state, self.bpm_every)
        self._writer.add_topic(topic, rec.type_name, definition, type_hash, offered,
                               schema_encoding=encoding, extra_metadata=extra)
        rec.registered = True
        pending, rec.pending = rec.pending, []
        for data, info, now in pending:
            self._write(topic, data, info, now)

    def _on_message(self, topic: str, data: bytes, info: dict) -> None:
        # log_time: the node's clock at reception (sim time with
        # use_sim_time), publish_time: the publisher's source timestamp.
        now = self.get_clock().now().nanoseconds
        with self._lock:
            rec = self._recordings.get(topic)
            if self._writer.closed or rec is None:
                return
            if not rec.registered:  # early subscription: its first message
                publishers = self.get_publishers_info_by_topic(topic)
                if not publishers:  # the graph lags behind the data: wait for it
                    rec.pending.append((data, info, now))
                    return
                try:
                    self._register(topic, rec, publishers)
                except Exception as exc:  # never raise into the executor
                    self._warn_once(topic, f"not recording {topic} ({rec.type_name}): {exc}")
                    return
            self._write(topic, data, info, now)

    def _write(self, topic: str, data: bytes, info: dict, now: int) -> None:
        sent = info.get("source_timestamp") if isinstance(info, dict) else None
        seq = info.get("publication_sequence_number") if isinstance(info, dict) else None
        if seq is None or seq == _SEQ_UNSUPPORTED:
            seq = 0
        thinning = self._thinning.get(topic)
        if thinning is not None and not thinning.keep(data):
            return
        if topic in self._quantized_topics:
            data = quantize_bpm_cdr(data, self.bpm_quantum)
        self._writer.write(topic, data, now, publish_time_ns=sent or now, sequence=seq)


def _parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """The command line (``ros2 bag record``'s selection options, Jazzy);
    exits with status 2 and the reason on a bad selection or pattern."""
    ap = argparse.ArgumentParser(
        prog="recorder",
        description="Record ROS 2 topics to a rosbag2-compatible MCAP file. Topic selection as "
                    "`ros2 bag record` (Jazzy): listed topics, --all or --regex, minus --exclude-topics "
                    "and --exclude-regex.")
    ap.add_argument("-o", "--output", help="output .mcap file "
                    "(default: <log-dir>/<prefix>_<YYYYmmdd_HHMMSS>.mcap)")
    listed = ap.add_mutually_exclusive_group()
    listed.add_argument("topics_positional", nargs="*", default=[], metavar="TOPIC",
                        help="topics to record")
    listed.add_argument("--topics", nargs="+", default=[], metavar="TOPIC", help="topics to record")
    ap.add_argument("-a", "--all", action="store_true", help="record all topics (hidden ones excepted)")
    ap.add_argument("--all-topics", action="store_true", help="the same as --all (no services are recorded)")
    ap.add_argument("-e", "--regex", default="", metavar="PATTERN",
                    help="record the topics containing a match of this regular expression (Python re); "
                         "--all overrides it")
    ap.add_argument("-x", "--exclude-regex", default="", metavar="PATTERN",
                    help="do not record the topics containing a match (needs --all or --regex)")
    ap.add_argument("--exclude-topics", nargs="+", default=[], metavar="TOPIC",
                    help="do not record these topics (needs --all or --regex)")
    ap.add_argument("--exclude", nargs="+", default=[], metavar="REGEX",
                    help="do not record topics fully matching these regexes (older option of this recorder)")
    ap.add_argument("--include-hidden-topics", action="store_true", help="also record hidden topics (/_x)")
    ap.add_argument("--bpm-quantum", type=float, default=0.0, metavar="METRES",
                    help="store BPM readings (.../clic/bpm/x, y) rounded to this step, rounded down to a power "
                         f"of two, at most {MAX_BPM_QUANTUM_M:g} m (e.g. 9.4e-10: 2**-30); 0 = exact")
    ap.add_argument("--bpm-keep-per-state", type=int, default=0, metavar="K",
                    help="store only the first K BPM pulses under each machine state (and those of --bpm-every); "
                         "0 = every pulse")
    ap.add_argument("--bpm-every", type=int, default=0, metavar="M",
                    help="with --bpm-keep-per-state: also store the BPM pulses whose id is a multiple of M")
    ap.add_argument("--log-dir", default=".", help="directory for the default file name")
    ap.add_argument("--prefix", default="clic_vacc", help="file name prefix (default clic_vacc)")
    ap.add_argument("--compression", choices=["zstd", "lz4", "none"], default="zstd")
    ap.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK_SIZE,
                    help="uncompressed chunk size in bytes")
    ap.add_argument("--flush-interval", type=float, default=DEFAULT_FLUSH_INTERVAL_S,
                    help="write the open chunk at least this often, seconds (0 = only by size)")
    ap.add_argument("--queue-depth", type=int, default=DEFAULT_QUEUE_DEPTH)
    ap.add_argument("--no-early-subscribe", action="store_true",
                    help="subscribe to a topic only once it has a publisher (rosbag2's behaviour), "
                         "not as soon as it has subscribers")
    args = ap.parse_args(list(argv))
    args.topics = args.topics or args.topics_positional
    args.all = args.all or args.all_topics
    if not (args.all or args.topics or args.regex):
        ap.error("nothing to record: give topics, --all or --regex")
    if args.exclude_regex and not (args.all or args.regex):
        ap.error("--exclude-regex needs --all or --regex (as in ros2 bag record)")
    if args.exclude_topics and not (args.all or args.regex):
        ap.error("--exclude-topics needs --all or --regex (as in ros2 bag record)")
    try:  # every pattern and the quantum checked here: nothing is recorded on a bad one
        TopicSelection(args.topics, args.all, args.regex, args.exclude_regex, args.exclude_topics, args.exclude)
        quantum_step(args.bpm_quantum)
        if args.bpm_keep_per_state or args.bpm_every:
            BpmThinning(args.bpm_keep_per_state, args.bpm_every)
    except ValueError as exc:
        ap.error(str(exc))
    if args.all and (args.topics or args.regex):
        print("recorder: warning: --all overrides the topic list and --regex", file=sys.stderr, flush=True)
    return args


def main(argv: Optional[Sequence[str]] = None) -> int:
    from clic_vacc_nodes.node_main import run_main

    argv = list(sys.argv if argv is None else argv)
    args = _parse_args(rclpy.utilities.remove_ros_args(argv)[1:])

    def body(session) -> int:
        node = session.add(McapRecorder(
            args.output, topics=args.topics, all_topics=args.all, regex=args.regex,
            exclude_regex=args.exclude_regex, exclude_topics=args.exclude_topics,
            exclude=args.exclude, include_hidden=args.include_hidden_topics, bpm_quantum_m=args.bpm_quantum,
            bpm_keep_per_state=args.bpm_keep_per_state, bpm_every=args.bpm_every,
            log_dir=args.log_dir, prefix=args.prefix, queue_depth=args.queue_depth,
            early_subscribe=not args.no_early_subscribe,
            chunk_size=args.chunk_size, compression=args.compression,
            flush_interval_s=args.flush_interval))

        def close():
            # Close the file before the node goes: it needs no ROS, and must
            # happen even if tearing down the node fails after a signal.
            node.close()
            print(f"recorder: wrote {node.message_count} messages to {node.path}", flush=True)

        session.on_close(close)
        # rclpy's signal handlers turn SIGINT and SIGTERM into a context
        # shutdown, which ends the spin.
        session.spin()
        return 0

    return run_main("recorder", argv, body, exit_if_threads_left=True)


if __name__ == "__main__":
    sys.exit(main())
