"""The fault contract (contract guarantee 9, msg_docs/topics.md, docs/reliability.md),
through the real topics: linac_sim and dw_corrector as separate processes on
a short linac (machine A to 20 GeV), plus the ROS-free pieces it rests on.

* a stranger's rejected request during a DW run is reported (WARN, once in
  full; /diagnostics; the summary's count) and the correction goes on;
  the machine's node name is resolved before "connected" is said;
* every end but success puts back what the run changed where the machine
  answers and nobody else changed that setting, and the summary says what
  was restored and what was left: a foreign change (the changed setting
  left, the rest put back), SIGTERM (the condition found at start, not the
  nominal one), the machine lost and back;
* bad configuration exits 2 (linac_sim: machine, machine YAML,
  misalignment_file, log_dir; dw_corrector: a bad setting);
* linac_sim throttles its rejection logs (the first in full, then counts);
  /rosout likewise, /diagnostics keeps every count;
* start-up slots are not missed pulses (missed_pulses 0 after a clean start at 50 Hz);
* dw_corrector mode:=feedback keeps the contract: a foreign change exits 5, the machine
  lost 4, a machine that goes on running but pulses too rarely (its rate lowered at run
  time) 3, each with the test pattern switched off and the last step's kicks put back;
  with feedback_burst_s the pattern goes off at the burst's end, no test pulse follows,
  the line feedback holds on, and a SIGINT puts the machine back.
"""
from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess

import numpy as np
import pytest

from clic_vacc_nodes.log_throttle import CountingThrottle

import rclpy  # noqa: E402 (pinned in requirements.txt: a missing rclpy fails, never skips)
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rcl_interfaces.msg import Log  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray, String  # noqa: E402

import ros_helpers  # noqa: E402
from clic_vacc_nodes import conversions as cv  # noqa: E402
from clic_vacc_nodes.ros_requests import named_planes  # noqa: E402
from test_linac_sim_node import (QUICK_START, _diag_statuses, _get_parameter, _set_parameters,  # noqa: E402
                                 add_request_publishers, node_command, running_machine, write_short_machine)
from test_nodes_e2e import E2E_TOPICS, _sim_params, first_progress, reset_machine, run_corrector  # noqa: E402

FAULT_TOPICS = E2E_TOPICS + [(cv.TOPIC_REQUEST_ACK, String, cv.ACK_QOS)]

# starts linac_sim and dw_corrector processes: the module machine's first pulse (up to
# FIRST_PULSE_TIMEOUT_S, 300 s) counts against the first test, then a correction (up to RUN_TIMEOUT_S);
# at a load of 20-24 the first test hit 300 s
pytestmark = [pytest.mark.ros, pytest.mark.timeout(600)]


# ------------------------------------------------------------------ ROS-free pieces
class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def test_counting_throttle_first_in_full_then_counts_per_interval():
    clock = FakeClock()
    th = CountingThrottle("rejections", 5.0, clock=clock, wall=lambda: 0.0)
    assert th.event("/a", "rejected /a: NaN") == ["rejected /a: NaN"]
    for i in range(99):
        clock.t += 0.01
        assert th.event("/a", f"rejected /a: {i}") == []  # within the interval: counted, not written
    assert th.event("/b", "rejected /b: x") == ["rejected /b: x"]  # another topic: its own first line
    assert th.flush() == []
    clock.t += 5.0
    lines = th.flush()
    assert lines == ["99 more rejections on /a since 00:00:00 UTC (last: rejected /a: 98)"], lines
    assert th.flush() == []  # written once
    clock.t += 6.0
    assert th.event("/a", "rejected /a: again") == ["rejected /a: again"]  # quiet for an interval: in full


def test_request_digest_names_the_value_exactly():
    x = np.linspace(-1e-5, 1e-5, 32)
    a = cv.request_digest(cv.float_multi_array(x, "corrector"))
    assert a == cv.request_digest(cv.float_multi_array(x.copy(), "other label"))  # content, not layout
    y = x.copy()
    y[31] = np.nextafter(y[31], 1.0)  # one ulp in the last value: beyond the 200 characters of `value`
    assert cv.request_digest(cv.float_multi_array(y)) != a
    nan = cv.request_digest(Float64MultiArray(data=[math.nan]))
    assert nan == cv.request_digest(Float64MultiArray(data=[math.nan])) != cv.request_digest(Float64(data=math.nan))
    assert cv.request_digest(String(data="injection")) != cv.request_digest(String(data="constant"))
    j = JointState(name=["QF0001/y"], position=[1e-6])
    assert cv.request_digest(j) != cv.request_digest(JointState(name=["QF0001/x"], position=[1e-6]))


def test_named_planes_of_a_shown_value():
    assert named_planes("{'QF0012/y': 1e-06}") == ("kicks_y",)
    assert named_planes("{'QF0012/y': 1e-06, 'QD0013/x': 0.0}") == ("kicks_x", "kicks_y")
    assert named_planes("{'QF0012/y': 1e-06, 'QD00...") == ("kicks_x", "kicks_y")  # cut: all planes


# ------------------------------------------------------------------ a machine and a corrector
@pytest.fixture(scope="module")
def machine_yaml(tmp_path_factory):
    return write_short_machine(tmp_path_factory.mktemp("fault_machine"))


@pytest.fixture(scope="module")
def nominal_population(machine_yaml):
    from clic_vacc.engine.config import load_machine_config

    return load_machine_config(str(machine_yaml)).bunch_population


@pytest.fixture(scope="module")
def machine(tmp_path_factory, machine_yaml, nominal_population):
    """A noise-free, free-running machine shared by the corrector tests; each
    leaves it with zero kicks at the nominal condition (`reset_machine`)."""
    tmp = tmp_path_factory.mktemp("fault_run")
    with running_machine(tmp, _sim_params(machine_yaml, bpm_resolution=0.0), FAULT_TOPICS, name="fault_lis",
                         keep=200000, allow_module_fallback=False) as run:
        add_request_publishers(run["listener"])
        yield run | dict(nominal_population=nominal_population)


def _state(lis):
    return cv.decode_bpm(lis.latest(cv.TOPIC_BPM_Y)).state


def _readback(lis):
    return cv.decode_readback(lis.latest(cv.TOPIC_READBACK))


def _settings(summary, key):
    return {e["setting"]: e for e in summary.get(key, [])}


def _assert_kicks_of_last_step(out, lis):
    """The machine's readback (and the summary's kicks) are the kicks of the
    last completed window iteration (its progress message)."""
    last = out["progress"][-1]
    _, _, rx, ry = _readback(lis)
    np.testing.assert_array_equal(rx, np.array(last["kicks_x"]))
    np.testing.assert_array_equal(ry, np.array(last["kicks_y"]))
    np.testing.assert_array_equal(np.array(out["summary"]["kicks_y"]), ry)


def test_a_strangers_rejected_request_is_reported_and_the_correction_goes_on(machine):
    """Issue 15: one `{data: [nan]}` on /clic/corrector/x/setpoint during a DW
    run made dw_corrector exit 1 with the machine's rejection of a request it
    never sent. Now the rejection names a value it did not send: a WARN (the
    first in full), a WARN on /diagnostics with the count, and the run ends done."""
    lis = machine["listener"]
    n_strange = 5

    def rejected():
        return [a for a in map(lambda m: json.loads(m.data), lis.snapshot(cv.TOPIC_REQUEST_ACK)) if not a["accepted"]]

    def strangers(dw, lis):
        first_progress(dw, lis)
        n0 = len(rejected())
        for i in range(n_strange):  # back to back, as `ros2 topic pub -r 5` at a higher rate
            lis.pubs["x"].publish(Float64MultiArray(data=[math.nan]))
        lis.wait_for(lambda: len(rejected()) >= n0 + n_strange, 10, "the machine's rejections")
        in_time.append(dw.poll() is None)

    try:
        # A run long enough for the strangers' requests to come in its middle: 4 pulses per reading on an
        # idle box; under load the run can end first, so the same run is repeated longer (the question is
        # what the corrector does with them, not how fast the box is).
        for pulses in (4, 16, 64):
            in_time = []
            out = run_corrector(machine, {"pulses": pulses}, during=strangers)
            if in_time == [True]:
                break
            reset_machine(machine)
        assert in_time == [True], "the run ended before the rejections came, even at 64 pulses per reading"
        log, s = out["log"], out["summary"]
        assert out["rc"] == 0, log[-4000:]
        assert s["status"] == "done", s.get("error")
        assert s["foreign_rejections"] == n_strange, s["foreign_rejections"]
        assert all(r["topic"] == cv.TOPIC_SETPOINT_X and "expected" in r["reason"] and r["value"] == "[nan]"
                   for r in s["foreign_rejected_requests"]), s["foreign_rejected_requests"]
        full = [ln for ln in log.splitlines() if "we did not send was rejected by the machine" in ln
                and "more rejected requests not ours" not in ln]  # a count line quotes the last one
        counted = [int(m.group(1)) for m in re.finditer(r"(\d+) more rejected requests not ours on", log)]
        assert 1 <= len(full) and len(full) + sum(counted) <= n_strange, (full, counted)
        assert len(full) < n_strange or out["elapsed"] > 5 * 5.0, full  # throttled: not one line each
        warns = [kv for st, kv in _diag_statuses(lis, "dw_corrector/ros_machine", DiagnosticStatus.WARN)]
        assert warns and int(warns[0]["foreign_rejections"]) >= 1, warns
        assert not _diag_statuses(lis, "dw_corrector/ros_machine", DiagnosticStatus.ERROR)
        # the machine's node name resolved before "connected" (the duplicate-node check works)
        assert "connected to the machine /linac_sim (" in log, log[:3000]
    finally:
        reset_machine(machine)


def test_a_foreign_change_leaves_that_setting_and_puts_back_the_rest(machine):
    """Someone else's population request during a run: exit 5 (unchanged),
    and the clean-up leaves the population (someone else set it), puts back
    the kicks of the last completed window iteration and the energy offset
    and quad scaling found at start; the summary lists both."""
    lis, nominal = machine["listener"], machine["nominal_population"]
    foreign = 1.3 * nominal

    def intrude(dw, lis):
        first_progress(dw, lis)
        lis.pubs["population"].publish(Float64(data=foreign))

    try:
        out = run_corrector(machine, {}, during=intrude)
        log, s = out["log"], out["summary"]
        assert out["rc"] == 5, log[-4000:]
        assert s["status"] == "foreign_change" and s["foreign_change"] == "condition changed", s.get("error")
        left, done = _settings(s, "left"), _settings(s, "restored") | _settings(s, "unchanged")
        assert set(left) == {"bunch_population"}, left
        assert "someone else" in left["bunch_population"]["why"] or "neither found nor set" in \
            left["bunch_population"]["why"], left
        assert set(done) == {"kicks_x", "kicks_y", "energy_offset", "energy_offset_mode", "quad_scaling"}, done
        assert "restore_error" not in s, s["restore_error"]
        assert "clean-up: restored" in log and "left bunch_population" in log, log[-3000:]
        st = _state(lis)
        # left as it is: the stranger's value, or the test beam of ours it overrode while on its way
        assert st.bunch_population == left["bunch_population"]["now"] in (foreign, 0.1 * nominal), (st, left)
        assert (st.energy_offset, st.energy_offset_mode, st.quad_scale_f, st.quad_scale_d) == \
            (0.0, "injection", 1.0, 1.0), st
        _assert_kicks_of_last_step(out, lis)
    finally:
        reset_machine(machine)


def test_sigterm_puts_back_the_condition_found_at_start(machine):
    """A machine found off nominal (0.9 N, energy offset +0.2 %): a stopped
    run (SIGTERM) leaves it at that condition, not at the nominal one, under
    the kicks of the last completed window iteration; exit 130."""
    lis, nominal = machine["listener"], machine["nominal_population"]
    found = (0.9 * nominal, 0.002)
    lis.pubs["population"].publish(Float64(data=found[0]))
    lis.pubs["delta"].publish(Float64(data=found[1]))
    lis.wait_for(lambda: (_state(lis).bunch_population, _state(lis).energy_offset) == found, 10, "the found condition")

    def terminate(dw, lis):
        first_progress(dw, lis)
        dw.send_signal(signal.SIGTERM)

    try:
        out = run_corrector(machine, {}, during=terminate)
        s = out["summary"]
        assert out["rc"] == 130, out["log"][-4000:]
        assert s["status"] == "stopped" and not s["left"] and "restore_error" not in s, s
        restored = _settings(s, "restored") | _settings(s, "unchanged")
        assert restored["bunch_population"]["value"] == found[0] and restored["energy_offset"]["value"] == found[1]
        st = _state(lis)
        assert (st.bunch_population, st.energy_offset, st.quad_scale_f, st.quad_scale_d) == (*found, 1.0, 1.0), st
        _assert_kicks_of_last_step(out, lis)
    finally:
        reset_machine(machine)


def _stall_until_lost(proc, wait_first, stalled):
    """A `during` for run_corrector: after wait_first(dw, lis), stop the machine (SIGSTOP)
    until the corrector reports it lost, then let it run again (SIGCONT); `stalled` records
    that a stop happened, so the caller's clean-up can resume it whatever failed."""
    def stall(dw, lis):
        wait_first(dw, lis)
        n0 = len(lis.snapshot(cv.TOPIC_DIAGNOSTICS))
        os.kill(proc.pid, signal.SIGSTOP)
        stalled["on"] = True
        try:
            lis.wait_for(lambda: any("machine lost" in st.message for a in lis.snapshot(cv.TOPIC_DIAGNOSTICS)[n0:]
                                     for st in a.status), 30, "the corrector's machine-lost report")
        finally:
            os.kill(proc.pid, signal.SIGCONT)
    return stall


def test_the_machine_lost_and_back_is_cleaned_up(machine):
    """The machine stalls (SIGSTOP) for longer than timeout_s: exit 4
    (machine_lost); it answers again (SIGCONT) within the clean-up's wait,
    so the kicks of the last completed iteration and the condition found at
    start are put back."""
    lis, proc = machine["listener"], machine["proc"]
    stalled = {}
    stall = _stall_until_lost(proc, first_progress, stalled)

    try:
        out = run_corrector(machine, dict(timeout_s=4.0), during=stall)
        s = out["summary"]
        assert out["rc"] == 4 and s["status"] == "machine_lost", out["log"][-4000:]
        assert not s["left"] and "restore_error" not in s, s
        st = _state(lis)
        assert (st.bunch_population, st.energy_offset, st.quad_scale_f, st.quad_scale_d) == \
            (machine["nominal_population"], 0.0, 1.0, 1.0), st
        _assert_kicks_of_last_step(out, lis)
    finally:
        if stalled:
            os.kill(proc.pid, signal.SIGCONT)
        reset_machine(machine)


# ------------------------------------------------------------------ the same contract in feedback mode
FEEDBACK = dict(mode="feedback", feedback_every=10, feedback_averages=1, feedback_gain=0.5)


def _switch_pattern_off(lis):
    """A safety net for the module's later tests: the pattern off, whatever the run left."""
    pub = lis.pubs.get("pattern")
    if pub is None:
        pub = lis.pubs["pattern"] = lis.publisher(cv.TOPIC_TEST_PATTERN, String, cv.COMMAND_QOS)
        lis.wait_subscribers(pub)
    pub.publish(String(data='{"every": 0}'))


def _assert_no_test_pulse_after(lis, nominal):
    """After the run's end, the pulses a pattern of every 10 would make test pulses (ids that are
    multiples of 10; the stream may drop frames, so at least 3 of them received) carry no N/10 beam."""
    n0 = cv.decode_bpm(lis.latest(cv.TOPIC_BPM_Y)).pulse_id

    def slots():
        got = [f for f in map(cv.decode_bpm, lis.snapshot(cv.TOPIC_BPM_Y)) if f.pulse_id > n0 and f.pulse_id % 10 == 0]
        return got if len(got) >= 3 else None

    got = lis.wait_for(slots, 30, "3 pattern slots after the run")
    assert not [f for f in got if f.state.bunch_population < 0.5 * nominal], [f.state for f in got]


def _assert_feedback_put_back(out, lis, nominal):
    """A feedback-mode end whose clean-up reached the machine: mode feedback, the pattern off,
    nothing left and no restore error, the machine at the nominal condition, the readback at
    the last completed step's kicks, no test pulse after the run."""
    s = out["summary"]
    assert s["mode"] == "feedback" and s.get("test_pattern") == "off", s
    assert not s["left"] and "restore_error" not in s, s
    st = _state(lis)
    assert (st.bunch_population, st.energy_offset, st.quad_scale_f, st.quad_scale_d) == (nominal, 0.0, 1.0, 1.0), st
    _assert_kicks_of_last_step(out, lis)
    _assert_no_test_pulse_after(lis, nominal)


def _steps(n):
    def wait(dw, lis):
        lis.wait_for(lambda: len(lis.snapshot(cv.TOPIC_PROGRESS)) >= n or dw.poll() is not None, 180,
                     f"{n} feedback steps")
        assert dw.poll() is None, f"dw_corrector ended early (status {dw.returncode}):\n{dw.log_path.read_text()}"
    return wait


def test_feedback_a_foreign_change_exits_5_with_the_pattern_off(machine):
    """mode:=feedback, someone else's population request after 3 window steps: exit 5 as in the
    procedure, the test pattern switched off, the population left (someone else's), the kicks of
    the last completed step and the rest of the condition put back."""
    lis, nominal = machine["listener"], machine["nominal_population"]
    foreign = 1.3 * nominal

    def intrude(dw, lis):
        _steps(3)(dw, lis)
        lis.pubs["population"].publish(Float64(data=foreign))

    try:
        out = run_corrector(machine, FEEDBACK, during=intrude)
        log, s = out["log"], out["summary"]
        assert out["rc"] == 5, log[-4000:]
        assert s["status"] == "foreign_change" and s["foreign_change"] == "condition changed", s.get("error")
        assert s["mode"] == "feedback" and s.get("test_pattern") == "off", s
        assert all(p["mode"] == "feedback" for p in out["progress"]) and len(out["progress"]) >= 3
        left, done = _settings(s, "left"), _settings(s, "restored") | _settings(s, "unchanged")
        assert set(left) == {"bunch_population"}, left
        assert set(done) == {"kicks_x", "kicks_y", "energy_offset", "energy_offset_mode", "quad_scaling"}, done
        assert "restore_error" not in s, s["restore_error"]
        _assert_kicks_of_last_step(out, lis)
        _assert_no_test_pulse_after(lis, nominal)
    finally:
        _switch_pattern_off(lis)
        reset_machine(machine)


def test_feedback_the_machine_lost_exits_4_with_the_pattern_off(machine):
    """mode:=feedback, the machine stalls (SIGSTOP) longer than timeout_s after 3 steps: exit 4
    (machine_lost); it answers again (SIGCONT) within the clean-up's wait, so the pattern is
    switched off and the last completed step's kicks and the nominal condition are put back."""
    lis, proc, nominal = machine["listener"], machine["proc"], machine["nominal_population"]
    stalled = {}
    stall = _stall_until_lost(proc, _steps(3), stalled)

    try:
        out = run_corrector(machine, dict(FEEDBACK, timeout_s=4.0), during=stall)
        s = out["summary"]
        assert out["rc"] == 4 and s["status"] == "machine_lost", out["log"][-4000:]
        _assert_feedback_put_back(out, lis, nominal)
    finally:
        if stalled:
            os.kill(proc.pid, signal.SIGCONT)
        _switch_pattern_off(lis)
        reset_machine(machine)


def _slow_until_timeout(wait_first, slowed, rate_hz=0.01):
    """A `during` for run_corrector: after wait_first(dw, lis), lower the machine's pulse rate at
    run time (`ros2 param set linac_sim rate_hz`: one pulse now, the next 1/rate_hz later) until
    the corrector reports a timeout, then set the rate found back; `slowed` holds that rate, so
    the caller's clean-up can set it back whatever failed. The machine keeps republishing its
    readback and status every second meanwhile: running, not lost."""
    def slow(dw, lis):
        wait_first(dw, lis)
        n0 = len(lis.snapshot(cv.TOPIC_DIAGNOSTICS))
        found = _get_parameter(lis, "linac_sim", "rate_hz")
        assert all(r.successful for r in _set_parameters(lis, "linac_sim", rate_hz=rate_hz))
        slowed["rate_hz"] = found
        try:
            lis.wait_for(lambda: any(st.name.endswith("dw_corrector/ros_machine") and "timed out" in st.message
                                     for a in lis.snapshot(cv.TOPIC_DIAGNOSTICS)[n0:] for st in a.status), 60,
                         "the corrector's timeout report")
        finally:
            set_back = all(r.successful for r in _set_parameters(lis, "linac_sim", rate_hz=found))
            if set_back:
                slowed.clear()
            assert set_back, f"rate_hz {found} refused"
    return slow


def test_feedback_a_machine_pulsing_too_rarely_times_out_exit_3_with_the_pattern_off(machine):
    """mode:=feedback, after 3 window steps the machine's rate is lowered at run time to 0.01 Hz
    (a rate reduction a control room can meet: it goes on running, its readback and status come
    every second, but no pulse for timeout_s): exit 3 (timeout, not machine lost); the rate is
    set back within the clean-up's wait, so the pattern is switched off and the last completed
    step's kicks and the nominal condition found at start are put back."""
    lis, nominal = machine["listener"], machine["nominal_population"]
    slowed = {}
    slow = _slow_until_timeout(_steps(3), slowed)

    try:
        out = run_corrector(machine, dict(FEEDBACK, timeout_s=5.0), during=slow)
        s = out["summary"]
        assert out["rc"] == 3 and s["status"] == "timeout", out["log"][-4000:]
        assert "timed out after" in s["error"] and "the machine is running" in s["error"], s["error"]
        # the pulses it names arrived in the wait (none when the rate fell before it began)
        assert all(int(a) <= int(b) for a, b in re.findall(r"pulses (\d+)\.\.(\d+) arrived", s["error"])), s["error"]
        assert all(p["mode"] == "feedback" for p in out["progress"]) and len(out["progress"]) >= 3
        done = _settings(s, "restored") | _settings(s, "unchanged")
        assert set(done) == {"kicks_x", "kicks_y", "bunch_population", "energy_offset", "energy_offset_mode",
                             "quad_scaling"}, done
        _assert_feedback_put_back(out, lis, nominal)
    finally:
        if slowed:
            _set_parameters(lis, "linac_sim", rate_hz=slowed["rate_hz"])
        _switch_pattern_off(lis)
        reset_machine(machine)


BURST_S = 10.0  # machine time [s] of window steps before the line feedback holds alone (500 pulses)


def test_feedback_a_burst_ends_the_test_pulses_and_the_line_feedback_holds_until_stopped(machine):
    """mode:=feedback with feedback_burst_s (DW-guarded:10/T over ROS): window steps and test pulses
    for BURST_S s of machine time (pulse ids), then the pattern off (its acceptance comes before the
    corrector says the burst ended, on progress, the log and /diagnostics) and no test pulse at all
    on the BPM messages from its effective pulse on (every one nominal), no window step after it,
    the beam spent on tests no longer growing, while the whole-line feedback goes on stepping (the
    corrector revision climbs); SIGINT: exit 130, the pattern off, the nominal condition and the last
    line step's kicks on the machine, the summary's `burst` saying when it ended."""
    lis, nominal = machine["listener"], machine["nominal_population"]
    seen = {}

    def pattern_acks():
        return [a for a in map(lambda m: json.loads(m.data), lis.snapshot(cv.TOPIC_REQUEST_ACK))
                if a["topic"].endswith(cv.TOPIC_TEST_PATTERN) and a["accepted"]]

    def burst_message():
        return next((d for d in map(lambda m: json.loads(m.data), lis.snapshot(cv.TOPIC_PROGRESS))
                     if d.get("event") == "burst_ended"), None)

    def hold_then_stop(dw, lis):
        seen["burst"] = lis.wait_for(lambda: burst_message() or dw.poll() is not None, 300, "the burst's end")
        assert dw.poll() is None, f"dw_corrector ended early (status {dw.returncode}):\n{dw.log_path.read_text()}"
        seen["acks"] = pattern_acks()  # on, then off: both before the corrector said the burst ended
        seen["rev"] = _readback(lis)[0]
        # the line feedback goes on: 10 more kick changes; and 300 pulses after the pattern's end
        lis.wait_for(lambda: _readback(lis)[0] >= seen["rev"] + 10, 120, "line steps after the burst")
        off = int(seen["acks"][-1]["effective_pulse"])
        lis.wait_for(lambda: cv.decode_bpm(lis.latest(cv.TOPIC_BPM_Y)).pulse_id >= off + 300, 120,
                     "300 pulses after the pattern went off")
        dw.send_signal(signal.SIGINT)

    params = dict(FEEDBACK, feedback_line_every=10, feedback_window_reference="target", feedback_burst_s=BURST_S)
    try:
        out = run_corrector(machine, params, during=hold_then_stop)
        s, log, burst = out["summary"], out["log"], seen["burst"]
        assert out["rc"] == 130 and s["status"] == "stopped", log[-4000:]
        assert len(seen["acks"]) == 2, seen["acks"]  # the pattern on at the start, off at the burst's end
        on, off = (int(a["effective_pulse"]) for a in seen["acks"])
        # the burst: its machine time by pulse ids (a step boundary at or after T; how far after depends on
        # how many pulses the free-running machine made while a step computed: not bounded here, the
        # in-process test_dw_guarded.py bounds it to one line step)
        assert burst["mode"] == "feedback" and burst["burst_s"] == BURST_S and burst["ended"], burst
        assert burst["machine_pulses"] >= BURST_S * 50, burst
        assert off - on >= BURST_S * 50, (on, off)
        assert s["burst_s"] == BURST_S and s["burst"]["ended"] and s["burst"]["machine_pulses"] == burst["machine_pulses"]
        assert "feedback burst ended after" in log and "holding the golden orbit" in log, log[-4000:]
        assert any(st.name.endswith("dw_corrector/run") and "burst ended" in st.message
                   for a in lis.snapshot(cv.TOPIC_DIAGNOSTICS) for st in a.status)
        # no window step after the burst; the line feedback stepped on through the hold
        steps = [p for p in out["progress"] if "step" in p]
        assert out["progress"].index(burst) == len(out["progress"]) - 1, "a progress message after the burst's end"
        assert len(steps) == burst["steps"] == s["steps"] >= 2, (len(steps), burst, s["steps"])
        assert s["line_steps"] >= burst["line_steps"] + 10, (s["line_steps"], burst)
        # the beam spent on tests stopped growing; its fraction falls
        assert s["beam"]["pulses_test_pattern"] == burst["beam"]["pulses_test_pattern"] > 0, (s["beam"], burst["beam"])
        assert s["beam"]["test_fraction"] < burst["beam"]["test_fraction"], (s["beam"], burst["beam"])
        # the BPM messages: test beams during the burst, every pulse nominal from the pattern's end on
        frames = [f for f in map(cv.decode_bpm, lis.snapshot(cv.TOPIC_BPM_Y)) if f.pulse_id >= on]
        during = [f for f in frames if f.pulse_id < off]
        after = [f for f in frames if f.pulse_id >= off]
        assert [f for f in during if f.state.bunch_population < 0.5 * nominal], "no test pulse in the burst"
        assert len(after) >= 250, len(after)  # a best-effort stream: most of the 300 pulses
        assert all((f.state.bunch_population, f.state.energy_offset, f.state.quad_scale_f, f.state.quad_scale_d)
                   == (nominal, 0.0, 1.0, 1.0) for f in after), [f.state for f in after if f.state.bunch_population
                                                                  != nominal or f.state.energy_offset != 0.0][:3]
        # the stop puts the machine back: pattern off, nominal condition, the last line step's kicks
        assert s.get("test_pattern") == "off" and not s["left"] and "restore_error" not in s, s
        st = _state(lis)
        assert (st.bunch_population, st.energy_offset, st.quad_scale_f, st.quad_scale_d) == (nominal, 0.0, 1.0, 1.0), st
        kicks = (_settings(s, "restored") | _settings(s, "unchanged"))["kicks_y"]
        assert "feedback line step" in kicks["source"], kicks
        _, _, rx, ry = _readback(lis)
        np.testing.assert_array_equal(ry, np.array(kicks["value"]))
        np.testing.assert_array_equal(np.array(s["kicks_y"]), ry)
        _assert_no_test_pulse_after(lis, nominal)
    finally:
        _switch_pattern_off(lis)
        reset_machine(machine)


# ------------------------------------------------------------------ bad configuration
def _run_node(tmp_path, exe, params, timeout=120):
    with ros_helpers.DomainLease() as domain_id:
        env = ros_helpers.base_env() | {"ROS_DOMAIN_ID": str(domain_id), "ROS_LOG_DIR": str(tmp_path / "ros_log")}
        return subprocess.run(node_command(exe, params, allow_module_fallback=False), env=env, cwd=tmp_path,
                              capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("case", ["machine_name", "machine_yaml", "misalignment_file", "log_dir"])
def test_bad_configuration_exits_2(tmp_path, case):
    """linac_sim: an unknown machine, a machine YAML that is not one, a
    missing misalignment_file, a log_dir that cannot be made: exit 2 (bad
    parameters) with the reason, nothing published (was exit 1)."""
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("machine: X\nparameters: [1, 2\n")
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    params = {"machine_name": dict(machine="Z"),
              "machine_yaml": dict(machine=str(bad_yaml)),
              "misalignment_file": dict(machine="A", misalignment_file=str(tmp_path / "none.npz")),
              "log_dir": dict(machine="A", log_dir=str(blocker / "logs"))}[case]
    done = _run_node(tmp_path, "linac_sim", QUICK_START | params | dict(max_pulses=1))
    text = done.stdout + done.stderr
    assert done.returncode == 2, text
    assert "bad parameters" in text and "Traceback" not in text, text
    word = {"machine_name": "'Z'", "machine_yaml": "bad.yaml", "misalignment_file": "none.npz",
            "log_dir": "logs"}[case]
    assert word in text, text


@pytest.mark.parametrize("params, word", [
    (dict(method="XX"), "XX"),
    (dict(mode="feedback", feedback_line_every=1), "feedback_line_every"),
    (dict(mode="feedback", feedback_line_every=10, feedback_window_reference="golden"), "one of zero, target, got 'golden'"),
    (dict(mode="feedback", feedback_window_reference="target"), "needs mode feedback with feedback_line_every > 0"),
    (dict(feedback_line_every=10, feedback_window_reference="target"), "got mode 'procedure'"),
    (dict(mode="feedback", feedback_line_every=10, feedback_burst_s=-1.0), "finite machine time > 0 s, got -1.0"),
    (dict(mode="feedback", feedback_line_every=10, feedback_burst_s=".nan"), "finite machine time > 0 s, got nan"),
    (dict(mode="feedback", feedback_line_every=10, feedback_burst_s=".inf"), "finite machine time > 0 s, got inf"),
    (dict(mode="feedback", feedback_burst_s=30.0), "needs mode feedback with feedback_line_every > 0"),
    (dict(feedback_line_every=10, feedback_burst_s=30.0), "got mode 'procedure'"),
], ids=["method", "line_every_1", "reference_unknown", "target_without_line", "target_in_procedure", "burst_negative",
        "burst_nan", "burst_inf", "burst_without_line", "burst_in_procedure"])
def test_dw_corrector_bad_setting_exits_2(tmp_path, params, word):
    """A bad method, a line feedback of one pulse a step beside DW's test beams (no test pulse
    would ever have a nominal partner of its kicks), an unknown window reference, 'target'
    (DW-guarded) without the line feedback whose golden orbit it steers toward, or a burst
    (feedback_burst_s) that is negative, not finite, or without the line feedback that holds the
    orbit after it: exit 2 with the
    reason, before any machine (no machine runs here: reaching for one would be exit 3)."""
    done = _run_node(tmp_path, "dw_corrector", dict(params, timeout_s=1.0, linger_s=0.0))
    text = done.stdout + done.stderr
    assert done.returncode == 2 and "bad parameters" in text and "Traceback" not in text, text
    assert word in text, text


def test_dw_corrector_feedback_settings_carry_the_window_reference():
    """The node's feedback_* options make the FeedbackSettings run_feedback gets: 'target' with the
    line feedback is DW-guarded (window steps toward the moved golden orbit); the default stays
    'zero' (DW-golden); FeedbackSettings itself refuses 'target' without a line feedback."""
    from clic_vacc.correction.settings import CorrectionSettings
    from clic_vacc_nodes.dw_corrector import NODE_PARAMS, feedback_settings

    opts = {k: default for k, (default, _, _) in NODE_PARAMS.items()} | dict(mode="feedback", feedback_line_every=10)
    golden = (np.zeros(4), np.full(4, 1e-6))
    s = CorrectionSettings()
    fb = feedback_settings(opts, s, golden)
    assert (fb.window_reference, fb.line_every, fb.line_gain) == ("zero", 10, opts["feedback_line_gain"])
    guarded = feedback_settings(opts | dict(feedback_window_reference="target"), s, golden)
    assert guarded.window_reference == "target" and guarded.golden is golden
    assert feedback_settings(opts | dict(feedback_line_every=0), s).line_every is None
    with pytest.raises(ValueError, match="needs the line feedback"):
        feedback_settings(opts | dict(feedback_line_every=0, feedback_window_reference="target"), s)


# ------------------------------------------------------------------ throttled logs and the start-up rule
def test_rejections_are_logged_throttled_and_counted_and_start_up_slots_are_not_missed(tmp_path, machine_yaml):
    """A 50 Hz machine after a clean start has missed no slot (its slow
    first pulses do not count). 40 bad requests: the log and /rosout show
    the first in full and then counts (not 40 lines), /diagnostics counts
    every one (rejected_total)."""
    n_bad = 40
    topics = [(cv.TOPIC_DIAGNOSTICS, DiagnosticArray, cv.DIAGNOSTICS_QOS), (cv.TOPIC_REQUEST_ACK, String, cv.ACK_QOS),
              ("/rosout", Log, rclpy.qos.QoSProfile(depth=1000, durability=rclpy.qos.DurabilityPolicy.TRANSIENT_LOCAL))]
    with running_machine(tmp_path, dict(machine=str(machine_yaml), rate_hz=50.0), topics, name="throttle_lis") as run:
        lis, proc = run["listener"], run["proc"]
        statuses = lis.wait_for(lambda: [kv for _, kv in _diag_statuses(lis, "linac_sim/machine")
                                         if int(kv["pulse_id"]) > 50][:2], 30, "two statuses after 50 pulses")
        assert all(int(kv["missed_pulses"]) == 0 for kv in statuses), statuses
        total0 = int(_diag_statuses(lis, "linac_sim/requests")[-1][1]["rejected_total"])
        pub = lis.publisher(cv.TOPIC_POPULATION, Float64, cv.COMMAND_QOS)
        lis.wait_subscribers(pub)
        for i in range(n_bad):
            n0 = len(lis.snapshot(cv.TOPIC_REQUEST_ACK))
            pub.publish(Float64(data=-1.0 - i))
            lis.wait_for(lambda: len(lis.snapshot(cv.TOPIC_REQUEST_ACK)) > n0, 10, f"rejection {i}")
        lis.wait_for(lambda: any(int(kv["rejected_total"]) - total0 == n_bad
                                 for _, kv in _diag_statuses(lis, "linac_sim/requests")), 10,
                     "every rejection counted on /diagnostics")
        topic = cv.TOPIC_POPULATION

        def log_lines():
            log = proc.log_path.read_text()
            full = [ln for ln in log.splitlines() if f"rejected {topic}:" in ln and "more rejections" not in ln]
            counts = [int(m.group(1)) for m in re.finditer(rf"(\d+) more rejections on {re.escape(topic)} since", log)]
            return (full, counts) if len(full) + sum(counts) == n_bad else None

        full, counts = lis.wait_for(log_lines, 15, "the count line after the interval")
        assert len(full) + len(counts) <= 4, (full, counts)  # 40 rejections in a few lines

        def rosout():
            return [m.msg for m in lis.snapshot("/rosout") if m.name == "linac_sim" and topic in m.msg]
        lis.wait_for(lambda: len(rosout()) >= len(full) + len(counts), 10, "the same lines on /rosout")
        assert len(rosout()) == len(full) + len(counts), rosout()


# ------------------------------------------------------------------ the clean-up rules, on a fake interface
class _FakeLogger:
    def __init__(self):
        self.lines = []

    def info(self, line):
        self.lines.append(("INFO", line))

    def warning(self, line):
        self.lines.append(("WARN", line))

    error = warning


class _FakeNode:
    def __init__(self):
        self.logger = _FakeLogger()

    def get_logger(self):
        return self.logger


class _FakeMachine:
    """What `DwCorrector._restore` asks of a RosMachine; records the requests."""

    def __init__(self, found, kicks, answers=True, others=None):
        from clic_vacc.control.interface import MachineState

        self.stop = None
        self.found = MachineState(*found)
        self.found_kicks = kicks
        self._state = self.found
        self._kicks = kicks
        self.answers, self.others = answers, dict(others or {})
        self.requests = []

    def resync(self):
        if not self.answers:
            from clic_vacc_nodes.ros_machine import MachineTimeout

            raise MachineTimeout("timed out after 4.0 s waiting for a fresh pulse")
        return self._state

    def finish_pending(self):
        self.resync()

    def changed_by_others(self):
        return self.others

    def correctors(self):
        return self._kicks

    def state(self):
        return self._state

    def set_correctors(self, x=None, y=None):
        self.requests.append(("kicks", x, y))
        self._kicks = (self._kicks[0] if x is None else x, self._kicks[1] if y is None else y)

    def set_condition(self, **kw):
        import dataclasses

        self.requests.append(("condition", kw))
        s = self._state
        self._state = dataclasses.replace(
            s, bunch_population=kw.get("bunch_population", s.bunch_population),
            energy_offset=kw.get("energy_offset", s.energy_offset),
            energy_offset_mode=kw.get("energy_offset_mode", s.energy_offset_mode))


def _corrector_with(iface, last_kicks=None):
    from clic_vacc_nodes.dw_corrector import DwCorrector

    dw = DwCorrector.__new__(DwCorrector)
    dw.node, dw.iface, dw.last_kicks, dw._last_step = _FakeNode(), iface, last_kicks, "window 1/3, iteration 0"
    dw._last_log = 0.0
    dw.opts = {"mode": "procedure"}  # the parameters _restore reads (feedback mode also switches the pattern off)
    return dw


@pytest.mark.parametrize("kind", ["pulse ids reset", "revision went back", "second publisher", "duplicate node"])
def test_nothing_is_put_back_after_a_restart_or_with_a_second_machine(kind):
    from clic_vacc.control.pulse_matcher import ForeignChange

    z = np.zeros(3)
    iface = _FakeMachine((6e9, 0.0, 1.0, 1.0, 0), (z, z))
    summary = {}
    _corrector_with(iface, (z + 1e-6, z))._restore(ForeignChange(kind, "x"), summary)
    assert iface.requests == [] and not summary["restored"] and len(summary["left"]) == 6
    assert all(kind in e["why"] for e in summary["left"]), summary["left"]


def test_a_machine_that_does_not_answer_leaves_everything_and_says_why():
    from clic_vacc_nodes.ros_machine import MachineLost

    z = np.zeros(3)
    iface = _FakeMachine((6e9, 0.0, 1.0, 1.0, 0), (z, z), answers=False)
    summary = {}
    dw = _corrector_with(iface, (z + 1e-6, z))
    dw._restore(MachineLost("machine lost"), summary)
    assert iface.requests == [] and not summary["restored"]
    assert {e["setting"] for e in summary["left"]} == {"kicks_x", "kicks_y", "bunch_population", "energy_offset",
                                                       "energy_offset_mode", "quad_scaling"}
    assert all("does not answer" in e["why"] for e in summary["left"])
    assert dw.node.logger.lines[-1][0] == "WARN" and "left kicks_x (the machine does not answer" in \
        dw.node.logger.lines[-1][1]


def test_a_timeout_puts_back_only_what_nobody_else_changed():
    """After a timeout (the machine answers): the x kicks someone else set
    are left, the y kicks and the condition found at start put back."""
    from clic_vacc.control.interface import MachineState
    from clic_vacc_nodes.ros_machine import MachineTimeout

    z = np.zeros(3)
    iface = _FakeMachine((6e9, 0.001, 1.0, 1.0, 0), (z, z), others={"kicks_x": "someone else set it"})
    iface._state = MachineState(6e8, 0.01, 1.0, 1.0, 7, "constant")  # our test beam when the wait timed out
    iface._kicks = (z + 2e-6, z + 3e-6)  # probe kicks (x: someone else's)
    summary = {}
    _corrector_with(iface, (z + 1e-6, z + 1e-6))._restore(MachineTimeout("timed out"), summary)
    assert [e["setting"] for e in summary["left"]] == ["kicks_x"]
    np.testing.assert_array_equal(summary["left"][0]["now"], z + 2e-6)  # left as someone else set it
    assert iface.requests[0][0] == "kicks" and iface.requests[0][1] is None  # y only
    np.testing.assert_array_equal(iface._kicks[1], z + 1e-6)
    s = iface.state()
    assert (s.bunch_population, s.energy_offset, s.energy_offset_mode) == (6e9, 0.001, "injection")
    assert {e["setting"] for e in summary["restored"]} == {"kicks_y", "bunch_population", "energy_offset",
                                                           "energy_offset_mode"}
    assert {e["setting"] for e in summary["unchanged"]} == {"quad_scaling"}


def test_a_stopped_feedback_keeps_the_kicks_of_its_last_line_step():
    """The feedback with the whole-line orbit feedback (feedback_line_every): a stop comes after
    line steps that followed the last window step. The clean-up keeps the kicks of the last line
    step the machine confirmed (reported through run_feedback's `applied`), not those of the last
    window step, which would undo the line feedback's steps since."""
    from clic_vacc.engine.test_pattern import TestPattern
    from clic_vacc_nodes.ros_machine import StopRequested

    class _PatternMachine(_FakeMachine):
        def set_test_pattern(self, pattern):
            self.requests.append(("pattern", pattern))

    z = np.zeros(3)
    iface = _PatternMachine((6e9, 0.0, 1.0, 1.0, 0), (z, z))
    dw = _corrector_with(iface, (z + 1e-6, z + 1e-6))  # the last window step's kicks
    dw.opts, dw.windows = {"mode": "feedback"}, [{"step": 0}]
    for n in (5, 6, 7):  # three line steps after it, each confirmed by the machine
        dw.on_feedback_kicks(dict(kicks_x=z + n * 1e-7, kicks_y=z - n * 1e-7, line_steps=n))
    iface._kicks = (z + 9e-7, z - 9e-7)  # the request the stop interrupted, applied by finish_pending
    summary = {}
    dw._restore(StopRequested("stop"), summary)
    assert dw.line_steps == 7
    assert iface.requests[0] == ("pattern", TestPattern())
    kicks = [r for r in iface.requests if r[0] == "kicks"]
    assert len(kicks) == 1
    np.testing.assert_array_equal(kicks[0][1], z + 7e-7)
    np.testing.assert_array_equal(kicks[0][2], z - 7e-7)
    assert all("line step 7" in e["source"] for e in summary["restored"] if e["setting"].startswith("kicks"))
