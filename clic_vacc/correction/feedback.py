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
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..control.interface import Acquisition, MachineInterface, MachineState
from ..engine.test_pattern import TestBeam, TestPattern
from .loop import _Measurement
from .settings import NOMINAL, BeamCondition, CorrectionSettings
from .solver import NoValidReadings, solve_window, windows_for

RESPONSES = ("measured", "model")


@dataclass
class FeedbackSettings:
    """every: a test pulse every `every` pulses; averages: pattern cycles averaged per step
    (a step takes every * n_tests * averages pulses; one-to-one: every * averages); gain: fraction of each window's
    solution applied; responses_from: 'measured', 'model' or a callable
    (iface, conditions) -> {BeamCondition: (R_x, R_y)} of full-line matrices [m/rad];
    max_pulses: stop after this many pulses of the feedback loop (the start-up's not counted);
    golden: (x, y) nominal readings [m] the trajectory term steers toward (a reference
    orbit, e.g. the corrected machine's), None: toward zero, as the procedure."""

    every: int = 10
    averages: int = 4
    gain: float = 0.3
    responses_from: object = "measured"
    max_pulses: int | None = None
    golden: object = None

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


@dataclass
class FeedbackResult:
    kicks_x: np.ndarray
    kicks_y: np.ndarray
    steps: list = field(default_factory=list)  # one dict per window step
    pulses_used: int = 0
    response_pulses: int = 0  # dedicated pulses of the start-up response measurement
    stopped: bool = False
    beam: dict = field(default_factory=dict)  # the interface's beam account at the end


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
                 progress: Callable[[dict], None] | None = None) -> FeedbackResult:
    """Run the interleaved feedback until stop() (polled between steps) or fb.max_pulses."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return _run(iface, settings, fb, stop, progress)


def _run(iface, settings, fb, stop, progress) -> FeedbackResult:
    lay = iface.layout
    terms = test_beams(settings, lay.bpm_resolution)
    if not terms and settings.method != "one-to-one":
        raise ValueError(f"feedback: method {settings.method!r} has no test beam to interleave")
    conds = [NOMINAL] + [c for c, _ in terms]
    p0 = iface.pulses_used()
    if callable(fb.responses_from):
        resp = fb.responses_from(iface, conds)
    else:
        import dataclasses
        resp = measure_responses(iface, dataclasses.replace(settings, response=fb.responses_from), conds)
    response_pulses = iface.pulses_used() - p0
    kx, ky = (np.asarray(v, dtype=float).copy() for v in iface.correctors())
    result = FeedbackResult(kx, ky, response_pulses=response_pulses)
    if terms:  # one-to-one reads the nominal pulses only: no pattern
        iface.set_test_pattern(pattern_of(fb.every, [c for c, _ in terms]))
    p_loop = iface.pulses_used()  # max_pulses counts the feedback's own pulses, after the start-up
    wins = windows_for(lay, settings)
    limit = lay.corrector_limit
    span = int(fb.every) * max(len(terms), 1) * int(fb.averages)
    nominal_pop = lay.nominal_population
    step = 0
    ok = False
    try:
        while not (stop is not None and stop()):
            if fb.max_pulses is not None and iface.pulses_used() - p_loop >= fb.max_pulses:
                break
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
            local = settings.at(float(lay.corrector_s[corr[0]]))
            u0 = reads[NOMINAL]
            skipped = []
            for plane, k in (("x", kx), ("y", ky)):
                if plane not in local.planes:
                    continue
                r0 = resp[NOMINAL][0 if plane == "x" else 1][:, corr]
                u = u0.x if plane == "x" else u0.y
                u_abs = u  # the trajectory term's reading: toward the golden orbit if given, else zero
                if fb.golden is not None:  # the difference terms are unchanged
                    u_abs = u - np.asarray(fb.golden[0 if plane == "x" else 1], dtype=float)
                blocks = [(r0[bpms], u_abs[bpms], local.weight_abs)]
                for c, w_t in terms:
                    rc = resp[c][0 if plane == "x" else 1][:, corr]
                    ut = reads[c].x if plane == "x" else reads[c].y
                    blocks.append(((rc - r0)[bpms], (ut - u)[bpms], w_t))
                bounds = None
                if local.bounded:
                    bounds = ((-limit - k[corr]) / fb.gain, (limit - k[corr]) / fb.gain)
                try:
                    dk = solve_window(blocks, local.svd_cut, local.tikhonov, bounds)
                except NoValidReadings:
                    skipped.append(plane)
                    continue
                k[corr] = np.clip(k[corr] + fb.gain * dk, -limit, limit)
            iface.set_correctors(x=kx, y=ky)
            entry = dict(step=step, window=w, first_corrector=int(corr[0]), last_corrector=int(corr[-1]),
                         pulses_used=iface.pulses_used(), revision=rev,
                         rms_nominal_y=float(np.sqrt(np.nanmean(u0.y[bpms] ** 2))), skipped_planes="".join(skipped))
            result.steps.append(entry)
            if progress is not None:
                progress(dict(entry, kicks_x=kx.copy(), kicks_y=ky.copy()))
            step += 1
        else:
            result.stopped = True
        ok = True
    finally:
        try:
            if terms:
                iface.set_test_pattern(TestPattern())  # the test pulses stop with the feedback
        except Exception:
            if ok:  # after a fault the fault is the news, not this
                raise
    meas_kx, meas_ky = iface.correctors()
    result.kicks_x, result.kicks_y = np.asarray(meas_kx).copy(), np.asarray(meas_ky).copy()
    result.pulses_used = iface.pulses_used() - p0
    result.beam = iface.beam_account()
    return result


__all__ = ["FeedbackResult", "FeedbackSettings", "RESPONSES", "measure_responses", "pattern_of", "run_feedback"]
