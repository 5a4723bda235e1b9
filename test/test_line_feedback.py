"""The whole-line golden-orbit feedback (correction/feedback.py, FeedbackSettings.line_every).

The short A (cut at 20 GeV: 32 correctors, 78 BPMs), static, the wake-free model's responses:
the full-line inverse leaves out the entries a measured response could not give (beam lost at a
BPM, a corrector at its limit) instead of failing, every kick change of the feedback (line steps
included) is reported to the caller that must know the kicks after a stop, and a line step of
one pulse beside test beams (which could never be paired) is refused before anything changes.
"""
import numpy as np
import pytest

from clic_vacc.control.in_process import InProcessMachine
from clic_vacc.correction.feedback import FeedbackSettings, line_inverse, run_feedback
from clic_vacc.correction.settings import CorrectionSettings
from clic_vacc.engine.config import load_machine_config
from clic_vacc.engine.machine import Machine


def _short():
    return InProcessMachine(Machine(load_machine_config("A", final_energy=20e9), seed=1, noise_seed=7))


def test_line_inverse_leaves_out_what_a_measured_response_could_not_give():
    """A response with the beam lost at two BPMs (NaN rows for some correctors) and one corrector
    unmeasurable (a column without a finite entry): the inverse is the cut pseudo-inverse of what
    is left, zero for the BPMs and the corrector left out, and finite everywhere."""
    rng = np.random.default_rng(3)
    r = rng.normal(size=(12, 5))
    full = line_inverse(r, 1e-3)
    np.testing.assert_allclose(full, np.linalg.pinv(r), rtol=1e-10, atol=1e-12)
    bad = r.copy()
    bad[[4, 9], 1:3] = np.nan  # lost at BPMs 4 and 9 while correctors 1, 2 were kicked
    bad[:, 3] = np.inf  # corrector 3 at its limit: both kicks the same
    inv = line_inverse(bad, 1e-3)
    assert inv.shape == (5, 12) and np.all(np.isfinite(inv))
    rows, cols = [i for i in range(12) if i not in (4, 9)], [0, 1, 2, 4]
    np.testing.assert_allclose(inv[np.ix_(cols, rows)], np.linalg.pinv(r[np.ix_(rows, cols)]), rtol=1e-10, atol=1e-12)
    assert not np.any(inv[:, [4, 9]]) and not np.any(inv[3])
    assert not np.any(line_inverse(np.full((4, 3), np.nan), 1e-3))


def test_every_kick_change_of_the_line_feedback_is_reported():
    """DW beside the line feedback, 220 pulses: a line step every 10 pulses, a window step every
    40 (2 cycles of the 2 test beams at 1/10). Each confirmed kick change reaches `applied`, line
    steps included, with the kicks the machine then has: the caller of a stopped feedback knows
    the kicks of the last step, not only those of the last window step."""
    iface = _short()
    s = CorrectionSettings(method="DW", response="model")
    g = iface.acquire(20)
    seen, windows = [], []

    def applied(entry):
        kx, ky = iface.correctors()
        assert np.array_equal(entry["kicks_x"], kx) and np.array_equal(entry["kicks_y"], ky)
        seen.append(entry)

    fb = FeedbackSettings(every=10, averages=2, gain=0.3, responses_from="model", max_pulses=220, line_every=10,
                          golden=(g.x, g.y))
    res = run_feedback(iface, s, fb, progress=windows.append, applied=applied)
    assert res.line_steps == len(seen) == 22 and len(windows) == len(res.steps) == 5
    assert [e["line_steps"] for e in seen] == list(range(1, 23))
    assert np.array_equal(seen[-1]["kicks_y"], res.kicks_y) and np.array_equal(seen[-1]["kicks_x"], res.kicks_x)
    # the last line steps came after the last window step: its kicks are not the last ones applied
    assert windows[-1]["line_steps"] < res.line_steps
    assert not np.array_equal(windows[-1]["kicks_y"], res.kicks_y)


def test_the_window_feedback_reports_its_kicks_too():
    iface = _short()
    seen = []
    res = run_feedback(iface, CorrectionSettings(method="DW", response="model"),
                       FeedbackSettings(every=10, averages=2, responses_from="model", max_pulses=80), applied=seen.append)
    assert len(seen) == len(res.steps) == 2 and all(e["line_steps"] == 0 for e in seen)
    assert np.array_equal(seen[-1]["kicks_y"], res.kicks_y)


def test_a_one_pulse_line_step_beside_test_beams_is_refused_before_anything_changes():
    """line_every = 1 changes the kicks every pulse, so no test pulse ever has a nominal pulse of
    its own kicks to pair with and no window step would ever come: refused, nothing sent."""
    iface = _short()
    k0, p0 = iface.correctors(), iface.pulses_used()
    with pytest.raises(ValueError, match="line_every must be >= 2"):
        run_feedback(iface, CorrectionSettings(method="DW", response="model"),
                     FeedbackSettings(every=10, averages=1, responses_from="model", max_pulses=50, line_every=1))
    assert iface.pulses_used() == p0 and all(np.array_equal(a, b) for a, b in zip(iface.correctors(), k0))
    # the line feedback alone (one-to-one: no test beam) may step every pulse
    res = run_feedback(iface, CorrectionSettings(method="one-to-one", response="model", schedule=[]),
                       FeedbackSettings(responses_from="model", max_pulses=5, line_every=1))
    assert res.line_steps == 5 and res.steps == []


@pytest.mark.parametrize("line_every", [None, 10], ids=["window-steps", "with-line-feedback"])
def test_a_golden_orbit_of_the_wrong_length_is_refused_before_anything_changes(line_every):
    """A golden orbit that is not one reading per BPM: a clear error before any pulse is spent,
    any pattern set or any kick changed (before, a broadcasting error after the first span)."""
    iface = _short()
    k0, p0 = iface.correctors(), iface.pulses_used()
    n = iface.layout.n_bpms
    patterns = []
    iface.set_test_pattern = patterns.append  # records any pattern the feedback would send
    with pytest.raises(ValueError, match=f"golden must have one reading per BPM \\({n}\\), got {n - 1} and {n}"):
        run_feedback(iface, CorrectionSettings(method="DW", response="model"),
                     FeedbackSettings(every=10, averages=1, responses_from="model", max_pulses=50, line_every=line_every,
                                      golden=(np.zeros(n - 1), np.zeros(n))))
    assert iface.pulses_used() == p0 and all(np.array_equal(a, b) for a, b in zip(iface.correctors(), k0))
    assert patterns == []
