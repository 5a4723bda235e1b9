"""Replay an MCAP log: ``ros2 bag play`` for clic_vacc logs::

    replay run.mcap [--rate 1.0] [--topics /a /b] [--loop] [--wait-subscribers 5] [--clock]

* Every topic is republished with the QoS its publishers offered when it was
  recorded (channel metadata ``offered_qos_profiles``), adapted like rosbag2
  does (``ros_qos.playback_qos``): same reliability/durability/deadline/
  liveliness, history keep_last(10).  A latched (transient_local) topic is
  therefore latched again.
* Messages are published raw: the recorded CDR bytes go out unchanged
  (``Publisher.publish(bytes)`` publishes serialized data in rclpy).
* Timing: the recorded gaps between receive times (log_time), divided by
  ``--rate``; ``--rate 0`` publishes as fast as possible.
* Works on a log cut short by a crash (everything up to its last complete
  chunk is played).
* ``--clock`` (like ``ros2 bag play --clock``): publishes /clock
  (rosgraph_msgs/Clock) with the log time of each message just before it,
  so nodes with ``use_sim_time:=true`` run on the recorded time (a log of a
  recorder with use_sim_time: the machine time). A /clock recorded in the
  log is then not replayed (one clock source).
* Exits at the end (or loops with ``--loop``); SIGINT/SIGTERM stop it.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Iterable, Optional, Sequence

import rclpy
import rclpy.utilities
import yaml
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import ReliabilityPolicy

from clic_vacc.logs.mcap_log import log_summary, read_log
from clic_vacc_nodes import ros_qos, ros_schema

__all__ = ["McapReplayer", "main"]

# Longest single sleep, so a shutdown (signal) is noticed quickly.
_MAX_SLEEP_S = 0.05
# After every publisher has a subscriber, discovery may still be one-sided
# (the subscriber not yet matched to us), so best-effort samples sent at once
# could be dropped.  A short settle time covers that.
_SETTLE_S = 0.3


class McapReplayer(Node):
    """Node that republishes the messages of one MCAP log.

    :param path: the log.
    :param rate: playback speed factor; 0 = as fast as possible.
    :param topics: only these topics (default all in the log).
    :param queue_depth: publisher history depth (keep_last).  rosbag2 uses 10;
        at high rates a deeper history keeps reliable subscribers from losing
        samples the writer had to drop before they were acknowledged.
    :param node_name, node_kwargs: for ``rclpy.node.Node``.
    """

    def __init__(self, path: str, *, rate: float = 1.0, topics: Optional[Iterable[str]] = None,
                 queue_depth: int = ros_qos.DEFAULT_HISTORY_DEPTH,
                 node_name: str = "mcap_replay", clock: bool = False, **node_kwargs):
        super().__init__(node_name, **node_kwargs)
        if rate < 0:
            raise ValueError(f"rate must be >= 0, got {rate}")
        self.path = path
        self.rate = float(rate)
        self.topics = None if topics is None else {self.resolve_topic_name(t) for t in topics}
        self.published = 0
        self._publishers_by_topic: dict[str, object] = {}
        self._clock = None
        if clock:
            from rosgraph_msgs.msg import Clock

            from clic_vacc_nodes.conversions import CLOCK_QOS

            self._clock = self.create_publisher(Clock, "/clock", CLOCK_QOS)
        self._clock_ns = None  # last /clock published
        summary = log_summary(path)
        for topic, info in sorted(summary.topics.items()):
            if self.topics is not None and topic not in self.topics:
                continue
            if clock and topic == "/clock":
                self.get_logger().info("not replaying the recorded /clock: --clock publishes the log times")
                continue
            try:
                msg_type = ros_schema.import_message_type(info.type_name)
            except (ImportError, ValueError) as exc:
                self.get_logger().warning(
                    f"skipping {topic}: type {info.type_name!r} unavailable ({exc})")
                continue
            qos_yaml = info.channel_metadata.get("offered_qos_profiles") or ""
            try:
                offered = yaml.safe_load(qos_yaml) or []
                qos = ros_qos.playback_qos(offered, depth=queue_depth)
            except Exception as exc:  # e.g. a foreign log with odd QoS text
                self.get_logger().warning(
                    f"{topic}: unreadable offered_qos_profiles ({exc}); using rosbag2's default")
                qos = ros_qos.playback_qos([], depth=queue_depth)
            self._publishers_by_topic[topic] = self.create_publisher(msg_type, topic, qos)
            self.get_logger().info(
                f"replaying {topic} [{info.type_name}] ({info.message_count} msgs; "
                f"{qos.reliability.short_key}, {qos.durability.short_key})")
        if not summary.complete:
            self.get_logger().warning(
                f"{path} has no summary (cut short?); playing what is readable")

    @property
    def replay_topics(self) -> list[str]:
        return sorted(self._publishers_by_topic)

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        """Wait until every publisher has a subscriber, at most ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while self.context.ok():
            if all(p.get_subscription_count() > 0 for p in self._publishers_by_topic.values()):
                self._sleep(_SETTLE_S)
                return True
            if time.monotonic() >= deadline:
                missing = [t for t, p in self._publishers_by_topic.items()
                           if p.get_subscription_count() == 0]
                self.get_logger().warning(f"no subscriber after {timeout_s} s on {missing}")
                return False
            self._sleep(0.02)
        return False

    def play(self) -> int:
        """Publish the log once, with the recorded timing; returns messages published."""
        n = 0
        first_log = None
        start = time.monotonic()
        for msg in read_log(self.path, topics=self._publishers_by_topic.keys()):
            if not self.context.ok():
                break
            if first_log is None:
                first_log = msg.log_time_ns
            if self.rate > 0:
                target = start + (msg.log_time_ns - first_log) * 1e-9 / self.rate
                # Messages out of time order (rare) go out at once.
                while self.context.ok() and (left := target - time.monotonic()) > 0:
                    time.sleep(min(left, _MAX_SLEEP_S))
                if not self.context.ok():
                    break
            if self._clock is not None and (self._clock_ns is None or msg.log_time_ns > self._clock_ns):
                from clic_vacc_nodes.conversions import clock_message

                self._clock.publish(clock_message(msg.log_time_ns))
                self._clock_ns = msg.log_time_ns
            self._publishers_by_topic[msg.topic].publish(msg.data)
            n += 1
        self.published += n
        return n

    def wait_for_acks(self, timeout_s: float) -> None:
        """Give reliable subscribers time to receive the last messages before we exit."""
        deadline = time.monotonic() + timeout_s
        for pub in self._publishers_by_topic.values():
            if pub.qos_profile.reliability != ReliabilityPolicy.RELIABLE:
                continue
            left = deadline - time.monotonic()
            if left <= 0 or not self.context.ok():
                break
            pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))

    def _sleep(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while self.context.ok() and (left := end - time.monotonic()) > 0:
            time.sleep(min(left, _MAX_SLEEP_S))


def _parse_args(argv: Sequence[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="replay", description="Replay a clic_vacc/rosbag2 MCAP log.")
    ap.add_argument("log", help=".mcap file")
    ap.add_argument("--rate", type=float, default=1.0,
                    help="speed factor (default 1.0; 0 = as fast as possible)")
    ap.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    ap.add_argument("--loop", action="store_true", help="play again and again until stopped")
    ap.add_argument("--wait-subscribers", type=float, default=0.0, metavar="SECONDS",
                    help="before playing, wait up to this long for every topic "
                         "to have a subscriber")
    ap.add_argument("--queue-depth", type=int, default=ros_qos.DEFAULT_HISTORY_DEPTH,
                    help="publisher history depth (default 10, as rosbag2)")
    ap.add_argument("--clock", action="store_true",
                    help="publish /clock from the log times (as ros2 bag play --clock), for nodes "
                         "with use_sim_time:=true")
    ap.add_argument("--linger", type=float, default=1.0, metavar="SECONDS",
                    help="at the end, wait up to this long for reliable subscribers to "
                         "acknowledge everything (default 1.0)")
    return ap.parse_args(list(argv))


def main(argv: Optional[Sequence[str]] = None) -> int:
    from clic_vacc_nodes.node_main import run_main

    argv = list(sys.argv if argv is None else argv)
    args = _parse_args(rclpy.utilities.remove_ros_args(argv)[1:])
    if args.rate < 0:
        print("replay: --rate must be >= 0", file=sys.stderr)
        return 2
    if not os.path.isfile(args.log):
        print(f"replay: no such file: {args.log}", file=sys.stderr)
        return 2

    def body(session) -> int:
        node = session.add(McapReplayer(args.log, rate=args.rate, topics=args.topics,
                                        queue_depth=args.queue_depth, clock=args.clock), spin=False)
        if args.wait_subscribers > 0:
            node.wait_for_subscribers(args.wait_subscribers)
        while node.context.ok():
            node.play()
            if not args.loop:
                break
        if node.context.ok():
            node.wait_for_acks(args.linger)
        print(f"replay: published {node.published} messages", flush=True)
        return 0

    return run_main("replay", argv, body, exit_if_threads_left=True)


if __name__ == "__main__":
    sys.exit(main())
