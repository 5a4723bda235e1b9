"""The node plumbing shared by every executable: run_main's exit statuses,
dw_corrector's mapping of outcomes to exit statuses, the domain lease."""
from __future__ import annotations

import os

import pytest

import rclpy  # pinned in requirements.txt: missing is a broken venv, not a skip

import ros_helpers

from clic_vacc_nodes.node_main import EXIT_PARAMS, BadParameters, NodeExit, run_main  # noqa: E402

pytestmark = pytest.mark.ros  # rclpy sessions and node plumbing


@pytest.mark.parametrize("outcome, rc, stderr", [
    (0, 0, ""),
    (7, 7, ""),
    (NodeExit("refusing to start: taken", 3), 3, "t: refusing to start: taken"),
    (BadParameters("bad parameters: gain"), EXIT_PARAMS, "bad parameters: gain"),
    (RuntimeError("boom"), 1, "t: error: RuntimeError: boom"),
    (KeyboardInterrupt(), 130, ""),  # a signal: session.interrupted_rc
])
def test_run_main_exit_status_and_clean_shutdown(isolated_ros_env, capsys, outcome, rc, stderr):
    closed = []

    def body(session):
        session.interrupted_rc = 130
        node = session.add(rclpy.create_node("t_node"))
        session.on_close(lambda: closed.append(node.get_name()))
        if isinstance(outcome, BaseException):
            raise outcome
        return outcome

    assert run_main("t", ["t"], body, own_signals=True) == rc
    assert stderr in capsys.readouterr().err
    assert closed == ["t_node"] and not rclpy.ok()  # closed, then ROS shut down, whatever ended the body


def test_parameter_exceptions_exit_2_with_the_reason(isolated_ros_env, capsys):
    from clic_vacc_nodes import conversions as cv

    def body(session):
        node = session.add(rclpy.create_node("p_node", cli_args=["--ros-args", "-p", "rate:=-1.0"]))
        node.declare_parameter("rate", 1.0, cv.parameter_descriptor("rate", 1.0, "r", (0.0, 10.0)))
        return 0

    assert run_main("p", ["p"], body, own_signals=True) == EXIT_PARAMS
    assert "p: bad parameters:" in capsys.readouterr().err


def test_dw_corrector_exit_statuses():
    from clic_vacc.control.pulse_matcher import FOREIGN_CONDITION, ForeignChange
    from clic_vacc_nodes.dw_corrector import EXIT_CODES, exit_status
    from clic_vacc_nodes.ros_machine import MachineLost, MachineTimeout, StopRequested

    got = {exit_status(None), exit_status(None, stopped=True), exit_status(StopRequested()),
           exit_status(KeyboardInterrupt()), exit_status(ForeignChange(FOREIGN_CONDITION, "x")),
           exit_status(MachineLost("x")), exit_status(MachineTimeout("x")), exit_status(ValueError())}
    assert got == {("done", 0), ("stopped", 130), ("aborted", 130), ("foreign_change", 5),
                   ("machine_lost", 4), ("timeout", 3), ("error", 1)}
    documented = {code for _, code, _ in EXIT_CODES}
    assert {code for _, code in got} | {EXIT_PARAMS} == documented


def test_private_domain_leases_unless_the_caller_chose(monkeypatch):
    from clic_vacc_nodes.node_processes import DOMAIN_MAX, DOMAIN_MIN, DomainLease, private_domain

    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    with private_domain() as env:
        leased = int(env["ROS_DOMAIN_ID"])
        assert DOMAIN_MIN <= leased <= DOMAIN_MAX and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
        with DomainLease() as other:
            assert other != leased  # held while the block runs
    with private_domain(dict(os.environ, ROS_DOMAIN_ID="42")) as env:
        assert env["ROS_DOMAIN_ID"] == "42"


def test_dw_corrector_heartbeat_logs_counts_and_the_missed_pulse_rate(monkeypatch):
    """Between window iterations dw_corrector logs at least every HEARTBEAT_S:
    the window it works on, pulses used/elapsed/discarded/missed and the
    missed-pulse rate (the first 7-20 s of a full-linac run were silent)."""
    import threading
    import time
    from types import SimpleNamespace

    from clic_vacc_nodes import dw_corrector as dw

    lines = []
    node = SimpleNamespace(get_logger=lambda: SimpleNamespace(info=lines.append))
    monkeypatch.setattr(dw, "HEARTBEAT_S", 0.2)
    c = dw.DwCorrector.__new__(dw.DwCorrector)  # no ROS: only the logging parts
    c.node, c.windows, c.n_windows, c._last_log = node, [], 4, time.monotonic()
    c.burst_end, c.line_steps = None, 0  # as __init__ sets them (a feedback burst not ended)
    c.iface = SimpleNamespace(pulses_used=lambda: 120, pulses_elapsed=lambda: 300, discarded=0,
                              missed=lambda: (15, 0.05))
    done = threading.Event()
    t = threading.Thread(target=c._heartbeat, args=(done,))
    t.start()
    try:
        ros_helpers.wait_until(lambda: len(lines) >= 2, 10, "two heartbeat lines")
        # after a feedback burst's end (feedback_burst_s) the line says the orbit is held, not a window
        c.line_steps, c.burst_end = 12, dict(ended=True)
        held = ros_helpers.wait_until(lambda: [ln for ln in lines if ln.startswith("holding")], 10,
                                      "a heartbeat line after the burst")
    finally:
        done.set()
    t.join(2.0)
    assert not t.is_alive()
    assert len(lines) >= 2, lines
    assert lines[0] == ("working on window 1/4: 120 pulses used, 300 elapsed, 0 discarded, "
                        "15 missed (5.00 % missed-pulse rate)")
    assert held[0] == ("holding the golden orbit (12 line steps; the burst ended): 120 pulses used, 300 elapsed, "
                       "0 discarded, 15 missed (5.00 % missed-pulse rate)"), held


def test_nodes_run_with_one_thread_per_native_pool():
    """The nodes share 2 cores (issue 9): BLAS/OpenMP pools limited to one
    thread, and no numba kernel is parallel (its pool never starts)."""
    import inspect

    from threadpoolctl import threadpool_info

    from clic_vacc.engine import kernels
    from clic_vacc_nodes.node_main import limit_thread_pools

    limiter = limit_thread_pools()
    try:
        assert all(p["num_threads"] == 1 for p in threadpool_info()), threadpool_info()
    finally:
        limiter.restore_original_limits()
    src = inspect.getsource(kernels)
    assert "prange" not in src and "parallel=True" not in src


def test_a_thread_left_running_ends_the_process_after_the_close_callbacks(isolated_ros_env, tmp_path):
    """A daemon thread still in native work (numba compiling a model build)
    must not run while the interpreter tears down: the process ends right
    after the close callbacks, with the body's status."""
    import subprocess
    import sys

    script = tmp_path / "left.py"
    script.write_text(
        "import atexit, sys, threading, time\n"
        "from clic_vacc_nodes.node_main import run_main\n"
        "atexit.register(lambda: print('interpreter teardown', flush=True))\n"
        "def body(session):\n"
        "    session.on_close(lambda: print('log closed', flush=True))\n"
        "    threading.Thread(target=lambda: time.sleep(3600), name='linear-model-builder', daemon=True).start()\n"
        "    return 7\n"
        "sys.exit(run_main('t', ['t'], body, own_signals=True, exit_if_threads_left=True))\n")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120,
                          env=isolated_ros_env)
    assert done.returncode == 7, done.stderr
    assert "log closed" in done.stdout and "interpreter teardown" not in done.stdout
    assert "t: exiting while thread(s) linear-model-builder still run" in done.stderr
