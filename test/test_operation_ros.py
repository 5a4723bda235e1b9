"""The interleaved DW feedback over ROS: linac_sim on a moving short machine and
`dw_corrector --ros-args -p mode:=feedback`, stopped with SIGINT.

The machine (A cut at 20 GeV, ATL 1e-13 m^2/(s m): an accelerated test scenario,
see test_operation.py) starts uncorrected; the feedback, learning everything from
the topics, brings the truth emittance of the nominal pulses down while the machine
moves; the BPM messages carry the test beams' tags; SIGINT ends it with exit 130,
the pattern switched off and the kicks known (the fault contract of the procedure).
"""
from __future__ import annotations

import json
import signal
from pathlib import Path

import numpy as np
import pytest
import yaml

from test_linac_sim_node import CORRECTION_TOPICS, node_command, running_machine, start_process, stop_process
import ros_helpers  # noqa: F401

import rclpy  # noqa: E402,F401 - a dependency (requirements.txt)
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from clic_vacc_nodes import conversions as cv  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(900)]
STEPS = 40  # feedback window steps before the SIGINT
TOPICS = CORRECTION_TOPICS + [(cv.TOPIC_TRUTH_EMITTANCE, Float64MultiArray, cv.STREAM_SUB_QOS),
                              (cv.TOPIC_BPM_Y, Float64MultiArray, cv.STREAM_SUB_QOS),
                              (cv.TOPIC_READBACK, Float64MultiArray, cv.LATCHED_QOS),
                              (cv.TOPIC_DIAGNOSTICS, DiagnosticArray, cv.DIAGNOSTICS_QOS)]


def moving_short_machine(directory: Path) -> Path:
    from clic_vacc.engine.config import MACHINE_DIR

    with open(Path(MACHINE_DIR) / "A.yaml", encoding="utf-8") as fh:
        doc = yaml.safe_load(fh)
    doc["machine"] = "A-short-moving"
    doc["parameters"]["final_energy"]["value"] = 20e9
    doc["parameters"]["ground_motion_atl"]["value"] = 1e-13
    path = Path(directory) / "machine_moving.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


@pytest.mark.parametrize("line_every, reference", [(0, "zero"), (10, "zero"), (10, "target")],
                         ids=["window-steps", "with-line-feedback", "guarded"])
def test_feedback_over_ros(tmp_path, line_every, reference):
    """The feedback over ROS on the drifting short A from the uncorrected machine; with_line_feedback:
    the whole-line golden-orbit feedback beside it (DW-golden), its steps counted in the summary;
    guarded: the same with feedback_window_reference 'target' (DW-guarded)."""
    machine = moving_short_machine(tmp_path)
    # a fixed pulse rate: free running (rate_hz 0), the machine time per feedback step depended on the
    # box's load (the line feedback's many kick changes under 4 CPU-bound jobs on 2 cores: 9x down, not 10x)
    params = dict(machine=str(machine), seed=1, rate_hz=100.0, latency_pulses=1)
    with running_machine(tmp_path, params, TOPICS, name="feedback_listener", keep=400000,
                         allow_module_fallback=False) as run:
        lis = run["listener"]
        first = lis.wait_for(lambda: lis.latest(cv.TOPIC_TRUTH_EMITTANCE), 60, "truth")
        e_start = cv.from_float_array(first.data)[2]
        cmd = node_command("dw_corrector", dict(mode="feedback", feedback_every=10, feedback_averages=2,
                                                feedback_gain=0.5, feedback_line_every=line_every, timeout_s=20.0,
                                                linger_s=2.0, feedback_window_reference=reference),
                           allow_module_fallback=False)
        dw = start_process(cmd, run["env"], run["tmp"], "dw_corrector.log")
        try:
            lis.wait_for(lambda: len(lis.snapshot(cv.TOPIC_PROGRESS)) >= STEPS or dw.poll() is not None, 600,
                         f"{STEPS} feedback steps")
            assert dw.poll() is None, dw.log_path.read_text()[-4000:]
            dw.send_signal(signal.SIGINT)
            dw.wait(60)
        finally:
            stop_process(dw)  # an exited process: its exit status, the log closed
        log = dw.log_path.read_text()
        summary = json.loads(lis.wait_for(lambda: lis.latest(cv.TOPIC_SUMMARY), 30, "summary").data)
        assert dw.returncode == 130, log[-4000:]
        assert summary["status"] == "stopped" and summary["mode"] == "feedback", summary
        assert summary.get("test_pattern") == "off", summary
        # the summary's beam account and step count, also after the stop that ends every feedback
        assert summary["steps"] >= STEPS and summary["beam"]["test_fraction"] == pytest.approx(0.1, abs=0.02), summary
        if line_every:  # a line step every 10 pulses, a window step every 40 (2 cycles of 2 test beams at 1/10)
            assert summary["line_steps"] >= 3 * summary["steps"], summary
            assert "whole-line orbit feedback every 10 pulses" in log
            # which trajectory reference the window steps ran (the wiring itself: test_fault_contract.py)
            assert f"(feedback_window_reference '{reference}')" in log, log[-4000:]
        else:
            assert summary["line_steps"] == 0, summary
        assert summary["window_reference"] == reference, summary
        progress = [json.loads(m.data) for m in lis.snapshot(cv.TOPIC_PROGRESS)]
        beam = progress[-1]["beam"]
        assert beam["test_fraction"] == pytest.approx(0.1, abs=0.02), beam
        # the test pulses' own tags were on the BPM messages (population N/10)
        frames = [cv.decode_bpm(m) for m in lis.snapshot(cv.TOPIC_BPM_Y)]
        nominal = max(f.state.bunch_population for f in frames)
        tests = [f for f in frames if f.state.bunch_population < 0.5 * nominal]
        # the pattern's +-1 % at N/10; a pulse at N/10 and p0 may come between the population and the
        # energy-offset request of the start-up response measurement (two requests, two effective pulses)
        offsets = {f.state.energy_offset for f in tests}
        assert tests and {0.01, -0.01} <= offsets <= {0.01, -0.01, 0.0}, offsets
        assert sum(f.state.energy_offset == 0.0 for f in tests) < 0.05 * len(tests)  # transitions only
        # the kicks known: the summary's are the machine's readback
        rev, _, rx, ry = cv.decode_readback(lis.latest(cv.TOPIC_READBACK))
        np.testing.assert_array_equal(np.array(summary["kicks_y"]), ry)
        # the emittance came down while the machine moved (nominal pulses after the stop)

        def settled():
            fr = {f.pulse_id: f for f in map(cv.decode_bpm, lis.snapshot(cv.TOPIC_BPM_Y))}
            t = [cv.from_float_array(m.data) for m in lis.snapshot(cv.TOPIC_TRUTH_EMITTANCE)]
            good = [x[2] for x in t if int(x[0]) in fr and fr[int(x[0])].state.corrector_revision == rev
                    and fr[int(x[0])].state.bunch_population == nominal]
            return good[-1] if good else None

        e_end = lis.wait_for(settled, 30, "nominal pulses under the final kicks")
        print(f"\nfeedback over ROS: gamma eps_y {e_start:.3e} -> {e_end:.3e} m, beam {beam}")
        print(f"window reference {reference}: rms vertical kicks at the stop {np.sqrt(np.mean(ry ** 2)) * 1e6:.2f} urad")
        assert e_end < 0.1 * e_start
