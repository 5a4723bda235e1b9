"""The comparison of bench/online_ros.py (ROS against in-process feedback): window figures and the z score."""
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parent.parent / "bench" / "online_ros.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("online_ros_bench", _PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_window_figures_average_delivered_pulses_of_the_window_only(bench):
    # pulses 1..30; every 10th a test pulse with a large eps; the window is 11..30
    ids = np.arange(1, 31)
    nominal = ids % 10 != 0
    eps = np.where(nominal, ids * 1e-9, 1.0)
    f = bench.window_figures(ids, nominal, eps, first_pulse=11, n_pulses=20, end_pulses=5)
    delivered = [i for i in range(11, 31) if i % 10]
    assert f["mean"] == pytest.approx(np.mean(delivered) * 1e-9)
    assert f["end"] == pytest.approx(np.mean([26, 27, 28, 29]) * 1e-9)  # 30 is a test pulse
    assert (f["delivered"], f["tests"], f["lost"], f["missing"]) == (18, 2, 0, 0)
    assert f["test_fraction"] == pytest.approx(0.1)


def test_window_figures_count_missing_and_lost_pulses(bench):
    ids = np.array([5, 6, 8, 9, 12])  # 7 never recorded, 12 outside the window 5..9
    nominal = np.array([True, True, True, False, True])
    eps = np.array([1.0, math.nan, 3.0, 100.0, 50.0])
    f = bench.window_figures(ids, nominal, eps, first_pulse=5, n_pulses=5, end_pulses=2)
    assert f["mean"] == pytest.approx(2.0)  # pulses 5 and 8; 6 lost, 9 a test pulse
    assert f["end"] == pytest.approx(3.0)  # the last two ids, 8 and 9: only 8 delivered
    assert (f["delivered"], f["tests"], f["lost"], f["missing"]) == (3, 1, 1, 1)
    assert f["test_fraction"] == pytest.approx(1 / 4)


def test_window_figures_refuse_bad_input(bench):
    with pytest.raises(ValueError, match="end_pulses"):
        bench.window_figures([1], [True], [1.0], 1, 5, 6)
    with pytest.raises(ValueError, match="twice"):
        bench.window_figures([1, 1], [True, True], [1.0, 1.0], 1, 5, 1)
    with pytest.raises(ValueError, match="one entry"):
        bench.window_figures([1, 2], [True], [1.0], 1, 5, 1)


def test_agreement_is_the_distance_in_sample_standard_deviations(bench):
    mean, spread, z = bench.agreement(13.0, [9.0, 10.0, 11.0])
    assert (mean, spread) == (pytest.approx(10.0), pytest.approx(1.0))
    assert z == pytest.approx(3.0)
    assert bench.agreement(7.0, [9.0, 10.0, 11.0])[2] == pytest.approx(-3.0)
    with pytest.raises(ValueError, match="spread"):
        bench.agreement(1.0, [2.0, 2.0])
    with pytest.raises(ValueError, match=">= 2"):
        bench.agreement(1.0, [2.0])


def test_arguments_default_to_the_window_steps_alone(bench):
    a = bench.parse_args([])
    assert (a.line_every, a.gain) == (0, 0.3)  # today's feedback, unchanged
    assert bench.line_settings(a) == {}
    assert a.final_energy == 20e9 and bench.parse_args(["--machine-full"]).final_energy is None


def test_line_every_runs_dw_golden_line_feedback(bench):
    from clic_vacc.correction.strategies import DW_GOLDEN_GAIN, LINE_GAIN
    from clic_vacc.studies.operation import GOLDEN_PULSES

    a = bench.parse_args(["--line-every", "10"])
    assert (a.gain, a.line_gain, a.golden_pulses) == (DW_GOLDEN_GAIN, LINE_GAIN, GOLDEN_PULSES)
    assert bench.line_settings(a) == dict(line_every=10, line_gain=LINE_GAIN, window_reference="zero")
    assert (a.window_reference, a.burst_s, bench.burst_pulses(a)) == ("zero", 0.0, 0)  # DW-golden, no burst
    a = bench.parse_args(["--line-every", "5", "--gain", "0.2", "--line-gain", "0.3", "--golden-pulses", "20"])
    assert (a.gain, bench.line_settings(a), a.golden_pulses) == (0.2, dict(line_every=5, line_gain=0.3,
                                                                            window_reference="zero"), 20)


def test_window_reference_and_burst_run_dw_guarded_and_its_bursts(bench):
    a = bench.parse_args(["--line-every", "10", "--window-reference", "target", "--burst-s", "4"])
    assert bench.line_settings(a)["window_reference"] == "target"
    assert bench.burst_pulses(a) == 200  # 4 s at 50 Hz, as dw_corrector's feedback_burst_s


@pytest.mark.parametrize("argv, what", [(["--line-every", "1"], "--line-every"), (["--line-every", "-2"], "--line-every"),
                                        (["--line-every", "10", "--line-gain", "0"], "--line-gain"),
                                        (["--line-every", "10", "--golden-pulses", "0"], "--golden-pulses"),
                                        (["--runs", "1"], "--runs"),
                                        (["--window-reference", "target"], "--window-reference"),
                                        (["--line-every", "10", "--window-reference", "golden"], "--window-reference"),
                                        (["--burst-s", "30"], "--burst-s"),
                                        (["--line-every", "10", "--burst-s", "-1"], "--burst-s"),
                                        (["--line-every", "10", "--burst-s", "nan"], "--burst-s")])
def test_bad_arguments_are_refused(bench, argv, what, capsys):
    with pytest.raises(SystemExit) as exc:
        bench.parse_args(argv)
    assert exc.value.code == 2
    assert what in capsys.readouterr().err


def _ack(topic, effective, accepted=True):
    return dict(topic=topic, accepted=accepted, effective_pulse=effective)


def test_ros_timing_is_the_correctors_accepted_requests_in_order(bench):
    from clic_vacc.control import requests as rq

    record = dict(kicks_pulse=3, connect_pulse=10, requests=[
        _ack("/clic/corrector/setpoint_x", 3), _ack("/clic/corrector/setpoint_y", 3),  # the bench's start kicks
        _ack("/clic/corrector/setpoint_named", 120), _ack("/clic/corrector/setpoint_named", 121, accepted=False),
        _ack("/clic/beam/energy_offset", 130), _ack("/clic/beam/bunch_population", 130),
        _ack("/clic/beam/test_pattern", 140)])
    t = bench.ros_timing(record)
    assert (t["kicks_pulse"], t["connect_pulse"]) == (3, 10)
    assert t["requests"] == [(rq.NAMED, 120), (rq.ENERGY_OFFSET, 130), (rq.POPULATION, 130), (rq.TEST_PATTERN, 140)]
    with pytest.raises(ValueError, match="not a request topic"):
        bench.ros_timing(dict(record, requests=[_ack("/clic/bpm/y", 20)]))


@pytest.fixture(scope="module")
def short_machine(bench):
    from clic_vacc.engine.machine import Machine

    return lambda: Machine(bench.config_of(bench.parse_args([])), seed=1)


def test_ros_timed_machine_applies_each_request_at_its_recorded_pulse(bench, short_machine):
    from clic_vacc.control import requests as rq

    m = short_machine()
    iface = bench.ros_timed_class()(m, dict(requests=[(rq.NAMED, 7), (rq.POPULATION, 12), (rq.ENERGY_OFFSET, 20),
                                                      (rq.POPULATION, 20), (rq.TEST_PATTERN, 40)]))
    kx, ky = (np.asarray(v, dtype=float) for v in iface.correctors())
    iface.set_correctors(x=kx + 1e-6, y=ky)
    a = iface.acquire(2)
    assert a.pulse_ids == [7, 8]  # pulses 1..6 went by under the old kicks, as while the request travelled
    np.testing.assert_array_equal(iface.correctors()[0], kx + 1e-6)
    iface.set_condition(bunch_population=0.9 * m.cfg.bunch_population)
    assert iface.acquire(1).pulse_ids == [12]
    iface.set_condition(bunch_population=0.9 * m.cfg.bunch_population)  # unchanged: no request (none recorded)
    assert (iface.replayed, iface.idled) == (2, 9)
    # two settings, two requests (acknowledged in any order), one pulse
    iface.set_condition(bunch_population=m.cfg.bunch_population, energy_offset=0.001)
    assert iface.acquire(1).pulse_ids == [20]
    assert (iface.replayed, iface.idled, iface.recorded) == (4, 16, [(rq.TEST_PATTERN, 40)])
    iface.set_correctors(x=kx, y=ky)  # the record's next request is another kind: the record ends, at once
    assert iface.acquire(1).pulse_ids == [21]
    assert (iface.replayed, iface.recorded, iface.unreplayed) == (4, [], 1)


def test_ros_timed_machine_refuses_a_pulse_that_has_passed(bench, short_machine):
    from clic_vacc.control import requests as rq

    iface = bench.ros_timed_class()(short_machine(), dict(requests=[(rq.NAMED, 2)]))
    iface.acquire(3)
    kx, ky = iface.correctors()
    with pytest.raises(RuntimeError, match="parted"):
        iface.set_correctors(x=np.asarray(kx) + 1e-6, y=ky)
