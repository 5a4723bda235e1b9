"""Dispersive-wakefield (or any difference-orbit) steering as a feedback during operation.

The dedicated procedure (correction.loop) stops the luminosity beam and
switches the whole machine between conditions. Here the machine keeps
delivering the nominal beam and a test-pulse pattern
(engine/test_pattern.py) interleaves the method's test beams: every
`every`-th pulse, cycling through them. The feedback, written once against
the machine interface (so it runs in-process and over ROS):

1. responses: once at start-up (`responses_from`: 'measured' = kick every
   corrector by +-dtheta under each condition, as the procedure measures
   them, dedicated pulses; 'model' = the wake-free design model; or a
   callable hook, for another recipe), kept for the whole run (the optics do
   not move; ground motion moves only the offsets, and the responses do not
   depend on them);
2. the pattern is set;
3. then, step after step until `stop()` or `max_pulses`: acquire a span of
   pulses, sort them by their state tags, average them per condition (only
   pulses under the kicks of the current corrector revision), solve one
   window (the same least squares as the procedure, correction.solver) and
   apply `gain` times the kick change; the next step takes the next window,
   cycling along the line.

With method 'one-to-one' (no test beam) no pattern is set: every step
averages every * averages nominal pulses and steers the nominal readings
toward zero (orbit feedback).

On stop the pattern is switched off and every applied kick is known
(FeedbackResult); the interface's faults (foreign change, machine lost)
propagate unchanged, as from the procedure.

`run_feedback_burst`: the window steps beside the line feedback for a burst of
machine time only (pulse ids: pulse n at n / 50 s), then the line feedback
alone, holding the golden orbit the steps left, with the pattern off (the
operation study's DW-guarded:k/T; dw_corrector's feedback_burst_s).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..control.interface import Acquisition, MachineInterface, MachineState
from ..engine.test_pattern import TestBeam, TestPattern
from .loop import _Measurement
from .settings import NOMINAL, BeamCondition, CorrectionSettings
from .solver import NoValidReadings, solve_window, windows_for

RESPONSES = ("measured", "model")
# what a window step's trajectory term steers toward beside the line feedback (FeedbackSettings.window_reference)
WINDOW_REFERENCES = ("zero", "target")


@dataclass
class FeedbackSettings:
    """every: a test pulse every `every` pulses; averages: pattern cycles averaged per step
    (a step takes every * n_tests * averages pulses; one-to-one: every * averages); gain: fraction of each window's
    solution applied; responses_from: 'measured', 'model' or a callable
    (iface, conditions) -> {BeamCondition: (R_x, R_y)} of full-line matrices [m/rad];
    max_pulses: stop after this many pulses of the feedback loop (the start-up's not counted);
    golden: (x, y) nominal readings [m] the trajectory term steers toward (a reference
    orbit, e.g. the corrected machine's), None: toward zero, as the procedure;
    line_every: if set, a whole-line orbit feedback runs beside the window steps: every
    `line_every` pulses (>= 2 beside test beams, which pair with nominal pulses of the same
    kicks within those pulses) it steers all nominal readings toward the golden orbit (`golden`,
    or zero) with one full-line solve, gain `line_gain`; each window step of a difference
    method then moves the golden orbit by its own predicted change, only at the BPMs of
    its correctors' span, so the line feedback closes the step's orbit change downstream
    of the window instead of letting it run along the rest of the linac;
    window_reference (beside the line feedback only): what each window step's trajectory term
    steers toward, 'zero' (the default, the procedure's: the BPM centres) or 'target' (the line
    feedback's golden orbit as the earlier window steps moved it: the trajectory term then only
    damps orbit moves, a step carries the difference terms' demand and does not pull the held
    orbit toward the BPM centres; docs/operation.md,
    "The DW-golden runaway")."""

    every: int = 10
    averages: int = 4
    gain: float = 0.3
    responses_from: object = "measured"
    max_pulses: int | None = None
    golden: object = None
    line_every: int | None = None
    line_gain: float = 0.5
    window_reference: str = "zero"

    def __post_init__(self):
        if int(self.every) < 2:
            raise ValueError("feedback: every must be >= 2 pulses")
        if int(self.averages) < 1:
            raise ValueError("feedback: averages must be >= 1")
        if not 0.0 < float(self.gain) <= 1.0:
            raise ValueError("feedback: gain must be in (0, 1]")
        if not callable(self.responses_from) and self.responses_from not in RESPONSES:
            raise ValueError(f"feedback: responses_from must be one of {RESPONSES} or a callable")
        if self.golden is not None and (len(self.golden) != 2 or np.ndim(self.golden[0]) != 1
                                        or np.ndim(self.golden[1]) != 1):
            raise ValueError("feedback: golden must be (x, y), one reading per BPM each [m]")
        if self.line_every is not None and (isinstance(self.line_every, bool) or int(self.line_every) != self.line_every
                                            or self.line_every < 1):
            raise ValueError("feedback: line_every must be a whole number of pulses >= 1")
        if not 0.0 < float(self.line_gain) <= 1.0:
            raise ValueError("feedback: line_gain must be in (0, 1]")
        if self.window_reference not in WINDOW_REFERENCES:
            raise ValueError(f"feedback: window_reference must be one of {WINDOW_REFERENCES}, got {self.window_reference!r}")
        if self.window_reference != "zero" and self.line_every is None:
            raise ValueError("feedback: window_reference 'target' needs the line feedback (line_every) and its golden orbit")


@dataclass
class FeedbackResult:
    kicks_x: np.ndarray
    kicks_y: np.ndarray
    steps: list = field(default_factory=list)  # one dict per window step
    pulses_used: int = 0
    response_pulses: int = 0  # dedicated pulses of the start-up response measurement
    line_steps: int = 0  # steps of the whole-line orbit feedback (FeedbackSettings.line_every)
    stopped: bool = False
    beam: dict = field(default_factory=dict)  # the interface's beam account at the end
    golden: tuple | None = None  # beside the line feedback: its golden orbit (x, y) [m] at the end, as the steps moved it
    # run_feedback_burst: when the burst of window steps ended (None: not a burst run); see there
    burst: dict | None = None


def test_beams(settings: CorrectionSettings, bpm_resolution: float) -> list[tuple[BeamCondition, float]]:
    """The method's difference terms: (test condition, weight)."""
    return settings.terms(bpm_resolution)


def pattern_of(every: int, conditions: list[BeamCondition]) -> TestPattern:
    return TestPattern(int(every), tuple(TestBeam(c.charge_ratio, c.energy_offset, c.energy_mode, c.scale_f,
                                                  c.scale_d) for c in conditions))


def _matches(st: MachineState, c: BeamCondition, nominal_population: float) -> bool:
    m = c.condition(nominal_population)
    return (st.bunch_population == m.population and st.energy_offset == m.energy_offset
            and st.quad_scale_f == m.scale_f and st.quad_scale_d == m.scale_d)


def measure_responses(iface: MachineInterface, settings: CorrectionSettings,
                      conditions: list[BeamCondition]) -> dict:
    """Full-line response matrices per condition, measured (dedicated pulses) or from the model."""
    meas = _Measurement(iface, settings)
    lay = iface.layout
    last = lay.n_bpms - 1
    allc = np.arange(lay.n_correctors)
    kx, ky = (np.asarray(v, dtype=float).copy() for v in iface.correctors())
    out = {}
    for c in conditions:
        if settings.response == "model":
            out[c] = meas.model_columns(c, allc)
        else:
            out[c] = meas.measured_columns(c, allc, kx, ky, last, last)
    meas.set_condition(NOMINAL)
    return out


def run_feedback(iface: MachineInterface, settings: CorrectionSettings, fb: FeedbackSettings,
                 stop: Callable[[], bool] | None = None,
                 progress: Callable[[dict], None] | None = None,
                 applied: Callable[[dict], None] | None = None) -> FeedbackResult:
    """Run the interleaved feedback until stop() (polled between steps) or fb.max_pulses.
    progress: called after each window step; applied: after every kick change the machine
    confirmed (window steps and whole-line steps alike), with kicks_x, kicks_y [rad] and
    line_steps, so a caller stopped by a fault knows the kicks of the last step."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return _run(iface, settings, fb, stop, progress, applied)


def run_feedback_burst(iface: MachineInterface, settings: CorrectionSettings, fb: FeedbackSettings, burst_pulses: int,
                       stop: Callable[[], bool] | None = None,
                       progress: Callable[[dict], None] | None = None,
                       applied: Callable[[dict], None] | None = None,
                       burst_ended: Callable[[dict], None] | None = None) -> FeedbackResult:
    """The feedback in a burst: window steps beside the line feedback for `burst_pulses` pulses of
    machine time, then the line feedback alone, holding the golden orbit as the window steps left
    it (FeedbackResult.golden), the test pattern off, until stop() or fb.max_pulses.

    burst_pulses: machine pulses (>= 1; pulse n at n / 50 s) counted from the start of the window
    steps (after the start-up's response measurement), by the interface's pulse ids
    (MachineInterface.pulses_elapsed: over ROS the pulses that went by, read or not); the burst ends
    at the first step boundary at or after it. fb: as run_feedback's, with the line feedback
    (line_every) whose golden orbit the hold keeps; its max_pulses counts burst and hold together,
    as run_feedback counts its loop. The responses of the start-up serve the hold too (none is
    measured again). progress: each window step (the burst's only); applied: every kick change
    confirmed, line_steps counted over burst and hold; burst_ended: called once when the burst
    ends by its length, before the hold, with FeedbackResult.burst's dict.
    -> the whole run's FeedbackResult (steps: the burst's window steps; line_steps: burst and
    hold); .burst: burst_pulses, ended (True if it ran its length), and at its end pulses_used
    and machine_pulses (since the window steps began), steps, line_steps, beam (the beam account)."""
    from threadpoolctl import threadpool_limits

    if isinstance(burst_pulses, bool) or int(burst_pulses) != burst_pulses or burst_pulses < 1:
        raise ValueError(f"feedback: a burst must last a whole number of pulses >= 1, got {burst_pulses!r}")
    if fb.line_every is None:
        raise ValueError("feedback: a burst needs the line feedback (line_every): it holds the orbit after the burst")
    cache: dict = {}

    def responses(it, conds):  # the start-up's, measured once, kept for the hold
        got = _responses(it, settings, fb, conds)
        cache.update(got)
        return got

    marks: dict = {}
    with threadpool_limits(limits=1, user_api="blas"):
        res = _run(iface, settings, dataclasses.replace(fb, responses_from=responses), stop, progress, applied,
                   burst_pulses=int(burst_pulses), marks=marks)
    machine = iface.pulses_elapsed() - marks["elapsed_loop"]
    res.burst = dict(burst_pulses=int(burst_pulses), ended=not res.stopped and machine >= burst_pulses,
                     pulses_used=iface.pulses_used(), machine_pulses=machine, steps=len(res.steps),
                     line_steps=res.line_steps, beam=res.beam)
    if not res.burst["ended"]:
        return res  # stopped, or fb.max_pulses came first
    if burst_ended is not None:
        burst_ended(dict(res.burst))
    left = None if fb.max_pulses is None else int(fb.max_pulses) - (iface.pulses_used() - marks["pulses_loop"])
    if left is not None and left <= 0:
        return res
    burst_line = res.line_steps
    hold = FeedbackSettings(line_every=fb.line_every, line_gain=fb.line_gain, golden=res.golden, max_pulses=left,
                            responses_from=lambda _it, conds: {c: cache[c] for c in conds})
    hold_applied = None if applied is None else \
        (lambda d: applied(dict(d, line_steps=d["line_steps"] + burst_line)))
    p_hold = iface.pulses_used()
    # the line feedback alone: the method's settings as one-to-one (no test beam, so no pattern is set)
    with threadpool_limits(limits=1, user_api="blas"):
        held = _run(iface, dataclasses.replace(settings, method="one-to-one", schedule=[]), hold, stop, None,
                    hold_applied)
    res.kicks_x, res.kicks_y = held.kicks_x, held.kicks_y
    res.line_steps = burst_line + held.line_steps
    res.pulses_used += iface.pulses_used() - p_hold
    res.stopped, res.beam, res.golden = held.stopped, held.beam, held.golden
    return res


def _responses(iface, settings, fb, conds) -> dict:
    """The responses of `conds` as fb.responses_from says: its function, or measured on the machine."""
    if callable(fb.responses_from):
        return fb.responses_from(iface, conds)
    return measure_responses(iface, dataclasses.replace(settings, response=fb.responses_from), conds)


def _run(iface, settings, fb, stop, progress, applied=None, burst_pulses=None, marks=None) -> FeedbackResult:
    lay = iface.layout
    terms = test_beams(settings, lay.bpm_resolution)
    if not terms and settings.method != "one-to-one":
        raise ValueError(f"feedback: method {settings.method!r} has no test beam to interleave")
    if fb.golden is not None and any(np.size(g) != lay.n_bpms for g in fb.golden):
        raise ValueError(f"feedback: golden must have one reading per BPM ({lay.n_bpms}), "
                         f"got {np.size(fb.golden[0])} and {np.size(fb.golden[1])}")
    if terms and fb.line_every is not None and int(fb.line_every) < 2:
        # a test pulse pairs with nominal pulses of its own kicks in the same line_every pulses, and
        # every line step changes the kicks: with 1 pulse per step no test pulse ever has a partner
        raise ValueError(f"feedback: line_every must be >= 2 pulses beside the test beams of {settings.method!r}")
    conds = [NOMINAL] + [c for c, _ in terms]
    p0 = iface.pulses_used()
    resp = _responses(iface, settings, fb, conds)
    response_pulses = iface.pulses_used() - p0
    kx, ky = (np.asarray(v, dtype=float).copy() for v in iface.correctors())
    result = FeedbackResult(kx, ky, response_pulses=response_pulses)
    if terms:  # one-to-one reads the nominal pulses only: no pattern
        iface.set_test_pattern(pattern_of(fb.every, [c for c, _ in terms]))
    p_loop = iface.pulses_used()  # max_pulses counts the feedback's own pulses, after the start-up
    elapsed_loop = iface.pulses_elapsed()  # a burst counts machine time (pulse ids), from here too
    if marks is not None:
        marks.update(pulses_loop=p_loop, elapsed_loop=elapsed_loop)

    def done() -> bool:
        return (fb.max_pulses is not None and iface.pulses_used() - p_loop >= fb.max_pulses) or \
            (burst_pulses is not None and iface.pulses_elapsed() - elapsed_loop >= burst_pulses)

    loop = _line_loop if fb.line_every is not None else _window_loop
    ok = False
    try:
        def set_kicks(kx, ky):
            iface.set_correctors(x=kx, y=ky)
            if applied is not None:
                applied(dict(kicks_x=kx.copy(), kicks_y=ky.copy(), line_steps=result.line_steps))

        result.stopped = loop(iface, settings, fb, terms, resp, result, lambda: stop is not None and stop(), done,
                              progress, set_kicks)
        ok = True
    finally:
        try:
            if terms:
                iface.set_test_pattern(TestPattern())  # the test pulses stop with the feedback
        except Exception:
            if ok:  # after a fault the fault is the news, not this
                raise
    if result.golden is not None:  # the line loop's live target: keep it as it ended
        result.golden = tuple(np.asarray(g, dtype=float).copy() for g in result.golden)
    meas_kx, meas_ky = iface.correctors()
    result.kicks_x, result.kicks_y = np.asarray(meas_kx).copy(), np.asarray(meas_ky).copy()
    result.pulses_used = iface.pulses_used() - p0
    result.beam = iface.beam_account()
    return result


def _window_loop(iface, settings, fb, terms, resp, result, stopped, done, progress, set_kicks) -> bool:
    """Window steps alone: each acquires one span of pulses, reads every condition under the
    current kicks and steps one window. Returns True if stopped by stop(), False at max_pulses."""
    lay = iface.layout
    conds = [NOMINAL] + [c for c, _ in terms]
    wins = windows_for(lay, settings)
    kx, ky = result.kicks_x, result.kicks_y
    span = int(fb.every) * max(len(terms), 1) * int(fb.averages)
    nominal_pop = lay.nominal_population
    step = 0
    while not stopped():
        if done():
            return False
        groups = iface.acquire_by_state(span)
        rev = max(st.corrector_revision for st in groups)
        current = {st: a for st, a in groups.items() if st.corrector_revision == rev}
        reads: dict[BeamCondition, Acquisition] = {}
        for c in conds:
            for st, a in current.items():
                if _matches(st, c, nominal_pop):
                    reads[c] = a
        if len(reads) < len(conds):  # a condition missed in this span (too short): read on
            continue
        w = step % len(wins)
        corr, bpms = wins[w]
        u0 = reads[NOMINAL]
        skipped = _window_step(settings, lay, resp, terms, wins[w], (u0.x, u0.y),
                               {c: (reads[c].x - u0.x, reads[c].y - u0.y) for c, _ in terms},
                               (kx, ky), fb.gain, fb.golden)
        set_kicks(kx, ky)
        entry = dict(step=step, window=w, first_corrector=int(corr[0]), last_corrector=int(corr[-1]),
                     pulses_used=iface.pulses_used(), revision=rev,
                     rms_nominal_y=float(np.sqrt(np.nanmean(u0.y[bpms] ** 2))), skipped_planes=skipped)
        result.steps.append(entry)
        if progress is not None:
            progress(dict(entry, kicks_x=kx.copy(), kicks_y=ky.copy()))
        step += 1
    return True


def _window_step(settings, lay, resp, terms, window, nominal, diffs, kicks, gain, golden) -> str:
    """One window's step: solve the method's least squares on the window's readings and apply
    gain times the kick change to `kicks` (x, y; in place). nominal: (x, y) nominal readings [m];
    diffs: {condition: (x, y) test minus nominal readings}; golden: the trajectory term's target
    (None: zero). Returns the planes skipped for want of a valid reading."""
    corr, bpms = window
    local = settings.at(float(lay.corrector_s[corr[0]]))
    limit = lay.corrector_limit
    skipped = []
    for p, plane in enumerate("xy"):
        if plane not in local.planes:
            continue
        k = kicks[p]
        r0 = resp[NOMINAL][p][:, corr]
        u_abs = nominal[p]  # the trajectory term's reading: toward the golden orbit if given, else zero
        if golden is not None:  # the difference terms are unchanged
            u_abs = nominal[p] - np.asarray(golden[p], dtype=float)
        blocks = [(r0[bpms], u_abs[bpms], local.weight_abs)]
        for c, w_t in terms:
            rc = resp[c][p][:, corr]
            blocks.append(((rc - r0)[bpms], diffs[c][p][bpms], w_t))
        bounds = None
        if local.bounded:
            bounds = ((-limit - k[corr]) / gain, (limit - k[corr]) / gain)
        try:
            dk = solve_window(blocks, local.svd_cut, local.tikhonov, bounds)
        except NoValidReadings:
            skipped.append(plane)
            continue
        k[corr] = np.clip(k[corr] + gain * dk, -limit, limit)
    return "".join(skipped)


def line_inverse(response: np.ndarray, svd_cut: float) -> np.ndarray:
    """Pseudo-inverse (n_correctors, n_bpms) of a full-line response [rad/m], singular values
    below svd_cut * s_max dropped (the procedure's cut: the weak modes are mostly noise).
    Entries that are not finite (a measured response where the beam was lost at a BPM, or a
    corrector at its limit) are left out, as the window solver leaves such rows out: a corrector
    with no finite entry is not moved by the line solve, a BPM with a non-finite entry for
    any other corrector is not read (their rows and columns of the inverse are zero)."""
    r = np.asarray(response, dtype=float)
    finite = np.isfinite(r)
    if finite.all():
        return _pinv_cut(r, svd_cut)
    out = np.zeros((r.shape[1], r.shape[0]))
    cols = np.flatnonzero(finite.any(axis=0))
    rows = np.flatnonzero(finite[:, cols].all(axis=1))
    if rows.size and cols.size:
        out[np.ix_(cols, rows)] = _pinv_cut(r[np.ix_(rows, cols)], svd_cut)
    return out


def _pinv_cut(r: np.ndarray, svd_cut: float) -> np.ndarray:
    u, s, vt = np.linalg.svd(r, full_matrices=False)
    keep = s > svd_cut * s[0] if s.size and s[0] > 0 else np.zeros(s.size, bool)
    inv = np.zeros_like(s)
    inv[keep] = 1.0 / s[keep]
    return np.ascontiguousarray((vt.T * inv) @ u.T)


def _classify(st: MachineState, conds: list[BeamCondition], nominal_population: float):
    for c in conds:
        if _matches(st, c, nominal_population):
            return c
    return None


def _line_loop(iface, settings, fb, terms, resp, result, stopped, done, progress, set_kicks) -> bool:
    """The feedback with the whole-line orbit feedback beside it (FeedbackSettings.line_every).

    Every line_every pulses: the nominal pulses of the current kicks are averaged and every
    corrector moves by -line_gain P (u - golden) (P: line_inverse of the nominal response).
    The test pulses are paired with the nominal pulses of the same kicks (same corrector
    revision), and their differences summed until every test beam has `averages` pulses; then
    one window step (the same solve as without the line feedback, trajectory term toward
    zero as the procedure's, or toward the moved golden orbit with window_reference 'target'),
    and the golden orbit moves by the step's predicted orbit change R0 dk at the BPMs between
    the window's first corrector and the corrector after its last. Downstream the golden orbit
    stays, so the line feedback closes the step there."""
    lay = iface.layout
    limit = lay.corrector_limit
    wins = windows_for(lay, settings)
    kx, ky = result.kicks_x, result.kicks_y
    conds = [NOMINAL] + [c for c, _ in terms]
    tests = [c for c, _ in terms]
    planes = [p for p, plane in enumerate("xy") if plane in settings.planes]
    inverse = {p: line_inverse(resp[NOMINAL][p], settings.svd_cut) for p in planes}
    n_bpm = lay.n_bpms
    target = [np.zeros(n_bpm), np.zeros(n_bpm)] if fb.golden is None else \
        [np.asarray(fb.golden[p], dtype=float).copy() for p in (0, 1)]
    result.golden = target  # moved in place by the window steps; _run copies it at the end
    cs, bs = np.asarray(lay.corrector_s, dtype=float), np.asarray(lay.bpm_s, dtype=float)
    nominal_pop = lay.nominal_population

    def fresh():  # the window step's sums: test - nominal differences per test beam, and the nominal readings
        return ({c: [np.zeros(n_bpm), np.zeros(n_bpm)] for c in tests}, {c: 0 for c in tests},
                [np.zeros(n_bpm), np.zeros(n_bpm)], 0)

    sums, counts, nom_sum, nom_n = fresh()
    step = 0
    while not stopped():
        if done():
            return False
        groups = iface.acquire_by_state(int(fb.line_every))
        kinds = {st: _classify(st, conds, nominal_pop) for st in groups}
        nominal = {st.corrector_revision: a for st, a in groups.items() if kinds[st] is NOMINAL}
        for st, a in groups.items():
            c = kinds[st]
            if c is None or c is NOMINAL or st.corrector_revision not in nominal:
                continue  # another state, or no nominal pulse of the same kicks to pair with
            ref = nominal[st.corrector_revision]
            for p, (ut, u) in enumerate(((a.x, ref.x), (a.y, ref.y))):
                sums[c][p] += a.n_pulses * (ut - u)
            counts[c] += a.n_pulses
        if not nominal:
            continue
        rev = max(nominal)
        u0 = nominal[rev]
        if tests:
            for p, u in enumerate((u0.x, u0.y)):
                nom_sum[p] += u0.n_pulses * u
            nom_n += u0.n_pulses
        kicks = (kx, ky)
        for p in planes:  # the line orbit step, from the readings of the current kicks
            dev = np.nan_to_num((u0.x, u0.y)[p] - target[p], nan=0.0)
            kicks[p][:] = np.clip(kicks[p] - fb.line_gain * (inverse[p] @ dev), -limit, limit)
        result.line_steps += 1
        if tests and wins and all(counts[c] >= int(fb.averages) for c in tests):
            w = step % len(wins)
            corr, bpms = wins[w]
            before = (kx.copy(), ky.copy())
            nominal_avg = (nom_sum[0] / nom_n, nom_sum[1] / nom_n)
            diffs = {c: (sums[c][0] / counts[c], sums[c][1] / counts[c]) for c in tests}
            reference = None if fb.window_reference == "zero" else target  # the line feedback's golden orbit as now
            skipped = _window_step(settings, lay, resp, terms, wins[w], nominal_avg, diffs, kicks, fb.gain, reference)
            after = cs[corr[-1] + 1] if corr[-1] + 1 < cs.size else np.inf
            inside = (bs > cs[corr[0]]) & (bs < after)
            for p in (0, 1):
                target[p][inside] += (resp[NOMINAL][p][:, corr] @ (kicks[p][corr] - before[p][corr]))[inside]
            entry = dict(step=step, window=w, first_corrector=int(corr[0]), last_corrector=int(corr[-1]),
                         pulses_used=iface.pulses_used(), revision=rev,
                         rms_nominal_y=float(np.sqrt(np.nanmean(nominal_avg[1][bpms] ** 2))),
                         skipped_planes=skipped, line_steps=result.line_steps)
            result.steps.append(entry)
            sums, counts, nom_sum, nom_n = fresh()
            step += 1
            set_kicks(kx, ky)
            if progress is not None:
                progress(dict(entry, kicks_x=kx.copy(), kicks_y=ky.copy()))
        else:
            set_kicks(kx, ky)
    return True


__all__ = ["FeedbackResult", "FeedbackSettings", "RESPONSES", "WINDOW_REFERENCES", "line_inverse", "measure_responses",
           "pattern_of", "run_feedback", "run_feedback_burst"]
