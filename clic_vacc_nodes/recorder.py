"""MCAP recorder node: ``ros2 bag record`` (MCAP storage) for clic_vacc.

Records a list of topics, or every topic it discovers (``--all``), into one
rosbag2-compatible MCAP file per run (written by
``clic_vacc_nodes.rosbag2_writer``; see docs/mcap_format.md)::

    recorder --all --log-dir out/logs                # out/logs/clic_vacc_<YYYYmmdd_HHMMSS>.mcap
    recorder -o run.mcap --topics /clic/bpm /clic/layout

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

__all__ = ["McapRecorder", "default_log_path", "main"]

# Subscription queue depth.  rosbag2 uses 10; a Python callback can fall
# behind a burst, and with keep_last a full queue drops the oldest samples,
# so we keep more.  Memory is only used while the recorder lags.
DEFAULT_QUEUE_DEPTH = 1000
DISCOVERY_PERIOD_S = 0.1
FLUSH_TIMER_PERIOD_S = 0.1  # flushes the last chunk when messages stop coming
_SEQ_UNSUPPORTED = (1 << 64) - 1  # RMW_MESSAGE_INFO_SEQUENCE_NUMBER_UNSUPPORTED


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
        node's namespace).  Ignored if ``all_topics``.
    :param all_topics: record every discovered topic (``ros2 bag record -a``).
    :param exclude: regexes; topics fully matching one are not recorded.
    :param include_hidden: with ``all_topics``, also hidden topics (``/_x``).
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
        exclude: Iterable[str] = (),
        include_hidden: bool = False,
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
        super().__init__(node_name, **node_kwargs)
        topics = list(topics)
        if not all_topics and not topics:
            raise ValueError("give topics to record or all_topics=True")
        self.all_topics = all_topics
        self.requested_topics = [self.resolve_topic_name(t) for t in topics]
        self.include_hidden = include_hidden
        self.queue_depth = int(queue_depth)
        self.early_subscribe = early_subscribe
        self._exclude = [re.compile(x) for x in exclude]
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
        if any(rx.fullmatch(topic) for rx in self._exclude):
            return False
        if self.all_topics:
            return self.include_hidden or not topic_or_service_is_hidden(topic)
        return topic in self.requested_topics

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.get_logger().warning(text)

    def _discover(self) -> None:
        with self._lock:
            if self._writer.closed:
                return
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
        self._writer.add_topic(topic, rec.type_name, definition, type_hash, offered,
                               schema_encoding=encoding)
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
        self._writer.write(topic, data, now, publish_time_ns=sent or now, sequence=seq)


def _parse_args(argv: Sequence[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="recorder",
        description="Record ROS 2 topics to a rosbag2-compatible MCAP file.")
    ap.add_argument("-o", "--output", help="output .mcap file "
                    "(default: <log-dir>/<prefix>_<YYYYmmdd_HHMMSS>.mcap)")
    sel = ap.add_mutually_exclusive_group(required=True)
    sel.add_argument("--topics", nargs="+", metavar="TOPIC", help="topics to record")
    sel.add_argument("-a", "--all", action="store_true", help="record all topics")
    ap.add_argument("--exclude", nargs="+", default=[], metavar="REGEX",
                    help="do not record topics fully matching these regexes")
    ap.add_argument("--include-hidden-topics", action="store_true",
                    help="with --all, also record hidden topics")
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
    return ap.parse_args(list(argv))


def main(argv: Optional[Sequence[str]] = None) -> int:
    from clic_vacc_nodes.node_main import run_main

    argv = list(sys.argv if argv is None else argv)
    args = _parse_args(rclpy.utilities.remove_ros_args(argv)[1:])

    def body(session) -> int:
        node = session.add(McapRecorder(
            args.output, topics=args.topics or (), all_topics=args.all,
            exclude=args.exclude, include_hidden=args.include_hidden_topics,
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

    return run_main("recorder", argv, body)


if __name__ == "__main__":
    sys.exit(main())
