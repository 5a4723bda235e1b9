"""End to end: linac_sim + dw_corrector as separate processes, started the way
`ros2 run clic_vacc <exe>` would (test/ros_helpers.py, colcon install), DW
with measured responses on a short linac (machine A up to 20 GeV, ~150 m).

Two runs, each on its own ROS domain:

* ``noisy``: the nominal 0.1 um BPM resolution, free-running machine
  (rate_hz = 0), latency 2 pulses, every topic recorded to MCAP.
  - correction: the final truth vertical emittance growth is reduced by at
    least GROWTH_REDUCTION vs the uncorrected machine (measured: ~1e4-1e5);
  - agreement with offline: the offline run (InProcessMachine +
    run_correction, same seed and settings) is repeated with N_NOISE BPM
    noise realisations; the ROS result must lie within NOISE_SIGMAS standard
    deviations of their mean (plus a 5 % floor). Why a statistical
    tolerance: the ROS machine free-runs, so it consumes a different
    (unrepeatable) part of the noise stream than the offline run, and the
    DW solution moves by ~10 % of the final emittance between noise
    realisations on this machine;
  - the truth emittance the machine published for the final kicks equals
    the in-process Machine's for the same kicks (1e-9 relative: same physics);
  - every message in the MCAP log decodes with rclpy's deserializer.
* ``exact``: bpm_resolution = 0. With no noise the readings are a
  deterministic function of the settings, so the ROS run must reproduce the
  offline kicks to 1e-9 relative (anything else means the interface mixed
  pulses from different states or lost a setpoint).
"""
from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest

import ros_helpers
from test_linac_sim_node import Listener, node_command, start_process, stop_process, write_short_machine

rclpy = pytest.importorskip("rclpy")
from std_msgs.msg import Float64MultiArray, String  # noqa: E402

from clic_vacc_nodes import conversions as cv  # noqa: E402

SEED = 2
LATENCY = 2
PULSES = 1  # per reading (CorrectionSettings.pulses)
GROWTH_REDUCTION = 1000.0
N_NOISE = 4
NOISE_SIGMAS = 4.0
RUN_TIMEOUT_S = 240


def _offline(machine_yaml: Path, bpm_resolution=None, noise_seed=None):
    from clic_vacc.correction import CorrectionSettings, run_correction
    from clic_vacc.interface import InProcessMachine
    from clic_vacc.machine import Machine

    m = Machine(str(machine_yaml), seed=SEED, bpm_resolution=bpm_resolution, noise_seed=noise_seed)
    res = run_correction(InProcessMachine(m, latency=LATENCY), CorrectionSettings(pulses=PULSES))
    t = m.pulse().truth
    return res, t.emittance_x, t.emittance_y


def _truth_for_kicks(machine_yaml: Path, kx, ky):
    from clic_vacc.machine import Machine

    m = Machine(str(machine_yaml), seed=SEED)
    e0 = m.initial_emittance()
    u = m.pulse().truth
    m.set_corrector_kicks(x=kx, y=ky)
    t = m.pulse().truth
    return e0, (u.emittance_x, u.emittance_y), (t.emittance_x, t.emittance_y)


def _run(tmp: Path, machine_yaml: Path, sim_params: dict, log_dir: Path | None):
    """Start linac_sim, then dw_corrector; wait for the corrector to finish."""
    pytest.importorskip("clic_vacc.correction")
    sim_cmd = node_command("linac_sim", dict(machine=str(machine_yaml), seed=SEED, rate_hz=0.0,
                                             latency_pulses=LATENCY, **sim_params,
                                             **({"log_dir": str(log_dir)} if log_dir else {})),
                           allow_module_fallback=False)
    dw_cmd = node_command("dw_corrector", dict(pulses=PULSES, timeout_s=20.0, linger_s=2.0),
                          allow_module_fallback=False)
    with ros_helpers.DomainLease() as domain_id:
        env = ros_helpers.base_env()
        env["ROS_DOMAIN_ID"] = str(domain_id)
        env["ROS_LOG_DIR"] = str(tmp / "ros_log")
        sim = start_process(sim_cmd, env, tmp, "linac_sim.log")
        lis = dw = None
        try:
            lis = Listener(domain_id, "e2e_listener")
            for topic, typ, qos in [(cv.TOPIC_SUMMARY, String, cv.LATCHED_QOS),
                                    (cv.TOPIC_PROGRESS, String, cv.COMMAND_QOS),
                                    (cv.TOPIC_TRUTH_EMITTANCE, Float64MultiArray, cv.STREAM_SUB_QOS),
                                    (cv.TOPIC_BPM_Y, Float64MultiArray, cv.STREAM_SUB_QOS),
                                    (cv.TOPIC_READBACK, Float64MultiArray, cv.LATCHED_QOS)]:
                lis.subscribe(topic, typ, qos, keep=200000)
            lis.wait_for(lambda: lis.latest(cv.TOPIC_BPM_Y), 120, "the machine's first pulse")
            t0 = time.monotonic()
            dw = start_process(dw_cmd, env, tmp, "dw_corrector.log")
            dw.wait(RUN_TIMEOUT_S)
            elapsed = time.monotonic() - t0
            dw_log = dw.log_path.read_text()
            assert dw.returncode == 0, f"dw_corrector exit {dw.returncode}\n{dw_log[-4000:]}"
            summary = json.loads(lis.wait_for(lambda: lis.latest(cv.TOPIC_SUMMARY), 10, "summary").data)
            time.sleep(0.5)  # a few pulses with the final kicks
            data = dict(summary=summary, elapsed=elapsed,
                        progress=[json.loads(m.data) for m in lis.snapshot(cv.TOPIC_PROGRESS)],
                        truth=[cv.from_float_array(m.data) for m in lis.snapshot(cv.TOPIC_TRUTH_EMITTANCE)],
                        frames={f.pulse_id: f for f in map(cv.decode_bpm, lis.snapshot(cv.TOPIC_BPM_Y))},
                        readback=cv.decode_readback(lis.latest(cv.TOPIC_READBACK)), dw_log=dw_log)
        finally:
            if dw is not None and dw.poll() is None:
                stop_process(dw)
            elif dw is not None:
                dw.log_file.close()
            if lis is not None:
                lis.close()
            rc = stop_process(sim)
        sim_log = sim.log_path.read_text()
        assert rc == 0, f"linac_sim exit {rc}\n{sim_log[-3000:]}"
        assert "Traceback" not in sim_log, sim_log[-3000:]
        data["sim_log"] = sim_log
        return data


def _final_truth(data, nominal_population):
    """(eps_x, eps_y) the machine published for pulses under the final kicks
    at the nominal condition (matched to the BPM state tags by pulse id)."""
    rev, applied_at = data["summary"]["corrector_revision"], data["readback"][1]
    from clic_vacc.interface import MachineState

    nominal = MachineState(nominal_population, 0.0, 1.0, 1.0, rev)
    return [(t[1], t[2]) for t in data["truth"]
            if int(t[0]) >= applied_at and int(t[0]) in data["frames"]
            and data["frames"][int(t[0])].state == nominal]


@pytest.fixture(scope="module")
def machine_yaml(tmp_path_factory):
    return write_short_machine(tmp_path_factory.mktemp("e2e_machine"))


@pytest.fixture(scope="module")
def noisy_run(tmp_path_factory, machine_yaml):
    tmp = tmp_path_factory.mktemp("e2e_noisy")
    return _run(tmp, machine_yaml, {}, tmp / "logs") | {"tmp": tmp}


def test_dw_over_ros_reduces_emittance_growth(noisy_run, machine_yaml):
    s = noisy_run["summary"]
    assert s["status"] == "done" and s["stopped"] is False
    assert s["method"] == "DW" and s["response"] == "measured"
    prog = noisy_run["progress"]
    assert prog and {p["window"] for p in prog} == set(range(prog[0]["n_windows"]))
    for p in prog:
        for k in ("window", "n_windows", "iteration", "first_corrector", "last_corrector", "residual_before",
                  "residual_after", "pulses_used", "kicks_x", "kicks_y", "corrector_names"):
            assert k in p, k
    kx, ky = np.array(s["kicks_x"]), np.array(s["kicks_y"])
    np.testing.assert_array_equal(kx, noisy_run["readback"][2])  # summary = applied (readback)
    np.testing.assert_array_equal(ky, noisy_run["readback"][3])
    (e0x, e0y), (ux, uy), (cx, cy) = _truth_for_kicks(machine_yaml, kx, ky)
    from clic_vacc.config import load_machine_config

    final = _final_truth(noisy_run, load_machine_config(str(machine_yaml)).bunch_population)
    assert final, "no truth emittance under the final kicks"
    for ex, ey in final:
        # same physics: the machine's truth for the final kicks = the in-process Machine's
        assert ey == pytest.approx(cy, rel=1e-9) and ex == pytest.approx(cx, rel=1e-9)
    growth_unc, growth_cor = uy - e0y, cy - e0y
    print(f"\nROS DW: gamma eps_y {e0y:.4g} -> uncorrected {uy:.4g}, corrected {cy:.4g} m rad; "
          f"growth reduced {growth_unc / growth_cor:.3g}x in {noisy_run['elapsed']:.1f} s, "
          f"{s['pulses_used']} pulses used ({s['pulses_elapsed']} elapsed, {s['pulses_discarded']} discarded)")
    assert growth_cor > 0
    assert growth_unc / growth_cor >= GROWTH_REDUCTION


def test_dw_over_ros_matches_offline_within_noise(noisy_run, machine_yaml):
    s = noisy_run["summary"]
    _, _, (cx, cy) = _truth_for_kicks(machine_yaml, np.array(s["kicks_x"]), np.array(s["kicks_y"]))
    off = [_offline(machine_yaml, noise_seed=100 + i) for i in range(N_NOISE)]
    ey = np.array([o[2] for o in off])
    ex = np.array([o[1] for o in off])
    # pulse accounting: the same measurements as offline, except that
    # RosMachine skips a set_condition to the state the machine already has
    # (the final return to nominal) where InProcessMachine settles LATENCY pulses
    assert off[0][0].pulses_used - LATENCY <= s["pulses_used"] <= off[0][0].pulses_used
    for ros, ens, name in ((cy, ey, "y"), (cx, ex, "x")):
        tol = NOISE_SIGMAS * ens.std(ddof=1) + 0.05 * ens.mean()
        print(f"eps_{name}: ROS {ros:.4g}, offline {ens.mean():.4g} +- {ens.std(ddof=1):.2g} (tol {tol:.2g})")
        assert abs(ros - ens.mean()) <= tol


def test_mcap_log_decodes(noisy_run):
    from rclpy.serialization import deserialize_message

    from clic_vacc.mcap_log import read_log
    from clic_vacc_nodes import ros_schema

    logs = sorted((noisy_run["tmp"] / "logs").glob("*.mcap"))
    assert len(logs) == 1, logs
    counts: dict[str, int] = {}
    types = {}
    for m in read_log(logs[0]):
        typ = types.setdefault(m.type_name, ros_schema.import_message_type(m.type_name))
        deserialize_message(m.data, typ)  # raises on bad CDR
        counts[m.topic] = counts.get(m.topic, 0) + 1
    for topic in (cv.TOPIC_LAYOUT, cv.TOPIC_MACHINE_CONFIG, cv.TOPIC_BPM_X, cv.TOPIC_BPM_Y, cv.TOPIC_READBACK,
                  cv.TOPIC_SETPOINT_X, cv.TOPIC_SETPOINT_Y, cv.TOPIC_POPULATION, cv.TOPIC_ENERGY_OFFSET,
                  cv.TOPIC_TRUTH_EMITTANCE, cv.TOPIC_DIAGNOSTICS, cv.TOPIC_PROGRESS, cv.TOPIC_SUMMARY):
        assert counts.get(topic, 0) > 0, (topic, counts)
    assert counts[cv.TOPIC_LAYOUT] == 1 and counts[cv.TOPIC_MACHINE_CONFIG] == 1


def test_dw_over_ros_without_noise_equals_offline(tmp_path, machine_yaml):
    data = _run(tmp_path, machine_yaml, {"bpm_resolution": 0.0}, None)
    s = data["summary"]
    assert s["status"] == "done"
    res, ex, ey = _offline(machine_yaml, bpm_resolution=0.0)
    kx, ky = np.array(s["kicks_x"]), np.array(s["kicks_y"])
    scale = max(np.abs(res.kicks_y).max(), np.abs(res.kicks_x).max())
    assert np.abs(kx - res.kicks_x).max() <= 1e-9 * scale
    assert np.abs(ky - res.kicks_y).max() <= 1e-9 * scale
    assert res.pulses_used - LATENCY <= s["pulses_used"] <= res.pulses_used
    _, _, (cx, cy) = _truth_for_kicks(machine_yaml, kx, ky)
    assert cy == pytest.approx(ey, rel=1e-6) and cx == pytest.approx(ex, rel=1e-6)


def test_dw_corrector_sigint_stops_after_current_step(tmp_path, machine_yaml):
    """SIGINT during the run: the corrector finishes the window iteration it is
    in, returns the machine to nominal, and the summary says stopped and
    lists the applied kicks (= the machine's readback)."""
    pytest.importorskip("clic_vacc.correction")
    from clic_vacc.config import load_machine_config
    from clic_vacc.interface import MachineState

    sim_cmd = node_command("linac_sim", dict(machine=str(machine_yaml), seed=SEED, rate_hz=0.0,
                                             latency_pulses=LATENCY), allow_module_fallback=False)
    dw_cmd = node_command("dw_corrector", dict(pulses=PULSES, linger_s=2.0), allow_module_fallback=False)
    with ros_helpers.DomainLease() as domain_id:
        env = ros_helpers.base_env()
        env["ROS_DOMAIN_ID"] = str(domain_id)
        env["ROS_LOG_DIR"] = str(tmp_path / "ros_log")
        sim = start_process(sim_cmd, env, tmp_path, "linac_sim.log")
        lis = dw = None
        try:
            lis = Listener(domain_id, "e2e_sigint")
            for topic, typ, qos in [(cv.TOPIC_SUMMARY, String, cv.LATCHED_QOS),
                                    (cv.TOPIC_PROGRESS, String, cv.COMMAND_QOS),
                                    (cv.TOPIC_BPM_Y, Float64MultiArray, cv.STREAM_SUB_QOS),
                                    (cv.TOPIC_READBACK, Float64MultiArray, cv.LATCHED_QOS)]:
                lis.subscribe(topic, typ, qos)
            lis.wait_for(lambda: lis.latest(cv.TOPIC_BPM_Y), 120, "the machine's first pulse")
            dw = start_process(dw_cmd, env, tmp_path, "dw_corrector.log")
            lis.wait_for(lambda: lis.latest(cv.TOPIC_PROGRESS), 120, "the first progress message")
            dw.send_signal(signal.SIGINT)
            rc = dw.wait(60)
            log = dw.log_path.read_text()
            assert rc == 0, log
            assert "Traceback" not in log and "terminate called" not in log, log
            s = json.loads(lis.wait_for(lambda: lis.latest(cv.TOPIC_SUMMARY), 10, "summary").data)
            assert s["status"] == "stopped" and s["stopped"] is True
            n_windows = json.loads(lis.latest(cv.TOPIC_PROGRESS).data)["n_windows"]
            assert 1 <= len(s["windows"]) < n_windows
            time.sleep(0.2)
            rev, _, rx, ry = cv.decode_readback(lis.latest(cv.TOPIC_READBACK))
            assert rev == s["corrector_revision"]
            np.testing.assert_array_equal(np.array(s["kicks_x"]), rx)
            np.testing.assert_array_equal(np.array(s["kicks_y"]), ry)
            last = cv.decode_bpm(lis.latest(cv.TOPIC_BPM_Y)).state
            assert last == MachineState(load_machine_config(str(machine_yaml)).bunch_population, 0.0, 1.0, 1.0, rev)
        finally:
            if dw is not None:
                stop_process(dw)
            if lis is not None:
                lis.close()
            assert stop_process(sim) == 0


def test_dw_corrector_times_out_without_machine(tmp_path, repo_root):
    """No machine on the domain: exit status 3 after timeout_s, with the
    reason on /diagnostics and in the summary (config/dw_corrector.yaml)."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    # timeout_s leaves discovery (which can take ~3 s on localhost) time to match
    # the listener before the volatile diagnostics are published
    cmd = node_command("dw_corrector", dict(timeout_s=6.0, linger_s=1.0), allow_module_fallback=False,
                       params_file=repo_root / "config" / "dw_corrector.yaml")
    with ros_helpers.DomainLease() as domain_id:
        env = ros_helpers.base_env()
        env["ROS_DOMAIN_ID"] = str(domain_id)
        env["ROS_LOG_DIR"] = str(tmp_path / "ros_log")
        lis = Listener(domain_id, "e2e_timeout")
        try:
            lis.subscribe(cv.TOPIC_DIAGNOSTICS, DiagnosticArray, cv.DIAGNOSTICS_QOS)
            lis.subscribe(cv.TOPIC_SUMMARY, String, cv.LATCHED_QOS)
            dw = start_process(cmd, env, tmp_path, "dw_corrector.log")
            rc = dw.wait(120)
            log = dw.log_path.read_text()
            dw.log_file.close()
            assert rc == 3, log
            assert "timed out" in log and "Traceback" not in log, log
            errors = lis.wait_for(lambda: [st.message for a in lis.snapshot(cv.TOPIC_DIAGNOSTICS)
                                           for st in a.status if st.level == DiagnosticStatus.ERROR],
                                  10, f"an ERROR on /diagnostics (got {lis.snapshot(cv.TOPIC_DIAGNOSTICS)}, "
                                      f"summary {lis.latest(cv.TOPIC_SUMMARY)})")
            assert any("timed out" in e and "/clic/layout" in e for e in errors), errors
            s = json.loads(lis.wait_for(lambda: lis.latest(cv.TOPIC_SUMMARY), 10, "summary").data)
            assert s["status"] == "timeout"
        finally:
            lis.close()
