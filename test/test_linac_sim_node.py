"""linac_sim as a separate process, seen through its topics (msg_docs/topics.md).

One machine process serves the module: a short linac (machine A with
final_energy 20 GeV, ~150 m, 79 BPMs, 44 correctors) at 100 Hz with
latency_pulses = 3. The test node joins after the machine has started, so
layout / configuration / readback arrive only through transient_local.

Checked: late-joiner layout + config; BPM messages with monotonic pulse ids
and state tags; a setpoint takes effect exactly latency_pulses after the
next pulse (revision bump, readings change, readback echoes the values);
named partial updates; condition changes tagged; bad inputs each rejected
with a reason on /diagnostics while the state stays and the pulses go on;
clean SIGINT shutdown.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import yaml

import ros_helpers

import rclpy  # noqa: E402 - pinned in requirements.txt: missing is a broken venv, not a skip
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.signals import SignalHandlerOptions  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray, String  # noqa: E402

from clic_vacc_nodes import conversions as cv  # noqa: E402

# Starts linac_sim (and dw_corrector) processes.  600 s: the module's machine
# (its first pulse, then the late joiner's, each waited for up to
# FIRST_PULSE_TIMEOUT_S) counts against the first test that uses it, and
# several tests start machines of their own.
pytestmark = [pytest.mark.ros, pytest.mark.timeout(600)]

RATE_HZ = 100.0
LATENCY = 3
SEED = 1
PROFILE_EVERY = 10
SHORT_FINAL_ENERGY = 20e9  # eV: ~150 m of machine A
# Machines on a freshly leased domain have nobody to find: they look at the
# graph briefly instead of the default 3 s (the refusal test uses the default).
QUICK_START = {"startup_check_s": 0.2}
# A machine's first pulse: 97 s (9 s of CPU) at a load of 17 on 2 cores, and more
# than 120 s at a load of 18 with two CPU-bound processes beside the tests.
FIRST_PULSE_TIMEOUT_S = 300
# Floor of every Listener.wait_for timeout: a timeout only bounds how long a
# failure takes to show, and on a loaded box a delivery can take seconds.
MIN_WAIT_S = 30.0
# A clean stop after SIGINT (rclpy shutdown, the log closed): seconds on an idle box, tens of
# seconds at a load of 18; SIGKILL (exit -9, a failed test) only after this.
STOP_TIMEOUT_S = 120.0


# --------------------------------------------------------------- helpers
def write_short_machine(directory: Path, final_energy: float = SHORT_FINAL_ENERGY) -> Path:
    """Machine A with a lower final energy (a short linac), as a YAML file."""
    from clic_vacc.engine.config import MACHINE_DIR

    with open(os.path.join(MACHINE_DIR, "A.yaml"), encoding="utf-8") as fh:
        doc = yaml.safe_load(fh)
    doc["machine"] = "A-short"
    doc["parameters"]["final_energy"]["value"] = float(final_energy)
    path = Path(directory) / "machine_short.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def node_command(exe: str, params: dict, allow_module_fallback: bool = True,
                 params_file: Path | None = None) -> list[str]:
    """`ros2 run clic_vacc <exe> --ros-args [--params-file F] -p ...` resolved
    like ros2 run (the colcon install); without an install,
    `python -m clic_vacc_nodes.<exe>` if allowed, else the test fails with
    the reason (a broken install must not look green)."""
    try:
        cmd = [str(ros_helpers.ros2_run_path(exe))]
    except ros_helpers.Ros2RunError as exc:
        if not allow_module_fallback:
            pytest.fail(f"cannot resolve `ros2 run clic_vacc {exe}`: {exc}")
        cmd = [sys.executable, "-m", f"clic_vacc_nodes.{exe}"]
    args = ["--ros-args"] + (["--params-file", str(params_file)] if params_file else [])
    for k, v in params.items():
        args += ["-p", f"{k}:={v}"]
    return cmd + args


class Listener:
    """A test-side ROS node in its own context, spun in a background thread."""

    def __init__(self, domain_id: int, name: str = "test_listener"):
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.cond = threading.Condition()
        self.msgs: dict[str, list] = defaultdict(list)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        try:
            self.executor.spin()
        except Exception:  # noqa: BLE001 - context shut down at close()
            pass

    def subscribe(self, topic, msg_type, qos, keep: int = 5000):
        def cb(msg, _topic=topic):
            with self.cond:
                lst = self.msgs[_topic]
                lst.append(msg)
                del lst[:-keep]
                self.cond.notify_all()
        self.node.create_subscription(msg_type, topic, cb, qos)

    def publisher(self, topic, msg_type, qos):
        return self.node.create_publisher(msg_type, topic, qos)

    def wait_for(self, predicate, timeout: float, what: str):
        timeout = max(timeout, MIN_WAIT_S)
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                out = predicate()
                if out:
                    return out
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
                self.cond.wait(min(left, 0.1))

    def wait_subscribers(self, pub, timeout: float = 30.0):
        ros_helpers.wait_until(lambda: pub.get_subscription_count() > 0, timeout,
                               f"a subscriber on {pub.topic_name}")  # the graph has no event to wait on

    def latest(self, topic):
        with self.cond:
            return self.msgs[topic][-1] if self.msgs[topic] else None

    def snapshot(self, topic):
        with self.cond:
            return list(self.msgs[topic])

    def clear(self, *topics):
        """Forget the messages received so far (of `topics`, default all)."""
        with self.cond:
            for t in topics or list(self.msgs):
                self.msgs[t].clear()

    def close(self):
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._thread.join(timeout=2.0)


def start_process(cmd, env, cwd, log_name):
    log = open(Path(cwd) / log_name, "w")
    proc = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=log, stderr=subprocess.STDOUT)
    proc.log_path = Path(cwd) / log_name  # type: ignore[attr-defined]
    proc.log_file = log  # type: ignore[attr-defined]
    return proc


def stop_process(proc, timeout: float = STOP_TIMEOUT_S) -> int:
    from clic_vacc_nodes.node_processes import stop_process as stop

    rc = stop(proc, timeout)
    proc.log_file.close()
    return rc


def bpm_frames(listener, topic):
    return [cv.decode_bpm(m) for m in listener.snapshot(topic)]


ALL_MACHINE_TOPICS = [
    (cv.TOPIC_LAYOUT, String, cv.LATCHED_QOS), (cv.TOPIC_MACHINE_CONFIG, String, cv.LATCHED_QOS),
    (cv.TOPIC_READBACK, Float64MultiArray, cv.LATCHED_QOS),
    (cv.TOPIC_BPM_X, Float64MultiArray, cv.STREAM_SUB_QOS),
    (cv.TOPIC_BPM_Y, Float64MultiArray, cv.STREAM_SUB_QOS),
    (cv.TOPIC_TRUTH_EMITTANCE, Float64MultiArray, cv.STREAM_SUB_QOS),
    (cv.TOPIC_TRUTH_PROFILE, Float64MultiArray, cv.STREAM_SUB_QOS),
    (cv.TOPIC_DIAGNOSTICS, DiagnosticArray, cv.DIAGNOSTICS_QOS),
    (cv.TOPIC_CLOCK, Clock, cv.CLOCK_QOS),
    (cv.TOPIC_REQUEST_ACK, String, cv.ACK_QOS),
]
CORRECTION_TOPICS = [(cv.TOPIC_SUMMARY, String, cv.LATCHED_QOS), (cv.TOPIC_PROGRESS, String, cv.PROGRESS_QOS)]


def add_request_publishers(listener):
    """listener.pubs: one publisher per machine request topic, matched."""
    listener.pubs = {
        "x": listener.publisher(cv.TOPIC_SETPOINT_X, Float64MultiArray, cv.COMMAND_QOS),
        "y": listener.publisher(cv.TOPIC_SETPOINT_Y, Float64MultiArray, cv.COMMAND_QOS),
        "named": listener.publisher(cv.TOPIC_SETPOINT_NAMED, JointState, cv.COMMAND_QOS),
        "population": listener.publisher(cv.TOPIC_POPULATION, Float64, cv.COMMAND_QOS),
        "delta": listener.publisher(cv.TOPIC_ENERGY_OFFSET, Float64, cv.COMMAND_QOS),
        "mode": listener.publisher(cv.TOPIC_ENERGY_OFFSET_MODE, String, cv.COMMAND_QOS),
        "quad": listener.publisher(cv.TOPIC_QUAD_SCALING, Float64MultiArray, cv.COMMAND_QOS),
    }
    for pub in listener.pubs.values():
        listener.wait_subscribers(pub)


@contextlib.contextmanager
def running_machine(tmp: Path, params: dict, listen=(), name: str = "test_listener", keep: int = 5000,
                    late_join: bool = False, allow_module_fallback: bool = True, log_name: str = "linac_sim.log"):
    """A linac_sim process (started like `ros2 run`) on a leased ROS domain
    and a test Listener subscribed to `listen` (+ /clic/bpm/y), once the
    machine pulses. late_join: the listener joins only after the machine
    has pulsed, so latched topics must come through transient_local.

    Yields a dict (proc, listener, env, domain_id, tmp, expected_rc); at the end
    stops the machine with SIGINT and asserts a clean exit (expected_rc, 0 unless
    the test killed it; no traceback)."""
    with ros_helpers.DomainLease() as domain_id:
        env = ros_helpers.base_env()
        env["ROS_DOMAIN_ID"] = str(domain_id)
        env["ROS_LOG_DIR"] = str(tmp / "ros_log")
        proc = start_process(node_command("linac_sim", QUICK_START | params, allow_module_fallback), env, tmp,
                             log_name)
        listener = run = None
        ended_by_an_error = True
        try:
            if late_join:
                probe = Listener(domain_id, "probe")
                probe.subscribe(cv.TOPIC_BPM_X, Float64MultiArray, cv.STREAM_SUB_QOS)
                try:
                    probe.wait_for(lambda: probe.latest(cv.TOPIC_BPM_X), FIRST_PULSE_TIMEOUT_S,
                                   f"the first BPM pulse (log: {proc.log_path})")
                finally:
                    probe.close()
                # the machine publishes its latched topics before its first pulse: from
                # here on only transient_local brings them to a new node
            listener = Listener(domain_id, name)
            topics = list(listen)
            if not any(t == cv.TOPIC_BPM_Y for t, _, _ in topics):
                topics.append((cv.TOPIC_BPM_Y, Float64MultiArray, cv.STREAM_SUB_QOS))
            for topic, typ, qos in topics:
                listener.subscribe(topic, typ, qos, keep=keep)
            listener.wait_for(lambda: listener.latest(cv.TOPIC_BPM_Y), FIRST_PULSE_TIMEOUT_S,
                              f"the machine's first pulse (log: {proc.log_path})")
            run = dict(proc=proc, listener=listener, env=env, domain_id=domain_id, tmp=tmp, expected_rc=0)
            yield run  # a test that kills the machine itself sets run["expected_rc"]
            ended_by_an_error = False
        finally:
            if listener is not None:
                listener.close()
            rc = stop_process(proc)
            log = proc.log_path.read_text()
            # after an error (a wait that timed out, a failed check in the with block) that
            # error says what went wrong; the machine stopped by force is its consequence
            if not ended_by_an_error:
                assert rc == run["expected_rc"], f"linac_sim exit {rc}\n{log[-3000:]}"
                assert not ros_helpers.has_traceback(log), log[-3000:]


# --------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def machine_run(tmp_path_factory):
    """A running linac_sim and a late-joining listener subscribed to everything."""
    tmp = tmp_path_factory.mktemp("linac_sim_node")
    machine_yaml = write_short_machine(tmp)
    params = dict(machine=str(machine_yaml), seed=SEED, rate_hz=RATE_HZ, latency_pulses=LATENCY,
                  truth_profile_every=PROFILE_EVERY)
    with running_machine(tmp, params, ALL_MACHINE_TOPICS + CORRECTION_TOPICS, late_join=True) as run:
        listener = run["listener"]
        add_request_publishers(listener)
        listener.wait_for(lambda: len(listener.snapshot(cv.TOPIC_BPM_Y)) > 5, 30, "BPM pulses")
        # /diagnostics is volatile: make sure it is matched (1 Hz status) before any test
        listener.wait_for(lambda: listener.snapshot(cv.TOPIC_DIAGNOSTICS), 30, "the machine's status")
        yield run | dict(machine_yaml=machine_yaml)


@pytest.fixture(scope="module")
def layout(machine_run):
    lis = machine_run["listener"]
    msg = lis.wait_for(lambda: lis.latest(cv.TOPIC_LAYOUT), 10, "/clic/layout (transient_local)")
    return json.loads(msg.data)


def _readback(lis):
    return cv.decode_readback(lis.wait_for(lambda: lis.latest(cv.TOPIC_READBACK), 10, "readback"))


def _wait_readback_rev(lis, rev, timeout=10.0):
    return lis.wait_for(lambda: (lambda r: r if r[0] >= rev else None)(
        cv.decode_readback(lis.latest(cv.TOPIC_READBACK))), timeout, f"readback revision {rev}")


def _last_frame(lis, topic=cv.TOPIC_BPM_Y):
    return cv.decode_bpm(lis.wait_for(lambda: lis.latest(topic), 10, topic))


def _wait_pulses(lis, n, topic=cv.TOPIC_BPM_Y):
    start = _last_frame(lis, topic).pulse_id
    lis.wait_for(lambda: cv.decode_bpm(lis.latest(topic)).pulse_id >= start + n, 10 + n / RATE_HZ * 3,
                 f"{n} more pulses")


# ------------------------------------------------------------------ tests
def test_help_exits_zero_without_ros(tmp_path):
    env = ros_helpers.base_env()
    env["ROS_DOMAIN_ID"] = "0"  # never joins: --help must not start ROS
    proc = subprocess.run([sys.executable, "-m", "clic_vacc_nodes.linac_sim", "--help"], env=env,
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "usage" in proc.stdout.lower()
    for name in ("machine", "seed", "latency_pulses", "rate_hz", "log_dir", "max_pulses"):
        assert name in proc.stdout


def test_late_joiner_gets_layout_and_config(machine_run, layout):
    from clic_vacc.engine.config import parse_machine_document
    from clic_vacc.control.design_model import DesignModel
    from clic_vacc.engine.machine import Machine

    lis = machine_run["listener"]
    ref = Machine(str(machine_run["machine_yaml"]), seed=None)
    assert layout["bpm_names"] == ref.bpm_names()
    assert layout["corrector_names"] == ref.corrector_names()
    np.testing.assert_allclose(layout["bpm_s"], ref.lattice.bpm_s)
    np.testing.assert_allclose(layout["corrector_energy"], ref.lattice.quad_energy)
    assert set(layout["corrector_chain"]) == {"F", "D"}
    assert layout["latency_pulses"] == LATENCY
    assert layout["corrector_limit"] == ref.cfg.corrector_limit
    assert layout["nominal_bunch_population"] == ref.cfg.bunch_population
    assert layout["bpm_resolution"] == ref.cfg.bpm_resolution
    assert layout["state_fields"] == list(cv.STATE_FIELDS)

    text = lis.wait_for(lambda: lis.latest(cv.TOPIC_MACHINE_CONFIG), 10, "/clic/machine_config").data
    doc = yaml.safe_load(text)
    assert set(doc) <= {"machine", "description", "parameters"}
    assert not any("misalign" in k or k == "seed" for k in doc["parameters"])
    model = DesignModel(parse_machine_document(doc))
    assert model.lattice.n_bpms == len(layout["bpm_names"])
    np.testing.assert_allclose(model.lattice.quad_s, layout["corrector_s"])


def test_bpm_stream_ids_and_state_tags(machine_run, layout):
    lis = machine_run["listener"]
    n = len(layout["bpm_names"])
    _wait_pulses(lis, 20)
    for topic in (cv.TOPIC_BPM_X, cv.TOPIC_BPM_Y):
        msgs = lis.snapshot(topic)[-40:]
        assert msgs[-1].layout.dim[0].label == "state+bpm"
        assert msgs[-1].layout.dim[0].size == cv.N_STATE + n
        frames = [cv.decode_bpm(m, n) for m in msgs]
        ids = [f.pulse_id for f in frames]
        assert all(b > a for a, b in zip(ids, ids[1:])), ids
        stamps = [f.stamp_ns for f in frames]
        assert all(b >= a for a, b in zip(stamps, stamps[1:]))
        # never faster than asked for (slower only on a box too busy for the rate: see below)
        dt = (stamps[-1] - stamps[0]) * 1e-9 / (ids[-1] - ids[0])
        assert 0.5 / RATE_HZ < dt, dt
        for f in frames:
            assert f.readings.shape == (n,)
            assert np.all(np.isfinite(f.readings))
            assert abs(f.readings).max() < 1e-3
    # the pulse slots are those of the rate asked for: each one pulsed or counted missed
    slots, seconds = lis.wait_for(lambda: _slots(lis, RATE_HZ, first=1), 30, "three statuses")
    _assert_slot_rate(slots, seconds, RATE_HZ)
    # x and y of the same pulse carry the same id, stamp and state
    xs = {f.pulse_id: f for f in bpm_frames(lis, cv.TOPIC_BPM_X)}
    common = [f for f in bpm_frames(lis, cv.TOPIC_BPM_Y) if f.pulse_id in xs]
    assert len(common) > 10
    for f in common:
        assert xs[f.pulse_id].state == f.state and xs[f.pulse_id].stamp_ns == f.stamp_ns


def _slots(lis, rate_hz, first=0):
    """(pulse slots, seconds) between the `first` and the newest of the
    machine's periodic statuses since `rate_hz` was requested (at least two):
    pulses made plus slots the machine counted as missed; None before."""
    statuses = [(a.header.stamp.sec + 1e-9 * a.header.stamp.nanosec, {v.key: v.value for v in st.values})
                for a in lis.snapshot(cv.TOPIC_DIAGNOSTICS) for st in a.status
                if st.name == "linac_sim/machine" and st.message == "running"]
    at_rate = []  # the newest statuses, back to the last rate change
    for t, kv in reversed(statuses):
        if float(kv["rate_hz_requested"]) != rate_hz:
            break
        at_rate.insert(0, (t, kv))
    statuses = at_rate[first:]
    if len(statuses) < 2:
        return None
    (t0, a), (t1, b) = statuses[0], statuses[-1]
    return (int(b["pulse_id"]) - int(a["pulse_id"]) + int(b["missed_pulses"]) - int(a["missed_pulses"]),
            t1 - t0)


def _assert_slot_rate(slots, seconds, rate_hz):
    """The machine's slots follow `rate_hz`: up to MAX_LAG_S of slots may be
    waiting to be caught up at either status, and a status is stamped when
    it is sent (rounding: one slot each)."""
    from clic_vacc_nodes.linac_sim import MAX_LAG_S

    assert abs(slots - rate_hz * seconds) <= 2 * MAX_LAG_S * rate_hz + 2, (slots, seconds, rate_hz)


def test_truth_topics(machine_run, layout):
    lis = machine_run["listener"]
    n = len(layout["bpm_names"])
    _wait_pulses(lis, 2 * PROFILE_EVERY + 2)
    em = [cv.from_float_array(m.data) for m in lis.snapshot(cv.TOPIC_TRUTH_EMITTANCE)[-20:]]
    assert all(e.size == 3 and e[1] > 0 and e[2] > 0 for e in em)
    ids = [int(e[0]) for e in em]
    assert all(b > a for a, b in zip(ids, ids[1:]))
    prof = [cv.from_float_array(m.data) for m in lis.snapshot(cv.TOPIC_TRUTH_PROFILE)]
    assert prof, "no emittance profile"
    assert all(p.size == 1 + 2 * n and int(p[0]) % PROFILE_EVERY == 0 for p in prof)
    # the profile's last BPM is the final emittance of that pulse (eps_y first, then eps_x)
    by_id = {int(e[0]): e for e in (cv.from_float_array(m.data) for m in lis.snapshot(cv.TOPIC_TRUTH_EMITTANCE))}
    p = next(p for p in reversed(prof) if int(p[0]) in by_id)
    e = by_id[int(p[0])]
    assert p[n] == pytest.approx(e[2], rel=0.05) and p[2 * n] == pytest.approx(e[1], rel=0.05)


def _acks(lis):
    """Every acknowledgement (/clic/request_ack JSON) received, oldest first."""
    return [json.loads(m.data) for m in lis.snapshot(cv.TOPIC_REQUEST_ACK)]


def _accepted(lis, topic, after_count):
    """The acceptances of requests on `topic` beyond the first after_count."""
    return [a for a in _acks(lis) if a["accepted"] and a["topic"] == topic][after_count:]


def test_machine_time_of_pulse_n_is_n_over_the_rate():
    """Pulse n at n / rate_hz s; a rate change continues from the last pulse's
    time; at rate 0 (free running) the CLIC 50 Hz period per pulse."""
    t = cv.MachineTime(100.0)
    assert [t.ns(n) for n in (0, 1, 250)] == [0, 10_000_000, 2_500_000_000]
    t.set_rate(0.0, 250)  # free running from pulse 251 on
    assert t.ns(251) == 2_500_000_000 + 20_000_000 and t.ns(300) == 2_500_000_000 + 50 * 20_000_000
    t.set_rate(1000.0, 300)
    assert t.ns(301) - t.ns(300) == 1_000_000
    msg = cv.clock_message(t.ns(301))
    assert msg.clock.sec * 1_000_000_000 + msg.clock.nanosec == t.ns(301)


def test_clock_is_the_machine_time_of_the_pulses(machine_run):
    """/clock (rosgraph_msgs/Clock) carries pulse n's machine time n / rate_hz,
    published just before the pulse's BPM messages."""
    lis = machine_run["listener"]
    _wait_pulses(lis, 5)

    def clocks():
        return [m.clock.sec * 1_000_000_000 + m.clock.nanosec for m in lis.snapshot(cv.TOPIC_CLOCK)]
    period = int(1e9 / RATE_HZ)
    seen = clocks()
    assert len(seen) > 5 and all(t % period == 0 for t in seen), seen[:5]
    assert all(b > a for a, b in zip(seen, seen[1:]))
    # two topics, no order between them on the way: the clock of the newest pulse
    # seen comes (it was published first), and the pulse of the newest clock comes
    newest = max(f.pulse_id for f in bpm_frames(lis, cv.TOPIC_BPM_Y))
    lis.wait_for(lambda: clocks()[-1] >= newest * period, 10, f"the /clock of pulse {newest}")
    newest_clock = clocks()[-1]
    lis.wait_for(lambda: max(f.pulse_id for f in bpm_frames(lis, cv.TOPIC_BPM_Y)) * period >= newest_clock, 10,
                 f"the BPM pulse of /clock {newest_clock} ns")


def test_setpoint_takes_effect_after_latency(machine_run, layout):
    """Pulses after the one a setpoint arrived after keep the old revision up to
    the effective pulse (received_after + 1 + LATENCY), which reads the new
    kicks. The BPM stream is best effort: a starved box loses frames, so the
    step is repeated (up to MAX_STEPS times, back and forth) until the
    listener saw a pulse of the window and the effective pulse itself; every
    frame seen, in every step, must follow the rule."""
    max_steps = 6
    lis = machine_run["listener"]
    rev0, at0, x0, y0 = _readback(lis)
    y_step = y0.copy()
    y_step[2] += 2e-6  # rad: a few tens of um downstream, far above the 0.1 um noise
    y_step[5] -= 1e-6
    seen_whole_window = False
    try:
        for step in range(max_steps):
            y = y_step if step % 2 == 0 else y0
            rev_before = _readback(lis)[0]
            n_acc = len(_accepted(lis, cv.TOPIC_SETPOINT_Y, 0))
            lis.pubs["y"].publish(cv.float_multi_array(y, "corrector"))
            rev, at, xr, yr = _wait_readback_rev(lis, rev_before + 1)
            assert rev == rev_before + 1
            np.testing.assert_array_equal(yr, y)  # echoed exactly
            np.testing.assert_array_equal(xr, x0)
            acc = lis.wait_for(lambda: _accepted(lis, cv.TOPIC_SETPOINT_Y, n_acc), 5, "accepted diagnostic")[0]
            received_after, effective = int(acc["received_after_pulse"]), int(acc["effective_pulse"])
            assert effective == received_after + 1 + LATENCY
            assert at == effective
            # pulses past the effective one (the BPM stream may lag the readback and the acks)
            lis.wait_for(lambda: _last_frame(lis).pulse_id >= effective + 2, 10, f"pulse {effective + 2}")
            frames = {f.pulse_id: f for f in bpm_frames(lis, cv.TOPIC_BPM_Y)}
            # pulses up to effective-1 under the old revision, from effective on the new one
            before = [f for p, f in frames.items() if received_after < p < effective]
            after = [f for p, f in frames.items() if p >= effective]
            assert after
            assert all(f.state.corrector_revision == rev_before for f in before)
            assert all(f.state.corrector_revision == rev for f in after)
            assert len(before) <= LATENCY
            if not (before and effective in frames):
                print(f"step {step}: frames lost (window {sorted(p for p in frames if p > received_after)[:5]}, "
                      f"effective {effective}): once more")
                continue
            old = frames[max(p for p in frames if p < effective)].readings
            new = frames[effective].readings
            assert np.sqrt(np.mean((new - old) ** 2)) > 1e-6  # [m], vs 0.1 um noise
            seen_whole_window = True
            break
        assert seen_whole_window, f"best-effort BPM frames of the window lost in each of {max_steps} steps"
    finally:  # restore
        if not np.array_equal(_readback(lis)[3], y0):
            lis.pubs["y"].publish(cv.float_multi_array(y0, "corrector"))
            lis.wait_for(lambda: np.array_equal(_readback(lis)[3], y0), 10, "the kicks restored")


def test_named_partial_setpoint(machine_run, layout):
    lis = machine_run["listener"]
    names = layout["corrector_names"]
    rev0, _, x0, y0 = _readback(lis)
    msg = JointState()
    msg.name = [f"{names[3]}/y", f"{names[7]}/x"]
    msg.position = [1.5e-6, -2.5e-6]
    lis.pubs["named"].publish(msg)
    rev, _, xr, yr = _wait_readback_rev(lis, rev0 + 1)
    ex, ey = x0.copy(), y0.copy()
    ey[3], ex[7] = 1.5e-6, -2.5e-6
    np.testing.assert_array_equal(xr, ex)
    np.testing.assert_array_equal(yr, ey)
    lis.pubs["x"].publish(cv.float_multi_array(x0, "corrector"))
    lis.pubs["y"].publish(cv.float_multi_array(y0, "corrector"))
    lis.wait_for(lambda: (lambda r: np.array_equal(r[2], x0) and np.array_equal(r[3], y0))(
        cv.decode_readback(lis.latest(cv.TOPIC_READBACK))), 10, "restored kicks")


def test_condition_changes_are_tagged(machine_run, layout):
    lis = machine_run["listener"]
    nominal = layout["nominal_bunch_population"]
    lis.pubs["population"].publish(Float64(data=0.1 * nominal))
    lis.pubs["mode"].publish(String(data="constant"))
    lis.pubs["delta"].publish(Float64(data=-0.01))
    lis.pubs["quad"].publish(cv.float_multi_array([1.01, 0.99]))

    def tagged():
        f = _last_frame(lis)
        s = f.state
        return f if (s.bunch_population, s.energy_offset, s.energy_offset_mode, s.quad_scale_f, s.quad_scale_d) \
            == (0.1 * nominal, -0.01, "constant", 1.01, 0.99) else None

    f = lis.wait_for(tagged, 10, "BPM tags with the new condition")
    assert f.state.corrector_revision == _readback(lis)[0]  # condition changes do not bump it
    lis.pubs["population"].publish(Float64(data=nominal))
    lis.pubs["mode"].publish(String(data="injection"))
    lis.pubs["delta"].publish(Float64(data=0.0))
    lis.pubs["quad"].publish(cv.float_multi_array([1.0, 1.0]))
    lis.wait_for(lambda: (lambda s: (s.bunch_population, s.energy_offset, s.energy_offset_mode, s.quad_scale_f,
                                     s.quad_scale_d) == (nominal, 0.0, "injection", 1.0, 1.0))(
        _last_frame(lis).state), 10, "nominal tags again")


def _bad_inputs(layout):
    m = len(layout["corrector_names"])
    lim = layout["corrector_limit"]
    nominal = layout["nominal_bunch_population"]
    nan_arr = np.zeros(m)
    nan_arr[4] = math.nan
    inf_arr = np.zeros(m)
    inf_arr[0] = math.inf
    over = np.zeros(m)
    over[1] = 1.5 * lim

    def named(names, pos):
        js = JointState()
        js.name, js.position = names, pos
        return js

    c0 = layout["corrector_names"][0]
    return [
        ("NaN kick", "y", cv.float_multi_array(nan_arr), cv.TOPIC_SETPOINT_Y, "nan"),
        ("inf kick", "x", cv.float_multi_array(inf_arr), cv.TOPIC_SETPOINT_X, "inf"),
        ("wrong length", "y", cv.float_multi_array(np.zeros(m - 1)), cv.TOPIC_SETPOINT_Y, "expected"),
        ("beyond limit", "x", cv.float_multi_array(over), cv.TOPIC_SETPOINT_X, "limit"),
        ("negative charge", "population", Float64(data=-nominal), cv.TOPIC_POPULATION, f"got {-nominal!r}"),
        ("NaN charge", "population", Float64(data=math.nan), cv.TOPIC_POPULATION, "nan"),
        ("charge beyond limit", "population", Float64(data=5 * nominal), cv.TOPIC_POPULATION,
         f"must be in (0, {2 * nominal!r}]"),
        ("energy offset too big", "delta", Float64(data=0.5), cv.TOPIC_ENERGY_OFFSET, "0.1"),
        ("quad scaling length", "quad", cv.float_multi_array([1.0]), cv.TOPIC_QUAD_SCALING, "expected 2"),
        ("quad scaling NaN", "quad", cv.float_multi_array([1.0, math.nan]), cv.TOPIC_QUAD_SCALING, "nan"),
        ("unknown name", "named", named(["QX9999/y"], [1e-6]), cv.TOPIC_SETPOINT_NAMED, "unknown"),
        ("bad plane", "named", named([f"{c0}/z"], [1e-6]), cv.TOPIC_SETPOINT_NAMED, "unknown"),
        ("named beyond limit", "named", named([f"{c0}/y"], [2 * lim]), cv.TOPIC_SETPOINT_NAMED, "limit"),
        ("named NaN", "named", named([f"{c0}/x"], [math.nan]), cv.TOPIC_SETPOINT_NAMED, "nan"),
        ("names/positions mismatch", "named", named([f"{c0}/x", f"{c0}/y"], [1e-6]),
         cv.TOPIC_SETPOINT_NAMED, "positions"),
    ]


def _errors(lis):
    """(reason, ack) of every rejection with level ERROR."""
    return [(a["reason"], a) for a in _acks(lis) if not a["accepted"] and a["level"] == "ERROR"]


def test_acks_on_their_own_topic_and_one_status_per_component(machine_run, layout):
    """Every request is acknowledged on /clic/request_ack (topic, accepted,
    reason, the pulse it applies at); /diagnostics carries only the periodic
    health, one DiagnosticStatus per component with the machine's hardware_id."""
    lis = machine_run["listener"]
    n0 = len(_acks(lis))
    rejected0 = int(lis.wait_for(_machine_status(lis), 10, "the machine status")["rejected_total"])
    lis.pubs["delta"].publish(Float64(data=0.5))  # beyond |delta| <= 0.1
    lis.pubs["delta"].publish(Float64(data=0.0))  # the current value: accepted
    bad, good = lis.wait_for(lambda: (lambda a: a if len(a) >= 2 else None)(_acks(lis)[n0:]), 10, "two acks")
    assert bad["topic"] == good["topic"] == cv.TOPIC_ENERGY_OFFSET
    assert not bad["accepted"] and bad["level"] == "ERROR" and "0.5" in bad["reason"]
    assert bad["effective_pulse"] is None and bad["stage"] == "arrival"
    assert good["accepted"] and good["effective_pulse"] == good["received_after_pulse"] + 1 + LATENCY
    assert good["reason"] == f"accepted, effective at pulse {good['effective_pulse']}"

    def periodic():
        """The newest periodic status array, once it counts our rejection."""
        arrays = [a for a in lis.snapshot(cv.TOPIC_DIAGNOSTICS) if any(s.name == "linac_sim/machine" for s in a.status)]
        counted = arrays and any(v.key == "rejected_total" and int(v.value) > rejected0
                                 for st in arrays[-1].status for v in st.values)
        return arrays[-1] if counted else None
    arr = lis.wait_for(periodic, 10, "a periodic status counting the rejection")
    names = [st.name for st in arr.status]
    assert names == ["linac_sim/machine", "linac_sim/pulse_loop", "linac_sim/model_builder", "linac_sim/requests"]
    machine = yaml.safe_load(lis.latest(cv.TOPIC_MACHINE_CONFIG).data)["machine"]
    assert {st.hardware_id for st in arr.status} == {f"clic_vacc/{machine}"}
    req = {v.key: v.value for v in arr.status[3].values}
    assert int(req["rejected_total"]) >= 1 and req["ack_topic"] == cv.TOPIC_REQUEST_ACK
    # no per-request status on /diagnostics any more
    assert not any(st.name == "linac_sim/input" for a in lis.snapshot(cv.TOPIC_DIAGNOSTICS) for st in a.status)


def test_bad_inputs_rejected_state_kept(machine_run, layout):
    lis = machine_run["listener"]
    rev0, _, x0, y0 = _readback(lis)
    state0 = _last_frame(lis).state
    for label, pub, msg, topic, reason_part in _bad_inputs(layout):
        n0 = len(_errors(lis))
        lis.pubs[pub].publish(msg)
        new = lis.wait_for(lambda: _errors(lis)[n0:], 10, f"a rejection of {label}")
        message, kv = new[0]
        assert kv["topic"] == topic, (label, message, kv)
        assert reason_part in message.lower(), (label, message)
        assert "value" in kv
    # nothing was applied, the machine kept its state and keeps pulsing
    _wait_pulses(lis, LATENCY + 3)
    rev, _, x, y = _readback(lis)
    assert rev == rev0
    np.testing.assert_array_equal(x, x0)
    np.testing.assert_array_equal(y, y0)
    assert _last_frame(lis).state == state0
    assert machine_run["proc"].poll() is None


@pytest.mark.timeout(1200)  # two machines, one after the other, each up to FIRST_PULSE_TIMEOUT_S to pulse
def test_sigint_and_max_pulses_stop_cleanly(machine_run, tmp_path, repo_root):
    """A second machine on its own domain, from config/linac_sim.yaml:
    max_pulses ends it with status 0; another one is stopped by SIGINT with
    status 0 and no traceback."""
    y = str(machine_run["machine_yaml"])
    with ros_helpers.DomainLease() as domain_id:
        env = ros_helpers.base_env()
        env["ROS_DOMAIN_ID"] = str(domain_id)
        env["ROS_LOG_DIR"] = str(tmp_path / "ros_log")
        done = subprocess.run(node_command("linac_sim", dict(machine=y, rate_hz=0.0, max_pulses=50, **QUICK_START),
                                           params_file=repo_root / "config" / "linac_sim.yaml"),
                              env=env, cwd=tmp_path, capture_output=True, text=True,
                              timeout=FIRST_PULSE_TIMEOUT_S + 60)
        assert done.returncode == 0, done.stdout + done.stderr
        assert "stopped after 50 pulses" in done.stdout
    with running_machine(tmp_path, dict(machine=y, rate_hz=20.0), log_name="sig.log"):
        pass  # pulsing: now SIGINT (running_machine asserts status 0 and no traceback)
    log = (tmp_path / "sig.log").read_text()
    assert "terminate called" not in log and "stopped after" in log, log


# ------------------------------------------------------- reliability (issue 8)
def _wait_start_up_over(lis):
    """Until the start condition's model is built: the start-up, whose late
    slots are not counted (PulseSchedule's start-up rule), lasts that long;
    minutes on a loaded box with a cold numba cache."""
    lis.wait_for(lambda: [st for st, kv in _diag_statuses(lis, "linac_sim/model_builder")
                          if int(kv["models_built"]) >= 1], FIRST_PULSE_TIMEOUT_S, "the start condition's model")


def _diag_statuses(lis, name, level=None):
    return [(st, {v.key: v.value for v in st.values}) for a in lis.snapshot(cv.TOPIC_DIAGNOSTICS)
            for st in a.status if st.name == name and (level is None or st.level == level)]


def test_rejection_texts_keep_the_offending_digits(machine_run, layout):
    lis = machine_run["listener"]
    lim = layout["corrector_limit"]
    over = np.zeros(len(layout["corrector_names"]))
    over[5] = lim * (1 + 1e-12)
    for pub, msg, text in [
            ("delta", Float64(data=0.1000001), "energy offset 0.1000001 beyond |delta| <= 0.1"),
            ("x", cv.float_multi_array(over), f"{float(over[5])!r} rad at index 5 beyond the limit of {lim!r} rad"),
            ("quad", cv.float_multi_array([1.0, 0.4999999]), "[1.0, 0.4999999]")]:
        n0 = len(_errors(lis))
        lis.pubs[pub].publish(msg)
        new = lis.wait_for(lambda: _errors(lis)[n0:], 10, f"the rejection of {msg}")
        assert text in new[0][0], (text, new[0][0])


def test_joint_state_positions_without_names_is_an_error(machine_run):
    """Contract: a JointState with positions but no names is an ERROR; only
    an empty one (nothing asked) is a WARN."""
    lis = machine_run["listener"]
    for names, pos, level, text in [([], [1e-6, 2e-6], "ERROR", "2 positions but no names"),
                                    ([], [], "WARN", "empty setpoint")]:
        n0 = len(_acks(lis))
        js = JointState()
        js.name, js.position = names, pos
        lis.pubs["named"].publish(js)
        ack = lis.wait_for(lambda: _acks(lis)[n0:], 10, "a rejection")[0]
        assert not ack["accepted"] and ack["level"] == level and text in ack["reason"], ack
        assert ack["topic"] == cv.TOPIC_SETPOINT_NAMED and ack["effective_pulse"] is None, ack


def _set_parameters(lis, node_name, **values):
    """Set parameters through rclpy's parameter service client (no ros2cli
    here; `ros2 param set` uses the same service) -> the SetParametersResult list."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(lis.node, node_name)
    assert client.wait_for_services(10.0)
    result = client.set_parameters([Parameter(k, value=v) for k, v in values.items()])
    lis.wait_for(result.done, 10, "the set_parameters answer")
    return result.result().results


def _get_parameter(lis, node_name, name):
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(lis.node, node_name)
    got = client.get_parameters([name])
    lis.wait_for(got.done, 10, "the get_parameters answer")
    v = got.result().values[0]
    return v.double_value if v.type == 3 else v.integer_value if v.type == 2 else v.string_value


def test_parameters_outside_their_ranges_are_refused(machine_run, tmp_path):
    """At start (both nodes: exit 2 with the reason) and at run time (refused
    with the reason, value kept: outside its range, or read only)."""
    env = ros_helpers.base_env() | {"ROS_DOMAIN_ID": "0"}  # refused before any ROS traffic
    for exe, param, text in [("linac_sim", "rate_hz:=-5.0", "rate_hz out of range"),
                             ("dw_corrector", "gain:=2.0", "gain out of range")]:
        p = subprocess.run(node_command(exe, {}) + ["-p", param], env=env, cwd=tmp_path, capture_output=True,
                           text=True, timeout=120)
        assert p.returncode == 2 and "bad parameters" in p.stderr and text in p.stderr, (exe, p.stderr)
        assert "Traceback" not in p.stderr
    lis = machine_run["listener"]
    for values, text in [({"rate_hz": 5.0e6}, "out of range"), ({"latency_pulses": -1}, "out of range"),
                         ({"bpm_resolution": 1.0}, "out of range"), ({"seed": 4}, "read-only"),
                         ({"machine": "B"}, "read-only"), ({"rate_hz": "fast"}, "type")]:
        answer = _set_parameters(lis, "linac_sim", **values)[0]
        assert not answer.successful and text in answer.reason, (values, answer)
    assert _get_parameter(lis, "linac_sim", "rate_hz") == RATE_HZ
    assert _get_parameter(lis, "linac_sim", "seed") == SEED


def _machine_status(lis):
    """-> a function giving the machine's newest periodic status (key -> value), or None."""
    def newest():
        for a in reversed(lis.snapshot(cv.TOPIC_DIAGNOSTICS)):
            for st in a.status:
                if st.name == "linac_sim/machine" and st.message == "running":
                    return {v.key: v.value for v in st.values}
        return None
    return newest


def test_run_time_parameters_apply_between_pulses(machine_run, layout):
    """rate_hz, latency_pulses, truth_profile_every and bpm_resolution change
    while the machine runs (applied before the next pulse; layout and
    configuration republished where they say the value), then go back."""
    lis = machine_run["listener"]
    try:
        assert all(r.successful for r in _set_parameters(lis, "linac_sim", rate_hz=40.0, latency_pulses=0,
                                                         bpm_resolution=0.0))
        lis.wait_for(lambda: json.loads(lis.latest(cv.TOPIC_LAYOUT).data)["latency_pulses"] == 0, 10,
                     "the layout with latency 0")
        lay = json.loads(lis.latest(cv.TOPIC_LAYOUT).data)
        assert lay["bpm_resolution"] == 0.0
        doc = yaml.safe_load(lis.latest(cv.TOPIC_MACHINE_CONFIG).data)
        assert doc["parameters"]["bpm_resolution"]["value"] == 0.0
        assert "set by the linac_sim parameter" in doc["parameters"]["bpm_resolution"]["why"]
        # latency 0: effective at the next pulse
        n_acc = len(_accepted(lis, cv.TOPIC_SETPOINT_Y, 0))
        rev0, _, _, y0 = _readback(lis)
        lis.pubs["y"].publish(cv.float_multi_array(y0, "corrector"))
        acc = lis.wait_for(lambda: _accepted(lis, cv.TOPIC_SETPOINT_Y, n_acc), 5, "accepted diagnostic")[0]
        assert int(acc["effective_pulse"]) == int(acc["received_after_pulse"]) + 1
        _wait_readback_rev(lis, rev0 + 1)
        # noise-free readings: two pulses under one state read the same. Not a profile pulse
        # (every PROFILE_EVERY-th is tracked; the others come from the linear model, equal to
        # tracking to rounding, not bit for bit), and only pulses from the new revision on.
        _wait_pulses(lis, 3)
        effective = int(acc["effective_pulse"])
        frames = [f for f in bpm_frames(lis, cv.TOPIC_BPM_Y) if f.pulse_id >= effective]
        assert len({f.state for f in frames}) == 1, [f.state for f in frames]  # nobody else changed it

        def two_plain_pulses():
            plain = [f for f in bpm_frames(lis, cv.TOPIC_BPM_Y) if f.pulse_id >= effective and f.pulse_id % PROFILE_EVERY]
            return plain[-2:] if len(plain) >= 2 else None
        a, b = lis.wait_for(two_plain_pulses, 30, "two pulses without a profile")
        assert a.state == b.state and np.array_equal(a.readings, b.readings)

        # the slots follow 40 Hz (each pulsed, or counted missed on a box too busy for it),
        # from the second status at 40 Hz on (the first may span the change)
        slots, seconds = lis.wait_for(lambda: _slots(lis, 40.0, first=1), 10, "three statuses at 40 Hz requested")
        _assert_slot_rate(slots, seconds, 40.0)
        st = lis.wait_for(_machine_status(lis), 5, "the machine status")
        assert float(st["rate_hz_requested"]) == 40.0, st
        assert _get_parameter(lis, "linac_sim", "rate_hz") == 40.0
    finally:
        assert all(r.successful for r in _set_parameters(lis, "linac_sim", rate_hz=RATE_HZ,
                                                         latency_pulses=LATENCY, bpm_resolution=-1.0))
    lis.wait_for(lambda: json.loads(lis.latest(cv.TOPIC_LAYOUT).data) == layout, 10, "the layout as before")


@pytest.mark.timeout(1200)  # three machines start at once, each up to FIRST_PULSE_TIMEOUT_S to pulse
def test_a_second_machine_is_refused_one_under_another_namespace_runs(machine_run):
    """Two machines in one domain: one on the same topics exits 3 with the
    reason (also one that looks at the graph only once at start: it refuses
    then if that look finds the first machine, else it gives up on the first
    machine's status; which one happens is a race of discovery); one under
    /m2 runs beside them (its topics are /m2/clic/...)."""
    lis, tmp = machine_run["listener"], machine_run["tmp"]
    env = ros_helpers.base_env() | {"ROS_DOMAIN_ID": str(machine_run["domain_id"]),
                                    "ROS_LOG_DIR": str(tmp / "ros_log")}
    params = dict(machine=str(machine_run["machine_yaml"]), rate_hz=20.0)  # the default startup_check_s
    same = start_process(node_command("linac_sim", params), env, tmp, "second_same.log")
    # one look at start only: it may miss the first machine, and then gives up on its status
    late = start_process(node_command("linac_sim", params | {"startup_check_s": 0.0}), env, tmp, "second_late.log")
    other = start_process(node_command("linac_sim", params) + ["-r", "__ns:=/m2"], env, tmp, "second_m2.log")
    try:
        lis.subscribe("/m2/clic/bpm/y", Float64MultiArray, cv.STREAM_SUB_QOS)
        # three machines start at once: each first pulse may take FIRST_PULSE_TIMEOUT_S on a busy box
        lis.wait_for(lambda: lis.latest("/m2/clic/bpm/y"), FIRST_PULSE_TIMEOUT_S,
                     f"pulses of the machine under /m2 (log: {other.log_path})")
        assert same.wait(FIRST_PULSE_TIMEOUT_S) == 3
        log = same.log_path.read_text()
        # before publishing anything, or (discovery slower than startup_check_s) once the older
        # machine's status shows the same topics
        assert ("other publisher(s) on /clic/bpm/x (nodes ['/linac_sim'])" in log
                or "other node(s) named /linac_sim in the graph" in log) if "refusing to start" in log \
            else "refusing to go on: a machine started" in log and "publishes on /clic/bpm/x" in log, log
        assert "Traceback" not in log
        assert late.wait(FIRST_PULSE_TIMEOUT_S) == 3, late.log_path.read_text()
        log = late.log_path.read_text()
        # its one look may also catch the first machine (discovery was quick): then it refuses at start,
        # by the topic or by the node name, as `same` may
        assert "refusing to" in log and "Traceback" not in log, log
        assert "/clic/bpm/x" in log or "other node(s) named /linac_sim in the graph" in log, log
        assert other.poll() is None
        shared = [st.message for st, _ in _diag_statuses(lis, "linac_sim/machine", DiagnosticStatus.ERROR)]
        assert not any("/m2/" in m for m in shared), shared  # different topics: nobody shares them
    finally:
        stop_process(same)
        stop_process(late)
        assert stop_process(other) == 0, other.log_path.read_text()
    assert "Traceback" not in other.log_path.read_text()


def test_ros_machine_knows_its_requests_in_the_acceptances(machine_run, layout):
    """RosMachine tells its own acknowledgements from someone else's by the
    value (contract guarantee 9): the machine's `value_digest` for each
    request type is conversions.request_digest of the message sent."""
    lis = machine_run["listener"]
    _, _, x0, _ = _readback(lis)
    sent = {cv.TOPIC_SETPOINT_X: ("x", cv.float_multi_array(x0 + 1.2345678901234e-7, "corrector")),
            cv.TOPIC_POPULATION: ("population", Float64(data=layout["nominal_bunch_population"])),
            cv.TOPIC_ENERGY_OFFSET: ("delta", Float64(data=0.0)),
            cv.TOPIC_ENERGY_OFFSET_MODE: ("mode", String(data="injection")),
            cv.TOPIC_QUAD_SCALING: ("quad", cv.float_multi_array([1.0, 1.0]))}
    try:
        for topic, (pub, msg) in sent.items():
            n0 = len(_accepted(lis, topic, 0))
            lis.pubs[pub].publish(msg)
            kv = lis.wait_for(lambda: _accepted(lis, topic, n0), 10, f"the acceptance on {topic}")[0]
            assert kv["value_digest"] == cv.request_digest(msg), (topic, kv)
    finally:
        lis.pubs["x"].publish(cv.float_multi_array(x0, "corrector"))
        lis.wait_for(lambda: np.array_equal(_readback(lis)[2], x0), 10, "the kicks put back")


def test_dw_corrector_stops_on_a_foreign_condition_change(machine_run, layout):
    """Issue 8: one bunch population request from outside during a correction
    (`ros2 topic pub --once /clic/beam/bunch_population std_msgs/msg/Float64
    "{data: 5.0e9}"`) used to make dw_corrector discard every pulse for ever.
    Now it stops at once with exit status 5, names the change in its log,
    summary and an ERROR on /diagnostics."""
    lis, tmp = machine_run["listener"], machine_run["tmp"]
    env = ros_helpers.base_env() | {"ROS_DOMAIN_ID": str(machine_run["domain_id"]),
                                    "ROS_LOG_DIR": str(tmp / "ros_log")}
    rev0, _, x0, y0 = _readback(lis)
    lis.clear(cv.TOPIC_SUMMARY, cv.TOPIC_PROGRESS)
    dw = start_process(node_command("dw_corrector", dict(timeout_s=10.0, linger_s=0.5)), env, tmp,
                       "dw_foreign.log")
    try:
        lis.wait_for(lambda: lis.latest(cv.TOPIC_PROGRESS) or dw.poll() is not None, 120,
                     f"the first progress message ({dw.log_path})")
        assert dw.poll() is None, dw.log_path.read_text()
        t = time.monotonic()
        lis.pubs["population"].publish(Float64(data=5.0e9))
        rc = dw.wait(60)
        detected_after = time.monotonic() - t
    finally:
        stop_process(dw)
    log = dw.log_path.read_text()
    print(f"\ndw_corrector exit {rc} {detected_after:.2f} s after the foreign population request")
    try:
        assert rc == 5, log
        assert detected_after < 5.0, (detected_after, log)  # found, not timed out (timeout_s 10)
        # named from the machine's acceptance of a request we did not send (found even when our
        # next request overrides it before a pulse shows it), or from the first pulse tagged with it
        causes = ("a request on /clic/beam/bunch_population that we did not send (5000000000.0) was accepted",
                  "bunch population changed to 5000000000.0 particles at pulse")
        cause = next((c for c in causes if c in log), causes)
        assert cause in log and "Traceback" not in log, log
        s = json.loads(lis.wait_for(lambda: lis.latest(cv.TOPIC_SUMMARY), 10, "summary").data)
        assert s["status"] == "foreign_change" and s["foreign_change"] == "condition changed", s
        assert cause in s["cause"] and s["stopped"] is False
        errors = [(st.message, kv) for st, kv in _diag_statuses(lis, "dw_corrector/ros_machine", DiagnosticStatus.ERROR)]
        assert any(cause in m and kv.get("foreign_change") == "condition changed" for m, kv in errors), errors
    finally:  # the machine as the other tests expect it
        lis.pubs["population"].publish(Float64(data=layout["nominal_bunch_population"]))
        lis.pubs["delta"].publish(Float64(data=0.0))
        lis.pubs["quad"].publish(cv.float_multi_array([1.0, 1.0]))
        lis.pubs["x"].publish(cv.float_multi_array(x0))
        lis.pubs["y"].publish(cv.float_multi_array(y0))
        lis.wait_for(lambda: (lambda r, st: np.array_equal(r[2], x0) and np.array_equal(r[3], y0) and
                              (st.bunch_population, st.energy_offset, st.quad_scale_f, st.quad_scale_d) ==
                              (layout["nominal_bunch_population"], 0.0, 1.0, 1.0))(
            cv.decode_readback(lis.latest(cv.TOPIC_READBACK)), _last_frame(lis).state), 10, "the machine restored")


def test_ros_machine_names_foreign_correctors_second_publisher_and_node_name(machine_run, layout):
    """RosMachine (in process) on the running machine: a corrector change by
    someone else, a second publisher on /clic/bpm/x and a second node named
    /linac_sim are each a ForeignChange naming the cause; the machine itself
    reports the shared topics as an ERROR on /diagnostics."""
    from clic_vacc.control.pulse_matcher import DUPLICATE_NODE, FOREIGN_CORRECTOR, SECOND_PUBLISHER
    from clic_vacc_nodes.ros_machine import ForeignChange, RosMachine

    lis, domain = machine_run["listener"], machine_run["domain_id"]
    op = Listener(domain, "operator")
    intruders = []
    try:
        def fresh_interface(name):
            node = rclpy.create_node(name, context=op.context)
            op.executor.add_node(node)
            return RosMachine(node, timeout_s=10.0, spin=False)

        rm = fresh_interface("op1")
        assert rm.acquire(2).n_pulses == 2
        rev0, _, x0, y0 = _readback(lis)
        y = y0.copy()
        y[3] += 1e-6
        lis.pubs["y"].publish(cv.float_multi_array(y))
        with pytest.raises(ForeignChange) as info:
            rm.acquire(1000)
        assert info.value.kind == FOREIGN_CORRECTOR and "kicks not ours" in info.value.cause, info.value.cause
        lis.pubs["y"].publish(cv.float_multi_array(y0))  # may share a pulse (one revision) with y
        lis.wait_for(lambda: (lambda r: r[0] > rev0 and np.array_equal(r[3], y0))(
            cv.decode_readback(lis.latest(cv.TOPIC_READBACK))), 10, "the kicks restored")

        def replay_like(ctx):
            node = rclpy.create_node("replay_like", context=ctx)
            node.create_publisher(Float64MultiArray, cv.TOPIC_BPM_X, cv.STREAM_QOS)
            return node

        for kind, make, text in [
                (SECOND_PUBLISHER, replay_like, "a second publisher on /clic/bpm/x"),
                (DUPLICATE_NODE, lambda ctx: rclpy.create_node("linac_sim", context=ctx),
                 "2 nodes named /linac_sim in the graph")]:
            rm = fresh_interface(f"op_{kind.replace(' ', '_')}")
            n0 = len(_diag_statuses(lis, "linac_sim/machine", DiagnosticStatus.ERROR))
            intruder = Listener(domain, "intruder")
            intruders.append(intruder)
            extra = make(intruder.context)
            with pytest.raises(ForeignChange) as info:
                rm.acquire(2000)  # 20 s of pulses: only the foreign change ends it early
            assert info.value.kind == kind and text in info.value.cause, info.value.cause
            shared = lis.wait_for(lambda: _diag_statuses(lis, "linac_sim/machine", DiagnosticStatus.ERROR)[n0:],
                                  10, "the machine's own report")
            assert "topics shared" in shared[0][0].message
            extra.destroy_node()
            intruder.close()
            poll_until(lambda: op.node.count_publishers(cv.TOPIC_BPM_X) == 1 and sum(
                n == ("linac_sim", "/") for n in op.node.get_node_names_and_namespaces()) == 1,
                10, "the intruder gone from the graph")  # the graph has no event to wait on
    finally:
        for i in intruders:
            with contextlib.suppress(Exception):
                i.close()
        op.close()


def test_a_missed_rate_is_reported(tmp_path):
    """A machine that falls behind its rate: WARN on linac_sim/pulse_loop with
    the slots missed, the machine status counts them, and the log says so.
    The stall is made from outside (SIGSTOP for 1 s at 100 Hz), so it does
    not depend on how fast the box is: the test used to request 5 kHz of the
    short linac, which a faster box (CI) made, and then it never warned. The
    loop catches up MAX_LAG_S (0.2 s) of slots and skips the rest: about 80."""
    import signal

    from clic_vacc_nodes.linac_sim import MAX_LAG_S

    rate, stall_s = 100.0, 1.0
    machine_yaml = write_short_machine(tmp_path)
    params = dict(machine=str(machine_yaml), seed=SEED, rate_hz=rate)
    with running_machine(tmp_path, params, [(cv.TOPIC_DIAGNOSTICS, DiagnosticArray, cv.DIAGNOSTICS_QOS)]) as run:
        lis, proc = run["listener"], run["proc"]
        lis.wait_for(lambda: [st for st, kv in _diag_statuses(lis, "linac_sim/pulse_loop")
                              if float(kv["pulse_rate_hz"]) > 0], 20, "the machine pulsing")
        _wait_start_up_over(lis)  # the stall must come after it
        # the first pulses may miss a slot or two (warm-up): count from here
        before = int(_diag_statuses(lis, "linac_sim/machine")[-1][1]["missed_pulses"])
        n_warned = len(_diag_statuses(lis, "linac_sim/pulse_loop", DiagnosticStatus.WARN))
        os.kill(proc.pid, signal.SIGSTOP)
        try:
            time.sleep(stall_s)  # the stall is what is measured, not a wait for ROS
        finally:
            os.kill(proc.pid, signal.SIGCONT)

        def warned():
            return [st for st, _ in _diag_statuses(lis, "linac_sim/pulse_loop", DiagnosticStatus.WARN)][n_warned:]
        st = lis.wait_for(warned, 120, "a pulse_loop warning")[0]
        kv = {v.key: v.value for v in st.values}
        assert st.message.startswith("missed ") and "of 100 Hz requested" in st.message, st.message
        expected = (stall_s - MAX_LAG_S) * rate  # MAX_LAG_S of the stall is caught up
        assert 0.6 * expected <= int(kv["missed_pulses"]) - before <= 1.3 * expected, (before, st.message)
        machine = _diag_statuses(lis, "linac_sim/machine", DiagnosticStatus.OK)[-1][1]
        assert int(machine["missed_pulses"]) == int(kv["missed_pulses"])
        lis.wait_for(lambda: "pulse slots in the last" in proc.log_path.read_text(), 10, "the log warning")


def test_flood_of_new_conditions_never_stalls_the_pulse_loop(tmp_path):
    """Issue 8: a new beam condition used to stall the pulse loop while its
    linear model was built (~2.7 s on the full linac). 20 distinct bunch
    populations per second for 5 s on a 60 GeV linac (a build takes ~0.2 s
    there, a tracked pulse ~3 ms): the 1 s status keeps its period, every
    pulse slot of the flood is pulsed or counted missed, every pulse carries
    the condition of the last request effective at it (the acknowledgements
    say which), and the model builds pending stay bounded. With the models
    built in the pulse loop (before) the machine made 6-8 Hz and tagged 14-31
    of the 100. The rate the loop achieves depends on the CPU it gets (a
    niced machine beside two CPU-bound processes gets a tenth of a core): it
    is printed here and measured by bench/hostile.py (its flood of new
    conditions), not asserted."""
    rate = 50.0
    machine_yaml = write_short_machine(tmp_path, final_energy=60e9)
    with running_machine(tmp_path, dict(machine=str(machine_yaml), rate_hz=rate),
                         [(cv.TOPIC_DIAGNOSTICS, DiagnosticArray, cv.DIAGNOSTICS_QOS),
                          (cv.TOPIC_LAYOUT, String, cv.LATCHED_QOS),
                          (cv.TOPIC_REQUEST_ACK, String, cv.ACK_QOS)], keep=100000) as run:
        lis, proc = run["listener"], run["proc"]
        nominal = json.loads(lis.wait_for(lambda: lis.latest(cv.TOPIC_LAYOUT), 10, "layout").data)[
            "nominal_bunch_population"]
        pub = lis.publisher(cv.TOPIC_POPULATION, Float64, cv.COMMAND_QOS)
        lis.wait_subscribers(pub)
        lis.wait_for(lambda: _diag_statuses(lis, "linac_sim/machine"), 10, "the first status")
        _wait_start_up_over(lis)  # the flood's slots must all count
        rss0 = _rss_kb(proc.pid)
        t0, t0_wall = time.monotonic(), time.time()
        populations = [nominal * (0.5 + 0.005 * i) for i in range(100)]
        for i, p in enumerate(populations):
            pub.publish(Float64(data=p))
            time.sleep(max(0.0, t0 + 0.05 * (i + 1) - time.monotonic()))  # pacing: 20 per second
        flood_s = time.monotonic() - t0
        t1_wall = t0_wall + flood_s
        lis.wait_for(lambda: _last_frame(lis).state.bunch_population == populations[-1], 10, "the last condition")
        n_status = len(_diag_statuses(lis, "linac_sim/machine"))
        lis.wait_for(lambda: len(_diag_statuses(lis, "linac_sim/machine")) > n_status, 5, "one more status")
        # the requests that reached the machine (a reliable keep_last(10) command queue drops the
        # oldest while a starved machine does not take them): one acceptance each, none rejected
        n_accepted = int(_diag_statuses(lis, "linac_sim/machine")[-1][1]["accepted_total"])
        assert int(_diag_statuses(lis, "linac_sim/machine")[-1][1]["rejected_total"]) == 0
        accepted = lis.wait_for(lambda: (lambda a: a if len(a) >= n_accepted else None)(
            _accepted(lis, cv.TOPIC_POPULATION, 0)), 30, f"the {n_accepted} acceptances")
        rss1 = _rss_kb(proc.pid)
        frames = bpm_frames(lis, cv.TOPIC_BPM_Y)
        statuses = [(st, kv) for st, kv in _diag_statuses(lis, "linac_sim/machine") if st.message == "running"]
        stamps = [a.header.stamp.sec + 1e-9 * a.header.stamp.nanosec for a in lis.snapshot(cv.TOPIC_DIAGNOSTICS)
                  for st in a.status if st.name == "linac_sim/machine" and st.message == "running"]
        # the status period is checked from the end of the start-up on (the first status whose model
        # builder has built a model): the start-up's first pulses are slow by rule (a 4.8 s gap beside
        # two busy loops), and the flood comes after it
        ready = next(a.header.stamp.sec + 1e-9 * a.header.stamp.nanosec for a in lis.snapshot(cv.TOPIC_DIAGNOSTICS)
                     for st in a.status if st.name == "linac_sim/model_builder"
                     and int({v.key: v.value for v in st.values}["models_built"]) >= 1)
    gaps = np.diff([t for t in stamps if t >= ready])
    pulses = [f.pulse_id for f in frames if t0_wall <= f.stamp_ns * 1e-9 <= t1_wall]  # during the flood
    seen = {f.state.bunch_population for f in frames} & set(populations)
    pending = max(int(kv["models_pending"]) for _, kv in statuses)
    print(f"\nflood {flood_s:.1f} s: status gaps max {gaps.max():.3f} s, {len(pulses)} pulses "
          f"({len(pulses) / flood_s:.1f} Hz of {rate:g}), {len(seen)} of {len(populations)} populations tagged "
          f"(a pulse of their own), {len(accepted)} reached the machine, "
          f"models pending <= {pending}, RSS {rss0 / 1024:.0f} -> {rss1 / 1024:.0f} MB")
    assert 0.9 < np.median(gaps) < 1.2 and gaps.max() < 2.5, gaps  # the 1 s period, no stall
    # every slot pulsed or counted missed, over the statuses of the flood
    flood_statuses = [(t, kv) for t, kv in zip(stamps, (kv for _, kv in statuses))
                      if t0_wall - 1.0 <= t <= t1_wall + 1.0]
    assert len(flood_statuses) >= 2, flood_statuses
    (ta, a), (tb, b) = flood_statuses[0], flood_statuses[-1]
    slots = int(b["pulse_id"]) - int(a["pulse_id"]) + int(b["missed_pulses"]) - int(a["missed_pulses"])
    _assert_slot_rate(slots, tb - ta, rate)
    # each pulse carries the population of the last request effective at it (pulses before the
    # flood's first effective pulse: the nominal one)
    effective = sorted((int(ack["effective_pulse"]), i, float(ack["value"])) for i, ack in enumerate(accepted))
    values = [v for _, _, v in sorted(effective, key=lambda e: e[1])]
    # the newest 10 at least: keep_last(10) on both sides of a reliable queue keeps them
    assert values[-1] == populations[-1] and values[-10:] == populations[-10:], values
    assert values == [p for p in populations if p in set(values)]  # in the order sent
    for f in frames:
        due = [v for pulse, _, v in effective if pulse <= f.pulse_id]
        assert f.state.bunch_population == (due[-1] if due else nominal), (f.pulse_id, f.state.bunch_population)
    assert populations[-1] in seen
    assert pending <= 2 * 8  # ConditionCache: at most 8 wanted, a few building
    assert rss1 - rss0 < 200 * 1024, (rss0, rss1)


poll_until = ros_helpers.wait_until  # for conditions without an event (the graph)


def _rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmRSS:"))
