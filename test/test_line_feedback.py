"""The whole-line golden-orbit feedback (correction/feedback.py, FeedbackSettings.line_every).

The full-line inverse leaves out the entries a measured response could not give (beam lost at a
BPM, a corrector at its limit) instead of failing.
"""
import numpy as np

from clic_vacc.correction.feedback import line_inverse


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
