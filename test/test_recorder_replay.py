"""Recorder and replay nodes: QoS rules, in-process embedding, end to end.

Every test that talks ROS gets its own ROS_DOMAIN_ID (isolated_ros_env) and
its own rclpy Context, so it cannot see or disturb other tests' nodes.
"""
from __future__ import annotations

import math
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import yaml

import ros_helpers
from clic_vacc.logs.mcap_log import log_summary, read_log, read_rosbag2_metadata
from clic_vacc_nodes import ros_qos

pytestmark = pytest.mark.ros  # rclpy QoS, in-process nodes and recorder/replay processes

INFINITE = {"sec": 9223372036, "nsec": 854775807}
# Bound of a wait on a condition inside one process (a match, a delivery, the
# sim time): it only bounds how long a failure takes to show; a starved box
# takes seconds for what takes milliseconds on an idle one.
WAIT_S = 60


# ---------------------------------------------------------------------------
# QoS conversion and adaptation (no ROS graph needed)
# ---------------------------------------------------------------------------

def _profiles():
    from rclpy.duration import Duration
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                           ReliabilityPolicy, qos_profile_sensor_data, qos_profile_services_default,
                           qos_profile_system_default)

    return [
        QoSProfile(depth=10),
        qos_profile_sensor_data,
        qos_profile_services_default,
        qos_profile_system_default,
        QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                   durability=DurabilityPolicy.TRANSIENT_LOCAL),
        QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.BEST_EFFORT,
                   deadline=Duration(seconds=1, nanoseconds=5),
                   lifespan=Duration(nanoseconds=0x7FFF_FFFF_FFFF_FFFF),
                   liveliness=LivelinessPolicy.MANUAL_BY_TOPIC,
                   liveliness_lease_duration=Duration(seconds=3)),
    ]


def test_qos_dict_roundtrip():
    for qos in _profiles():
        d = ros_qos.qos_to_dict(qos)
        assert list(d) == ["history", "depth", "reliability", "durability", "deadline",
                           "lifespan", "liveliness", "liveliness_lease_duration",
                           "avoid_ros_namespace_conventions"]
        assert ros_qos.qos_from_dict(d) == qos
        assert ros_qos.qos_from_dict(yaml.safe_load(yaml.safe_dump(d))) == qos
    last = ros_qos.qos_to_dict(_profiles()[-1])
    assert last["history"] == "keep_all" and last["liveliness"] == "manual_by_topic"
    assert last["deadline"] == {"sec": 1, "nsec": 5}
    assert last["lifespan"] == INFINITE  # RMW_DURATION_INFINITE as rosbag2 writes it


def test_qos_from_dict_accepts_old_and_legacy_values():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy

    v8 = {"history": 3, "depth": 0, "reliability": 2, "durability": 1,
          "deadline": {"sec": 2147483647, "nsec": 4294967295},  # Fast DDS Foxy "infinity"
          "lifespan": {"sec": 0, "nsec": 0}, "liveliness": 1,
          "liveliness_lease_duration": INFINITE, "avoid_ros_namespace_conventions": False}
    q = ros_qos.qos_from_dict(v8)
    assert q.history == HistoryPolicy.UNKNOWN
    assert q.reliability == ReliabilityPolicy.BEST_EFFORT
    assert q.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert q.deadline.nanoseconds == 0x7FFF_FFFF_FFFF_FFFF


def test_recording_and_playback_qos_rules():
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                           qos_profile_sensor_data)

    reliable = QoSProfile(depth=10)
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    rq = ros_qos.recording_qos
    assert rq([reliable]).reliability == ReliabilityPolicy.RELIABLE
    assert rq([reliable, qos_profile_sensor_data]).reliability == ReliabilityPolicy.BEST_EFFORT
    assert rq([latched]).durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert rq([latched, reliable]).durability == DurabilityPolicy.VOLATILE
    assert rq([reliable], depth=123).depth == 123

    # publishers report history "unknown", depth 0: playback resets history
    offered = ros_qos.qos_to_dict(latched)
    offered.update(history="unknown", depth=0)
    pq = ros_qos.playback_qos([offered, offered])
    assert (pq.history, pq.depth) == (HistoryPolicy.KEEP_LAST, 10)
    assert pq.durability == DurabilityPolicy.TRANSIENT_LOCAL
    mixed = ros_qos.playback_qos([offered, ros_qos.qos_to_dict(qos_profile_sensor_data)])
    assert mixed.reliability == ReliabilityPolicy.RELIABLE
    assert mixed.durability == DurabilityPolicy.VOLATILE
    assert ros_qos.playback_qos([]).reliability == ReliabilityPolicy.RELIABLE


# ---------------------------------------------------------------------------
# ROS helpers
# ---------------------------------------------------------------------------

BPM = "/clic/bpm"          # best effort, sensor-data QoS
LAYOUT = "/clic/layout"    # reliable, transient_local (latched)


@pytest.fixture
def ros_context(isolated_ros_env):
    """A private rclpy Context in this test's domain (no signal handlers, so
    pytest keeps its own)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def _bpm_msg(i):
    from std_msgs.msg import Float64MultiArray

    return Float64MultiArray(data=[float(i), 1e-6 * i, -2.5])


def _layout_msg(i):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    msg = DiagnosticArray()
    msg.header.frame_id = "layout"
    msg.header.stamp.sec = i
    msg.status = [DiagnosticStatus(name=f"girder_{i}", hardware_id="g",
                                   values=[KeyValue(key="offset_um", value=str(10 * i))])]
    return msg


def _qos(kind, depth=10):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

    if kind == "bpm":
        return qos_profile_sensor_data
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


_wait = ros_helpers.wait_until


def _spin_until(executor, pred, timeout, what):
    return _wait(pred, timeout, what, step=lambda: executor.spin_once(timeout_sec=0.02))


def _recorder_matched(rec, *topics) -> bool:
    """An in-process McapRecorder's subscriptions to `topics` each know a publisher."""
    recs = [rec._recordings.get(t) for t in topics]
    return all(r is not None and r.subscription is not None and r.subscription.get_publisher_count() > 0
               for r in recs)


def _logged(path, topic=None) -> int:
    """Messages (on `topic`, default all) in a log a recorder is still writing:
    the chunks flushed so far (the recorder flushes at least every 0.5 s)."""
    if not path.exists():
        return 0
    try:
        return sum(1 for m in read_log(path) if topic is None or m.topic == topic)
    except Exception:  # noqa: BLE001 - not even the magic written yet
        return 0


def _publish_when_matched_both_ways(pub, msg, timeout, what):
    """Publish `msg` on a reliable volatile topic once our writer matched a
    reader, then wait for its acknowledgement: the reader has matched our
    writer too (discovery is two-sided; volatile data reaches only readers
    the writer knew when it was sent, and a reader takes data only from
    writers it knows)."""
    from rclpy.duration import Duration

    _wait(lambda: pub.get_subscription_count() > 0, timeout, what)
    pub.publish(msg)
    assert pub.wait_for_all_acked(Duration(seconds=timeout)), f"no acknowledgement from {what}"


# ---------------------------------------------------------------------------
# in-process: the recorder embedded in another program
# ---------------------------------------------------------------------------

def test_recorder_in_process_all_topics(tmp_path, ros_context):
    """McapRecorder(all_topics=True) in a program's own executor: discovers
    topics by polling, adapts QoS, records offered QoS and type hash."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray

    from clic_vacc_nodes.recorder import McapRecorder

    talker = rclpy.create_node("talker", context=ros_context)
    pub = talker.create_publisher(Float64MultiArray, BPM, _qos("bpm"))
    rec = McapRecorder(log_dir=str(tmp_path / "logs"), prefix="unit", all_topics=True,
                       exclude=["/rosout", "/parameter_events"], discovery_period_s=0.1,
                       context=ros_context)
    assert rec.path.startswith(str(tmp_path / "logs" / "unit_")) and rec.path.endswith(".mcap")
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(rec)
    executor.add_node(talker)
    try:
        _spin_until(executor, lambda: BPM in rec.recorded_topics, 10, "recorder to subscribe")
        _spin_until(executor, lambda: pub.get_subscription_count() > 0, 10, "match")
        # discovery is two-sided: the recorder's reader must know our writer too
        _spin_until(executor, lambda: _recorder_matched(rec, BPM), 10,
                    "the recorder's subscription to match the talker")
        for i in range(10):
            pub.publish(_bpm_msg(i))
            executor.spin_once(timeout_sec=0.01)
        _spin_until(executor, lambda: rec.message_count >= 10, 10, "10 messages recorded")
        assert set(rec.recorded_topics) == {BPM}  # excluded and hidden topics are not recorded
    finally:
        executor.shutdown()
        rec.destroy_node()  # closes the file
        info = talker.get_publishers_info_by_topic(BPM)
        talker.destroy_node()
    s = log_summary(rec.path)
    assert s.complete and s.topics[BPM].message_count == 10
    meta = s.topics[BPM].channel_metadata
    assert meta["topic_type_hash"] == str(info[0].topic_type_hash)
    offered = yaml.safe_load(meta["offered_qos_profiles"])
    assert len(offered) == 1
    assert offered[0]["reliability"] == "best_effort" and offered[0]["durability"] == "volatile"
    assert offered[0]["deadline"] == INFINITE  # as the RMW reports it for the publisher
    got = [m.data for m in read_log(rec.path)]
    assert [deserialize_message(d, Float64MultiArray) for d in got] == \
        [_bpm_msg(i) for i in range(10)]


def test_early_subscription_adapts_to_the_publishers(tmp_path, ros_context):
    """Topics with subscribers but no publisher are subscribed at once with the
    subscribers' QoS (reliable / transient_local here); a latched publisher
    that appears later is recorded with its offered QoS, and a best-effort
    publisher the early reliable subscription cannot hear makes the recorder
    resubscribe best effort."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64MultiArray

    from clic_vacc_nodes.recorder import McapRecorder

    reliable, latched_topic = "/early/reliable", "/early/latched"
    node = rclpy.create_node("listener", context=ros_context)
    node.create_subscription(Float64MultiArray, reliable, lambda m: None, 10)
    node.create_subscription(Float64MultiArray, latched_topic, lambda m: None, _qos("layout"))
    rec = McapRecorder(str(tmp_path / "early.mcap"), all_topics=True,
                       exclude=["/rosout", "/parameter_events"], context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(rec)
    executor.add_node(node)
    try:
        # subscribed at construction (no publisher yet), but no channel
        assert node.count_subscribers(reliable) == 2 and node.count_subscribers(latched_topic) == 2
        assert rec.recorded_topics == {}
        latched = node.create_publisher(Float64MultiArray, latched_topic, _qos("layout"))
        latched.publish(_bpm_msg(1))
        best_effort = node.create_publisher(Float64MultiArray, reliable, _qos("bpm"))
        _spin_until(executor, lambda: best_effort.get_subscription_count() >= 1, 10,
                    "the recorder to resubscribe best effort")
        for i in range(10):
            best_effort.publish(_bpm_msg(i))
        _spin_until(executor, lambda: rec.message_count >= 11, 10, "11 messages recorded")
    finally:
        executor.shutdown()
        rec.destroy_node()
        node.destroy_node()
    s = log_summary(rec.path)
    assert {t: i.message_count for t, i in s.topics.items()} == {reliable: 10, latched_topic: 1}
    offered = {t: yaml.safe_load(i.channel_metadata["offered_qos_profiles"]) for t, i in s.topics.items()}
    assert [(q["reliability"], q["durability"]) for q in offered[latched_topic]] == \
        [("reliable", "transient_local")]
    assert [q["reliability"] for q in offered[reliable]] == ["best_effort"]


# ---------------------------------------------------------------------------
# end to end: recorder and replay as processes
# ---------------------------------------------------------------------------

def _start(args, env, cwd):
    return subprocess.Popen([sys.executable, "-m", *args], env=env, cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _finish(proc, sig=None, timeout=120):  # a process's exit: tens of s on a starved box
    if sig is not None and proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        raise AssertionError(f"process did not exit; output:\n{out}")
    return out


@pytest.mark.timeout(600)  # two processes started one after the other (72 s at a load of 18)
def test_record_then_replay_end_to_end(tmp_path, isolated_ros_env, ros_context):
    """talker -> recorder process -> .mcap -> replay process -> listener.

    /clic/bpm is best effort (sensor-data QoS); /clic/layout is reliable and
    transient_local, and 3 of its messages are published *before* the
    recorder starts, so only the latched history brings them in.  The
    listener must get both sequences back byte for byte, in order.
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray

    n_bpm, n_layout_early, n_layout_late = 30, 3, 2
    log = tmp_path / "e2e.mcap"
    executor = SingleThreadedExecutor(context=ros_context)
    talker = rclpy.create_node("talker", context=ros_context)
    executor.add_node(talker)
    bpm_pub = talker.create_publisher(Float64MultiArray, BPM, _qos("bpm"))
    layout_pub = talker.create_publisher(DiagnosticArray, LAYOUT, _qos("layout"))
    for i in range(n_layout_early):
        layout_pub.publish(_layout_msg(i))

    rec = _start(["clic_vacc_nodes.recorder", "-o", str(log), "--topics", BPM, LAYOUT],
                 isolated_ros_env, tmp_path)
    try:
        _spin_until(executor, lambda: bpm_pub.get_subscription_count() > 0
                    and layout_pub.get_subscription_count() > 0, 120, "recorder subscriptions")
        # Discovery is two-sided: the recorder's readers must match our writers
        # too.  The latched history in the log shows its layout reader did; our
        # participant announced the BPM writer before the layout writer (in
        # order, reliably), so its BPM reader, which exists (matched above),
        # knows that writer as well.
        _wait(lambda: _logged(log, LAYOUT) >= n_layout_early, 120, "the latched layout history in the log")
        for i in range(n_bpm):
            bpm_pub.publish(_bpm_msg(i))
            if i == 10:
                for j in range(n_layout_late):
                    layout_pub.publish(_layout_msg(n_layout_early + j))
            time.sleep(0.005)  # a paced stream (best effort: a burst could overrun the reader's queue)
        _wait(lambda: _logged(log) >= n_bpm + n_layout_early + n_layout_late, 120,
              "every message in the log (flushed while the recorder runs)")
    finally:
        out = _finish(rec, signal.SIGINT)
    assert rec.returncode == 0, out
    executor.remove_node(talker)
    talker.destroy_node()  # its latched history must not reach the listener

    # the log: complete, every message in order, QoS and hash recorded
    s = log_summary(log)
    assert s.complete, out
    assert s.topics[BPM].message_count == n_bpm, out
    assert s.topics[LAYOUT].message_count == n_layout_early + n_layout_late, out
    recorded = {BPM: [], LAYOUT: []}
    for m in read_log(log):
        recorded[m.topic].append(m.data)
    assert [deserialize_message(d, Float64MultiArray) for d in recorded[BPM]] == \
        [_bpm_msg(i) for i in range(n_bpm)]
    assert [deserialize_message(d, DiagnosticArray) for d in recorded[LAYOUT]] == \
        [_layout_msg(i) for i in range(n_layout_early + n_layout_late)]
    offered = {t: yaml.safe_load(i.channel_metadata["offered_qos_profiles"])[0]
               for t, i in s.topics.items()}
    assert offered[BPM]["reliability"] == "best_effort"
    assert offered[LAYOUT]["reliability"] == "reliable"
    assert offered[LAYOUT]["durability"] == "transient_local"
    assert read_rosbag2_metadata(log)["message_count"] == n_bpm + n_layout_early + n_layout_late

    # replay into a listener with matching QoS
    listener = rclpy.create_node("listener", context=ros_context)
    executor.add_node(listener)
    heard = {BPM: [], LAYOUT: []}
    listener.create_subscription(Float64MultiArray, BPM, heard[BPM].append, _qos("bpm"), raw=True)
    listener.create_subscription(DiagnosticArray, LAYOUT, heard[LAYOUT].append,
                                 _qos("layout", depth=100), raw=True)
    # --loop: the replay sees its writers matched (--wait-subscribers), not whether our best-effort
    # reader has matched them on its side yet (discovery is two-sided); under load it may not have
    # by the first messages, which are then lost to it. A later pass arrives whole.
    rep = _start(["clic_vacc_nodes.replay", str(log), "--rate", "2", "--wait-subscribers", "120", "--loop"],
                 isolated_ros_env, tmp_path)
    try:
        _spin_until(executor, lambda: _has_run(heard[BPM], recorded[BPM])
                    and len(heard[LAYOUT]) >= n_layout_early + n_layout_late,
                    240, "a whole replayed pass")  # a process start: tens of s on a loaded box
        out = _finish(rep, signal.SIGINT)
    finally:
        if rep.poll() is None:
            _finish(rep, signal.SIGINT)
        executor.shutdown()
        listener.destroy_node()
    assert rep.returncode == 0, out
    # every BPM message heard is one of the log's, each pass in the log's order
    assert all(m in recorded[BPM] for m in heard[BPM])
    # reliable and transient_local: the first pass whole (the history), in order
    assert heard[LAYOUT][:n_layout_early + n_layout_late] == recorded[LAYOUT]


def _has_run(heard: list, recorded: list) -> bool:
    """Whether `recorded` occurs in `heard` as one unbroken run (a whole pass, in order)."""
    n = len(recorded)
    return any(heard[i:i + n] == recorded for i in range(len(heard) - n + 1))


@pytest.mark.timeout(600)  # two processes started one after the other (66 s at a load of 18)
def test_recorder_sigterm_all_and_truncated_replay(tmp_path, isolated_ros_env, ros_context):
    """--all recorder stopped by SIGTERM writes a complete file; the same log
    cut inside its last chunk still replays what is complete."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64MultiArray

    log_dir = tmp_path / "logs"
    executor = SingleThreadedExecutor(context=ros_context)
    talker = rclpy.create_node("talker", context=ros_context)
    executor.add_node(talker)
    pub = talker.create_publisher(Float64MultiArray, BPM, 10)  # reliable
    rec = _start(["clic_vacc_nodes.recorder", "--all", "--log-dir", str(log_dir),
                  "--chunk-size", "512", "--exclude", "/rosout", "/parameter_events"],
                 isolated_ros_env, tmp_path)
    try:
        _publish_when_matched_both_ways(pub, _bpm_msg(0), 120, "the recorder")
        for i in range(1, 40):
            pub.publish(_bpm_msg(i))
            time.sleep(0.002)  # a paced stream, as a machine publishes
        _wait(lambda: sum(_logged(p) for p in log_dir.glob("clic_vacc_*.mcap")) >= 40, 120,
              "40 messages in the log (flushed while the recorder runs)")
    finally:
        out = _finish(rec, signal.SIGTERM)
        executor.shutdown()
        talker.destroy_node()
    assert rec.returncode == 0, out
    logs = sorted(log_dir.glob("clic_vacc_*.mcap"))
    assert len(logs) == 1, out
    s = log_summary(logs[0])
    assert s.complete and set(s.topics) == {BPM} and s.message_count == 40, out
    assert s.chunk_count > 2

    # truncate inside the last chunk and replay as fast as possible
    from mcap.reader import make_reader

    with open(logs[0], "rb") as fh:
        last = make_reader(fh).get_summary().chunk_indexes[-1]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(logs[0].read_bytes()[:last.chunk_start_offset + last.chunk_length // 2])
    expected = [m.data for m in read_log(cut)]
    assert 0 < len(expected) < 40
    listener = rclpy.create_node("listener", context=ros_context)
    heard = []
    # rate 0 is a burst: deep queues on both sides (--queue-depth for replay)
    listener.create_subscription(Float64MultiArray, BPM, heard.append, 100, raw=True)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(listener)
    rep = _start(["clic_vacc_nodes.replay", str(cut), "--rate", "0", "--wait-subscribers", "120",
                  "--queue-depth", "100"],
                 isolated_ros_env, tmp_path)
    try:
        _spin_until(executor, lambda: len(heard) >= len(expected), 120, "replay of truncated log")
        out = _finish(rep)
    finally:
        if rep.poll() is None:
            _finish(rep, signal.SIGINT)
        executor.shutdown()
        listener.destroy_node()
    assert rep.returncode == 0, out
    assert heard == expected


def test_default_log_path(tmp_path):
    import datetime

    from clic_vacc_nodes.recorder import default_log_path

    now = datetime.datetime(2031, 2, 3, 4, 5, 6)
    first = default_log_path(str(tmp_path), "clic_vacc", now)
    assert first == str(tmp_path / "clic_vacc_20310203_040506.mcap")
    open(first, "w").close()
    assert default_log_path(str(tmp_path), "clic_vacc", now) == \
        str(tmp_path / "clic_vacc_20310203_040506_1.mcap")


# ---------------------------------------------------------------------------
# publishers that appear after the recorder started
# ---------------------------------------------------------------------------

LATE_CMD = "/late/corrector/setpoint"   # the machine subscribes before anyone publishes
LATE_STATE = "/late/machine/state"      # latched, published by the machine
LATE_PROGRESS = "/late/progress"        # nobody but the recorder subscribes
N_LATE = 100                            # commands, published at 200 Hz
# Reliable keep_last queues on the test's own stand-ins (the corrector's writer, the machine's
# reader): deep enough for every command, so a starved process loses none to a full queue and
# only discovery decides what reaches the recorder.
LATE_QUEUE_DEPTH = 10000


# The corrector, a process of its own (discovery between processes, as in a
# real run): waits for the machine's latched state, publishes N_LATE commands
# at 200 Hz at once (and goes on until its writer has matched both readers,
# the machine's and the recorder's, then 10 more), prints the index of the
# first command sent once matched, then opens a topic nobody else listens to,
# waits for the recorder to match it, prints how long that took and
# publishes 20 messages.
_LATE_CORRECTOR = textwrap.dedent("""\
    import sys, time
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray, String
    cmd_topic, state_topic, progress_topic, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    command_qos = QoSProfile(depth=int(sys.argv[5]), reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    rclpy.init()
    node = rclpy.create_node("corrector")
    state = []
    node.create_subscription(String, state_topic, state.append, latched)
    cmd = node.create_publisher(Float64MultiArray, cmd_topic, command_qos)
    deadline = time.monotonic() + 30
    while not state:
        if time.monotonic() > deadline:
            sys.exit("no machine state")
        rclpy.spin_once(node, timeout_sec=0.01)
    print(f"t0 {time.time():.6f}", flush=True)
    sent, matched_at = 0, None
    deadline = time.monotonic() + 120
    while sent < n or matched_at is None or sent < matched_at + 10:
        if matched_at is None and cmd.get_subscription_count() >= 2:
            matched_at = sent  # this command and all later ones go to the recorder too
        if time.monotonic() > deadline:
            sys.exit("the recorder never matched " + cmd_topic)
        cmd.publish(Float64MultiArray(data=[float(sent), time.time()]))
        sent += 1
        time.sleep(0.005)  # the scenario: a corrector's 200 Hz
    print(f"sent {sent} matched_at {matched_at}", flush=True)
    progress = node.create_publisher(String, progress_topic, command_qos)
    t0 = time.monotonic()
    while progress.get_subscription_count() < 1:  # what is measured: polled finely
        if time.monotonic() - t0 > 120:
            sys.exit("the recorder never matched " + progress_topic)
        time.sleep(0.001)
    print(f"window_ms {(time.monotonic() - t0) * 1e3:.1f}", flush=True)
    for i in range(20):
        progress.publish(String(data=str(i)))
        time.sleep(0.005)  # the scenario: 200 Hz
    for pub in (cmd, progress):  # reliable delivery before the writers go away
        if not pub.wait_for_all_acked(Duration(seconds=20)):
            sys.exit("not acknowledged: " + pub.topic_name)
    node.destroy_node()
    rclpy.shutdown()
""")


def _late_publisher_run(tmp_path, env, embedded: bool):
    """The situation of issue 8 item 5 (setpoints missed at the start of a
    run): a "machine" subscribes to a command topic and publishes a latched
    state; the recorder is running (in the machine's process, as in linac_sim
    with log_dir, or as the installed executable); then the corrector process
    (_LATE_CORRECTOR) joins.  Returns (commands recorded, progress messages
    recorded, ms from creating the progress publisher to the recorder
    matching it, commands the machine received, seconds from the first
    command sent to the first one recorded, recorder output, commands sent,
    index of the first command sent after the corrector's writer matched
    the recorder)."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray, String

    from clic_vacc_nodes.recorder import McapRecorder
    from test_linac_sim_node import Listener

    command_qos = QoSProfile(depth=LATE_QUEUE_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    log = tmp_path / "late.mcap"
    machine = Listener(int(env["ROS_DOMAIN_ID"]), "machine")
    proc = embedded_rec = None
    out = ""
    try:
        machine.subscribe(LATE_CMD, Float64MultiArray, command_qos, keep=LATE_QUEUE_DEPTH)
        machine.publisher(LATE_STATE, String, latched).publish(String(data="ready"))
        exclude = ["/rosout", "/parameter_events"]
        if embedded:  # same process and context (one DDS participant), default settings
            embedded_rec = McapRecorder(str(log), all_topics=True, exclude=exclude,
                                        context=machine.context)
            machine.executor.add_node(embedded_rec)
        else:
            proc = subprocess.Popen([str(ros_helpers.ros2_run_path("recorder")), "-o", str(log),
                                     "--all", "--exclude", *exclude],
                                    env=env, cwd=tmp_path, stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True)
        # the recorder runs its discovery: it has subscribed to the machine's state
        _wait(lambda: machine.node.count_subscribers(LATE_STATE) >= 1, 120, "the recorder")
        corrector = subprocess.run(
            [sys.executable, "-c", _LATE_CORRECTOR, LATE_CMD, LATE_STATE, LATE_PROGRESS, str(N_LATE),
             str(LATE_QUEUE_DEPTH)],
            env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
        assert corrector.returncode == 0, corrector.stderr
        window_ms = float(corrector.stdout.split("window_ms")[1].split()[0])
        t0 = float(corrector.stdout.split("t0")[1].split()[0])
        sent = int(corrector.stdout.split("sent")[1].split()[0])
        matched_at = int(corrector.stdout.split("matched_at")[1].split()[0])
        # reliable: every command reaches the machine (the corrector waited for the acknowledgements)
        heard = machine.wait_for(lambda: (lambda h: h if len(h) >= sent else None)(
            [int(m.data[0]) for m in machine.snapshot(LATE_CMD)]), 30, f"the {sent} commands at the machine")
    finally:
        if proc is not None:
            out = _finish(proc, signal.SIGINT)
            assert proc.returncode == 0, out
        if embedded_rec is not None:
            machine.executor.remove_node(embedded_rec)
            embedded_rec.destroy_node()
        machine.close()
    recorded = {LATE_CMD: [], LATE_PROGRESS: []}
    for m in read_log(log, topics=list(recorded)):
        recorded[m.topic].append(m.data)
    commands = [deserialize_message(d, Float64MultiArray).data for d in recorded[LATE_CMD]]
    progress = [int(deserialize_message(d, String).data) for d in recorded[LATE_PROGRESS]]
    late_s = commands[0][1] - t0 if commands else math.inf
    return [int(c[0]) for c in commands], progress, window_ms, heard, late_s, out, sent, matched_at


@pytest.mark.timeout(600)  # the corrector's process (and the recorder's): each start tens of s on a busy box
def test_embedded_recorder_records_a_late_publisher_from_its_first_message(tmp_path, isolated_ros_env):
    """Recorder in the machine's process (linac_sim with log_dir): it
    subscribed to the command topic as soon as the machine did, so the
    corrector matches both in the same discovery exchange and the log has
    every command the machine received.  Without the early subscription
    this failed: 19-20 of the 100 missing with the former 0.5 s polling, up to
    12 with 0.1 s polling alone.  How long a new topic takes to be matched is
    printed here and measured by bench/late_publisher.py."""
    commands, progress, window_ms, heard, _, _, sent, _ = _late_publisher_run(
        tmp_path, isolated_ros_env, embedded=True)
    assert heard == list(range(sent)), heard  # the scenario itself worked
    assert commands == heard, (
        f"{len(heard) - len(commands)} of the {len(heard)} commands the machine received are "
        f"missing; first recorded: {commands[:1]}, first received {heard[:1]}")
    print(f"embedded recorder: all {len(commands)} commands; a topic without other subscribers "
          f"matched {window_ms:.0f} ms after its publisher was created")
    assert progress == list(range(20))


@pytest.mark.timeout(600)  # the corrector's process (and the recorder's): each start tens of s on a busy box
def test_recorder_process_late_publisher_window(tmp_path, isolated_ros_env):
    """Recorder as its own process: its DDS participant discovers the new
    corrector independently of the machine's, so the first commands can go out
    before the corrector has matched the recorder (volatile data sent before a
    reader matches never reaches it).  That window is the discovery race
    only: the log has every command from the first one recorded on, at the
    latest from the first one the corrector sent once its writer had matched
    the recorder; a topic nobody else subscribes to is fully recorded from
    its match on.  How long the window lasts depends on the CPU the processes
    get (0 in 11 of 12 runs on an idle box, 0.24 s once; a topic without
    other subscribers matched in 11-100 ms): printed here, measured by
    bench/late_publisher.py."""
    commands, progress, window_ms, heard, late_s, out, sent, matched_at = _late_publisher_run(
        tmp_path, isolated_ros_env, embedded=False)
    assert heard == list(range(sent)), heard  # the scenario itself worked
    assert commands and commands == list(range(commands[0], sent)), out
    assert commands[0] <= matched_at, (commands[:1], matched_at, out)
    print(f"recorder process: first command recorded {commands[0]} of {sent} (the writer matched the recorder "
          f"at {matched_at}), sent {late_s:.3f} s after the first; a topic without other subscribers matched "
          f"{window_ms:.0f} ms after its publisher")
    assert progress == list(range(20)), out


def test_sim_time_record_and_replay_with_clock(tmp_path, ros_context):
    """use_sim_time: the recorder logs each message at the machine time of
    /clock (rosgraph_msgs/Clock, as linac_sim publishes it); replay --clock
    publishes /clock from those log times (as ros2 bag play --clock), and a
    use_sim_time node follows it."""
    import threading

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64MultiArray
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock

    from clic_vacc_nodes import conversions as cv
    from clic_vacc_nodes.recorder import McapRecorder
    from clic_vacc_nodes.replay import McapReplayer

    sim = [Parameter("use_sim_time", value=True)]
    talker = rclpy.create_node("talker", context=ros_context)
    clock_pub = talker.create_publisher(Clock, "/clock", cv.CLOCK_QOS)
    pub = talker.create_publisher(Float64MultiArray, BPM, _qos("bpm"))
    path = str(tmp_path / "sim.mcap")
    rec = McapRecorder(path, topics=[BPM, "/clock"], context=ros_context, parameter_overrides=sim)
    executor = SingleThreadedExecutor(context=ros_context)
    for n in (rec, talker):
        executor.add_node(n)
    times = cv.MachineTime(50.0)
    try:
        _spin_until(executor, lambda: pub.get_subscription_count() > 0 and
                    clock_pub.get_subscription_count() >= 2, WAIT_S, "match")  # recorder + its time source
        # and the other way round (discovery is two-sided): the recorder's readers and its time source
        _spin_until(executor, lambda: _recorder_matched(rec, BPM, "/clock")
                    and rec._time_source._clock_sub.get_publisher_count() > 0, WAIT_S,
                    "the recorder's subscriptions to match the talker")
        for pid in range(1, 6):
            clock_pub.publish(cv.clock_message(times.ns(pid)))
            _spin_until(executor, lambda: rec.get_clock().now().nanoseconds == times.ns(pid), WAIT_S, "sim time")
            pub.publish(_bpm_msg(pid))
            _spin_until(executor, lambda: rec.message_count >= 2 * pid, WAIT_S, "recorded")
    finally:
        executor.shutdown()
        rec.destroy_node()
    logged = [(m.topic, m.log_time_ns) for m in read_log(path)]
    assert [t for topic, t in logged if topic == BPM] == [times.ns(p) for p in range(1, 6)]  # 20 ms apart

    # replay --clock: /clock from the log times, the recorded /clock not replayed
    follower = rclpy.create_node("follower", context=ros_context, parameter_overrides=sim)
    seen, clocks = [], []
    follower.create_subscription(Float64MultiArray, BPM, lambda m: seen.append(m.data[0]), _qos("bpm", depth=100))
    follower.create_subscription(Clock, "/clock", lambda m: clocks.append(
        m.clock.sec * 1_000_000_000 + m.clock.nanosec), cv.CLOCK_QOS)
    player = McapReplayer(path, rate=1.0, clock=True, context=ros_context)
    assert player.replay_topics == [BPM]
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(follower)
    try:
        _spin_until(executor, lambda: player.wait_for_subscribers(0.1), WAIT_S, "replay subscribers")
        threading.Thread(target=player.play, daemon=True).start()
        _spin_until(executor, lambda: len(seen) == 5 and len(clocks) == 5, WAIT_S, "replayed messages")
        _spin_until(executor, lambda: follower.get_clock().now().nanoseconds == times.ns(5), WAIT_S,
                    "the follower on the replayed time")
    finally:
        executor.shutdown()
        player.destroy_node()
        follower.destroy_node()
        talker.destroy_node()
    assert clocks == [times.ns(p) for p in range(1, 6)] and seen == [1.0, 2.0, 3.0, 4.0, 5.0]
