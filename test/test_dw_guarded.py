"""DW-guarded:k, DW-golden:k whose window steps steer their trajectory term toward the line
feedback's golden orbit (as the earlier steps moved it) instead of toward zero
(FeedbackSettings.window_reference 'target'; docs/operation.md, "The DW-golden runaway").

Short A (cut at 20 GeV: 32 correctors, 78 BPMs), static, the wake-free model's responses: the
name parses and bad values are refused before a pulse; DW-golden is unchanged (the same kicks
with the default spelled out, and different from DW-guarded's); a guarded step at the target is
the difference terms' step alone; and beside the line feedback, steps with (almost) nothing but
the trajectory term pull the held orbit toward the BPM centres in DW-golden and not in DW-guarded;
a burst (DW-guarded:k/T) is DW-guarded for T s and then the line feedback alone, holding the
orbit the steps reached.
"""
import numpy as np
import pytest

from clic_vacc.control.in_process import InProcessMachine
from clic_vacc.correction.feedback import FeedbackSettings, _window_step, run_feedback
from clic_vacc.correction.settings import NOMINAL, CorrectionSettings
from clic_vacc.correction.solver import solve_window, windows_for
from clic_vacc.correction.strategies import LINE_GAIN, LINE_PULSES, Strategy, StrategyError, run_strategy
from clic_vacc.engine.config import load_machine_config
from clic_vacc.engine.machine import Machine
from clic_vacc.studies.operation import OperationTask, make_operation_tasks

SHORT = {"final_energy": 20e9}


def _short():
    return InProcessMachine(Machine(load_machine_config("A", **SHORT), seed=1, noise_seed=7))


def _responses(iface, settings):
    from clic_vacc.correction.feedback import measure_responses

    conds = [NOMINAL] + [c for c, _ in settings.terms(iface.layout.bpm_resolution)]
    return measure_responses(iface, settings, conds)


def test_the_name_parses_and_bad_values_are_refused_before_a_pulse():
    s = Strategy.parse("DW-guarded:10")
    assert (s.kind, s.every, s.gain, s.name) == ("DW-guarded", 10, 0.1, "DW-guarded:10")
    assert Strategy.parse(s.name) == s and s.nominal_test_fraction == pytest.approx(0.1)
    assert s.correction_settings().method == "DW"
    for bad in ("DW-guarded:1", "DW-guarded", "DW-guarded:2.5"):
        with pytest.raises(StrategyError):
            Strategy.parse(bad)
    # a burst (k/T): T > 0 s, finite, and only beside the line feedback
    b = Strategy.parse("DW-guarded:10/900")
    assert b.burst_s == 900.0 and b.name == "DW-guarded:10/900" and Strategy.parse(b.name) == b
    for bad, why in (("DW-guarded:10/0", "must be > 0"), ("DW-guarded:10/nan", "must be > 0"),
                     ("DW-guarded:10/x", "not a number"),
                     ("golden-line:10/5", "beside the line feedback"), ("DW-feedback:10/5", "beside the line feedback"),
                     ("periodic-DW:600/5", "beside the line feedback")):
        with pytest.raises(StrategyError, match=why):
            Strategy.parse(bad)
    with pytest.raises(StrategyError, match="gain must be in"):
        Strategy.parse("DW-guarded:10", gain=1.5)
    with pytest.raises(ValueError, match="must be an integer >= 2"):
        make_operation_tasks(["A"], [1], ["DW-guarded:1"], 60.0, machine_overrides=SHORT)
    with pytest.raises(ValueError, match="window_reference must be one of"):
        FeedbackSettings(line_every=10, window_reference="golden")
    with pytest.raises(ValueError, match="needs the line feedback"):
        FeedbackSettings(window_reference="target")
    m = Machine(load_machine_config("A", **SHORT), seed=1)
    iface = InProcessMachine(m)
    with pytest.raises(StrategyError, match="give the golden orbit"):
        run_strategy(iface, s, 100, responses={c: None for c in s.conditions(iface.layout.bpm_resolution)})
    assert iface.pulses_used() == 0 and m.time == 0.0


def test_dw_golden_is_unchanged_and_dw_guarded_is_another_run():
    """DW-golden:10 through run_strategy gives bit for bit the kicks of the feedback run with the
    default (trajectory term toward zero) spelled out, and DW-guarded:10 from the same machine does
    not: the default is the old behaviour, the new one is a different run (with its own resume key)."""
    settings = CorrectionSettings(method="DW", response="wakefree")
    kicks = {}
    for name in ("DW-golden:10", "DW-guarded:10", "explicit"):
        iface = _short()
        resp = _responses(iface, settings)
        g = iface.acquire(50)
        if name == "explicit":
            fb = FeedbackSettings(every=10, averages=2, gain=0.1, max_pulses=400, line_every=LINE_PULSES,
                                  line_gain=LINE_GAIN, golden=(g.x, g.y), window_reference="zero",
                                  responses_from=lambda _i, conds: {c: resp[c] for c in conds})
            res = run_feedback(iface, settings, fb)
            assert len(res.steps) == 10
        else:
            run = run_strategy(iface, Strategy.parse(name), 400, responses=resp, dw=settings, golden=(g.x, g.y))
            assert run.steps == 10
        kicks[name] = tuple(np.asarray(k).copy() for k in iface.correctors())
    assert all(np.array_equal(a, b) for a, b in zip(kicks["DW-golden:10"], kicks["explicit"]))
    assert not np.array_equal(kicks["DW-golden:10"][1], kicks["DW-guarded:10"][1])
    t = OperationTask("A", 1, "DW-golden:10", 60.0, options={"gain": 0.1})
    assert t.key != OperationTask("A", 1, "DW-guarded:10", 60.0, options={"gain": 0.1}).key


def test_a_guarded_step_at_the_target_is_the_difference_terms_step():
    """With the readings on the target, the trajectory term (toward the target) asks for nothing, so
    the step is the solve of the difference terms alone (trajectory rows kept, right-hand side zero);
    toward zero (DW-golden) the same readings give another step, pulled toward the BPM centres."""
    iface = _short()
    settings = CorrectionSettings(method="DW", response="wakefree")
    resp = _responses(iface, settings)
    lay = iface.layout
    terms = settings.terms(lay.bpm_resolution)
    win = windows_for(lay, settings)[1]
    corr, bpms = win
    rng = np.random.default_rng(5)
    nominal = (rng.normal(0, 20e-6, lay.n_bpms), rng.normal(0, 20e-6, lay.n_bpms))
    diffs = {c: (rng.normal(0, 2e-6, lay.n_bpms), rng.normal(0, 2e-6, lay.n_bpms)) for c, _ in terms}
    k0 = [np.zeros(lay.n_correctors), np.zeros(lay.n_correctors)]
    guarded = [k.copy() for k in k0]
    _window_step(settings, lay, resp, terms, win, nominal, diffs, guarded, 0.5, nominal)
    zero = [k.copy() for k in k0]
    _window_step(settings, lay, resp, terms, win, nominal, diffs, zero, 0.5, None)
    r0 = resp[NOMINAL][1][:, corr]
    blocks = [(r0[bpms], np.zeros(bpms.size), settings.weight_abs)]
    blocks += [((resp[c][1][:, corr] - r0)[bpms], diffs[c][1][bpms], w) for c, w in terms]
    np.testing.assert_allclose(guarded[1][corr], 0.5 * solve_window(blocks, settings.svd_cut), rtol=1e-9, atol=1e-15)
    assert np.linalg.norm(zero[1][corr] - guarded[1][corr]) > 0.5 * np.linalg.norm(guarded[1][corr])


@pytest.mark.timeout(300)  # about 10 s unloaded
def test_the_guard_keeps_the_window_steps_from_pulling_the_held_orbit_toward_zero():
    """The mechanism of the full-A runaway, isolated: difference weights almost zero, so each window
    step is its trajectory term's. Beside the line feedback, DW-golden's steps (toward zero) move the
    held orbit toward the BPM centres, step after step (the golden orbit walks); DW-guarded's (toward
    the moved golden orbit) leave it where it was, to the line feedback's small lag."""
    settings = CorrectionSettings(method="DW", response="wakefree", weight_diff=1e-9)
    out = {}
    for name in ("DW-golden:10", "DW-guarded:10"):
        iface = _short()
        resp = _responses(iface, settings)
        g = iface.acquire(100)
        run = run_strategy(iface, Strategy.parse(name, gain=0.5), 800, responses=resp, dw=settings, golden=(g.x, g.y))
        assert run.steps == 20
        u = iface.acquire(100)
        out[name] = (float(np.sqrt(np.mean(u.y ** 2))), float(np.sqrt(np.mean(g.y ** 2))),
                     float(np.sqrt(np.mean((u.y - g.y) ** 2))))
    (zero_rms, golden_rms, zero_walk), (guard_rms, _, guard_walk) = out["DW-golden:10"], out["DW-guarded:10"]
    assert zero_rms < 0.8 * golden_rms, out  # toward zero: the orbit is pulled toward the BPM centres
    assert guard_walk < 0.2 * zero_walk, out  # toward the target: it stays
    assert abs(guard_rms - golden_rms) < 0.1 * golden_rms, out


@pytest.mark.timeout(300)  # about 10 s unloaded
def test_a_burst_stops_the_window_steps_and_holds_the_orbit_they_reached():
    """DW-guarded:10/T: the first T s are DW-guarded:10 bit for bit (the same steps, the same kicks,
    the same golden orbit as the steps left it); after them no test pulse is made, no window step is
    taken, and the line feedback holds the orbit the steps reached, not the golden orbit of the start."""
    settings = CorrectionSettings(method="DW", response="wakefree")
    burst = 200  # pulses: 4 s at 50 Hz

    def start():
        iface = _short()
        resp = _responses(iface, settings)
        return iface, resp, iface.acquire(50)

    iface, resp, g = start()  # the burst alone, as run_feedback (it gives the golden orbit at the end)
    fb = FeedbackSettings(every=10, averages=2, gain=0.1, max_pulses=burst, line_every=LINE_PULSES,
                          line_gain=LINE_GAIN, golden=(g.x, g.y), window_reference="target",
                          responses_from=lambda _i, conds: {c: resp[c] for c in conds})
    kicks_alone = []
    alone = run_feedback(iface, settings, fb, progress=lambda e: kicks_alone.append((e["kicks_x"], e["kicks_y"])))
    tests_alone = iface.beam_account()["pulses_test_pattern"]
    moved = float(np.sqrt(np.mean((alone.golden[1] - g.y) ** 2)))
    assert len(alone.steps) >= 3 and tests_alone == burst // 10 and moved > 0

    iface, resp, g = start()
    s = Strategy.parse(f"DW-guarded:10/{burst / 50.0:g}")
    assert s.burst_s == 4.0 and s.name == "DW-guarded:10/4"
    kicks_at_burst = []
    run = run_strategy(iface, s, 3 * burst, responses=resp, dw=settings, golden=(g.x, g.y),
                       progress=lambda e: kicks_at_burst.append((e["kicks_x"], e["kicks_y"])))
    assert run.steps == len(alone.steps) and run.pulses == 3 * burst
    assert all(np.array_equal(a, b) for a, b in zip(kicks_at_burst[-1], kicks_alone[-1]))  # the same steps
    assert iface.beam_account()["pulses_test_pattern"] == tests_alone  # no test pulse after the burst
    assert run.line_steps > 3 * burst // LINE_PULSES - 5  # the line feedback ran on through the hold
    u = iface.acquire(100)
    to_reached = float(np.sqrt(np.mean((u.y - alone.golden[1]) ** 2)))
    to_start = float(np.sqrt(np.mean((u.y - g.y) ** 2)))
    assert to_reached < 0.3 * to_start, (to_reached, to_start, moved)  # it holds where the steps went


@pytest.mark.timeout(300)  # a few s unloaded
def test_the_burst_function_reports_its_end_and_counts_line_steps_over_burst_and_hold():
    """run_feedback_burst (what run_strategy's bursts and dw_corrector's feedback_burst_s run): its
    burst_ended comes once, at the burst's length in machine pulses, with the window steps and the beam
    account then; `applied` counts the line steps on across the hold, and its last kicks are the
    machine's; no test pulse after the burst; a burst without the line feedback, or of 0 pulses, is
    refused before a pulse."""
    from clic_vacc.correction.feedback import run_feedback_burst

    settings = CorrectionSettings(method="DW", response="wakefree")
    iface = _short()
    resp = _responses(iface, settings)
    g = iface.acquire(50)
    fb = FeedbackSettings(every=10, averages=2, gain=0.1, max_pulses=400, line_every=LINE_PULSES,
                          line_gain=LINE_GAIN, golden=(g.x, g.y), window_reference="target",
                          responses_from=lambda _i, conds: {c: resp[c] for c in conds})
    p0 = iface.pulses_used()
    for bad in (dict(fb=FeedbackSettings(every=10, max_pulses=100), burst_pulses=100), dict(fb=fb, burst_pulses=0)):
        with pytest.raises(ValueError, match="burst"):
            run_feedback_burst(iface, settings, bad["fb"], bad["burst_pulses"])
    assert iface.pulses_used() == p0
    ends, applied = [], []
    res = run_feedback_burst(iface, settings, fb, 150, applied=applied.append,
                             burst_ended=lambda b: ends.append((b, iface.beam_account()["pulses_test_pattern"])))
    assert len(ends) == 1 and ends[0][0]["ended"] and 150 <= ends[0][0]["machine_pulses"] < 150 + LINE_PULSES
    burst, tests_at_end = ends[0]
    assert res.burst == burst and burst["steps"] == len(res.steps) >= 2
    assert iface.beam_account()["pulses_test_pattern"] == tests_at_end == burst["beam"]["pulses_test_pattern"]
    assert res.pulses_used == iface.pulses_used() - p0 and 400 <= res.pulses_used < 400 + LINE_PULSES
    counts = [a["line_steps"] for a in applied]
    assert counts == sorted(counts) and counts[-1] == res.line_steps > burst["line_steps"] + 20
    kx, ky = iface.correctors()
    assert np.array_equal(applied[-1]["kicks_x"], kx) and np.array_equal(applied[-1]["kicks_y"], ky)
