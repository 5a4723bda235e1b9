"""What the control room does while the machine drifts: the strategies of the operation study.

Each strategy is written once against the machine interface
(control.interface), so it runs on the in-process machine and over ROS. A
run lasts `duration_pulses` pulses of the interface (pulse n at n / 50 s),
from a machine the caller has corrected. The strategies (`Strategy.parse`
reads their names):

* ``none``: nominal pulses only.
* ``one-to-one[:N]``: orbit feedback on the nominal pulses alone (no test
  pulse): every step averages N nominal pulses (default 50, 1 s), solves one
  window of the procedure's one-to-one least squares (correction.solver, the
  procedure's windows and SVD cut) and applies `gain` times the change;
  successive steps cycle along the line. Window by window rather than one
  solve of the whole line: it is the procedure's own one-to-one solve, the
  cadence is the same as the DW feedback's (so the two differ only in the
  test beams), and a window's SVD stays small on full A (685 correctors).
  Toward zero means toward the BPM centres, offsets included: it re-does a
  one-to-one correction and so undoes what DW bought (as the procedure's
  one-to-one rows show).
* ``golden-orbit[:N]``: the same orbit feedback, steering toward a reference
  orbit (`golden`, the nominal readings of the corrected machine, measured
  before the run) instead of zero: the orbit feedback of a machine in
  operation, which keeps the orbit the beam-based alignment established.
* ``golden-line[:N]``: the golden orbit held on the whole line: every N pulses
  (default 10, 0.2 s) the nominal readings are averaged and every corrector
  moves by `gain` times one full-line least-squares solve toward the golden
  orbit (FeedbackSettings.line_every). The windowed orbit feedbacks above take
  one window per step, so on full A (76 windows) a window is corrected once
  in 76 s, slower than the quiet site's ground motion spoils the machine
  (about 10 s, docs/operation.md); this one corrects the whole line 5 times a second.
* ``DW-golden:k``: the interleaved DW feedback at 1/k (window-step gain 0.1 by
  default) beside the golden-line feedback (its N = 10, gain 0.5). Each DW window step moves the golden orbit
  by the step's predicted change at the BPMs of its correctors' span only, so
  the line feedback closes the step downstream of the window. Without that a
  window step's kick change runs as an oscillation along the whole rest of the
  linac until the sweep reaches it (DW-feedback on the static full A: 5.3e-8
  to about 8e-7 in the first 10 s, docs/operation.md).
* ``DW-guarded:k``: DW-golden:k with each window step's trajectory term
  steered toward the line feedback's golden orbit as the earlier steps moved
  it, instead of toward zero (FeedbackSettings.window_reference 'target').
  Why (measured on full A seed 3, the machine DW-golden ran away on;
  docs/operation.md, "The DW-golden runaway"): toward zero, the trajectory
  part of every step pulls the held orbit toward the BPM centres, against the
  difference terms, and is never satisfied; each window's measured
  difference objective then grows between its visits by more than its steps
  remove and the emittance climbs. Toward the moved golden orbit a step is
  the difference terms' alone (the trajectory term only keeps it from moving
  the orbit for nothing), and the objective falls. It does not stop every
  climb: on that machine a slower one, not diagnosed, sets in after about
  20 minutes. Developed on that one machine.
* ``periodic-DW:T``: every T s of machine time a full dedicated DW procedure
  (correction.loop.run_correction, its responses measured anew), nominal
  pulses in between. Every pulse of the procedure is dedicated beam time,
  nominal-condition pulses included (its kicked-corrector responses are no
  luminosity): `StrategyRun.dedicated` is True while it runs.
* ``DW-feedback:k``: the interleaved DW feedback (correction.feedback), a test
  pulse every k pulses (N/10 at p0 +- delta), so a fraction 1/k of the beam.
* ``DFS-online:k``: the same feedback with the DFS method and a per-mille
  energy test beam (p0 + 1e-3, nominal charge), the test beam of the on-line
  DFS of Pfingstner, Adli, Schulte, PRAB 20, 011006 (2017); a test pulse every k.
  Its weights are the procedure's, as for every strategy (the pilot in
  docs/operation.md shows what they and the inverse-noise-variance weights do).
* ``DFS-golden:k``: that on-line DFS beside the golden-line feedback, as
  DW-golden is the DW feedback beside it (the same line feedback, the same
  window-step gain 0.1 by default, the same closing of each step downstream):
  the 2017 scheme on the footing the DW feedback has here.

The feedbacks take their responses from `responses` ({BeamCondition: (R_x, R_y)}
full-line matrices [m/rad]), which the caller measures outside the run (the
operation study: on the static machine before machine time 0), so no start-up
measurement falls inside the run.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable

from ..control.interface import MachineInterface
from ..engine.ground_motion import PULSE_RATE
from .feedback import FeedbackSettings, run_feedback, run_feedback_burst
from .loop import run_correction
from .settings import NOMINAL, CorrectionSettings

KINDS = ("none", "one-to-one", "golden-orbit", "golden-line", "periodic-DW", "DW-feedback", "DW-golden", "DW-guarded",
         "DFS-online", "DFS-golden")
DFS_ONLINE_DELTA = 1e-3  # per-mille energy change of the test beam (Pfingstner et al. 2017)
ONE_TO_ONE_PULSES = 50  # nominal pulses averaged per one-to-one step (1 s at 50 Hz)
ORBIT = ("one-to-one", "golden-orbit")  # the windowed orbit feedbacks (nominal pulses only)
LINE_PULSES = 10  # pulses per step of the whole-line golden-orbit feedback (0.2 s at 50 Hz)
LINE_GAIN = 0.5  # its gain beside DW (golden-line: the strategy's gain), the orbit feedbacks' gain
PATTERNED = ("DW-feedback", "DW-golden", "DW-guarded", "DFS-online", "DFS-golden")  # a test pulse every k
LINED = ("DW-golden", "DW-guarded", "DFS-golden")  # window steps beside the whole-line golden-orbit feedback
# the window steps' trajectory term toward the line feedback's (moved) golden orbit, not toward zero
TOWARD_TARGET = ("DW-guarded",)
DEFAULT_PULSES = {"one-to-one": ONE_TO_ONE_PULSES, "golden-orbit": ONE_TO_ONE_PULSES,
                  "golden-line": LINE_PULSES}  # the orbit feedbacks: pulses per step, N of kind[:N]
# DW-golden's window-step gain: at 0.5 its first steps took the static full A from 5.8e-8 to 2.2e-7 within
# 10 s, at 0.1 they did not (one machine, docs/operation.md, "Why the DW feedback degraded full A");
# DFS-golden takes the same, so the two differ in their test beams only
DW_GOLDEN_GAIN = 0.1
CHUNK = 500  # nominal pulses per acquisition between corrections (memory only)
# the name of each kind's parameter (error messages)
_PARAM = {"one-to-one": "pulses", "golden-orbit": "pulses", "golden-line": "pulses", "periodic-DW": "period_s",
          "DW-feedback": "every", "DW-golden": "every", "DW-guarded": "every", "DFS-online": "every",
          "DFS-golden": "every"}


class StrategyError(ValueError):
    """A strategy name or parameter that cannot run."""


def _check_burst_kind(kind: str) -> None:
    if kind not in LINED:
        raise StrategyError(f"{kind}: a burst (k/T) is for the window steps beside the line feedback "
                            f"({', '.join(LINED)}) only")


@dataclass(frozen=True)
class Strategy:
    """One strategy: kind (KINDS) and its parameter; gain [1] (default 0.5; the window steps of
    DW-golden, DW-guarded and DFS-golden 0.1, their line feedback always 0.5) and averages (pattern
    cycles per step) of the feedbacks.

    every: a test pulse every `every` pulses (DW-feedback, DW-golden, DW-guarded, DFS-online, DFS-golden; >= 2);
    period_s: machine time between the starts of two procedures [s] (periodic-DW; > 0);
    pulses: nominal pulses per one-to-one step (>= 2);
    burst_s: beside the line feedback only (DW-golden, DW-guarded, DFS-golden; name `kind:k/T`): the
    window steps and their test pulses stop after T s of machine time [s] (> 0), and the line
    feedback then holds the golden orbit as the steps left it (golden-line) for the rest of the run;
    None: the steps go on to the end."""

    kind: str
    every: int | None = None
    period_s: float | None = None
    pulses: int | None = None
    gain: float | None = None  # None: DW_GOLDEN_GAIN for DW-golden, DW-guarded and DFS-golden, else 0.5
    averages: int = 2
    burst_s: float | None = None

    def __post_init__(self):
        if self.gain is None:  # frozen: set once, here
            object.__setattr__(self, "gain", DW_GOLDEN_GAIN if self.kind in LINED else 0.5)
        if self.kind not in KINDS:
            raise StrategyError(f"unknown strategy {self.kind!r}; known: {', '.join(KINDS)} "
                                "(periodic-DW:T [s], DW-feedback:k, DW-golden:k, DW-guarded:k, DFS-online:k, DFS-golden:k, "
                                "one-to-one[:N], "
                                "golden-orbit[:N], golden-line[:N])")
        if self.kind in PATTERNED:
            if self.every is None or isinstance(self.every, bool) or int(self.every) != self.every or self.every < 2:
                raise StrategyError(f"{self.kind}: k (a test pulse every k pulses) must be an integer >= 2, "
                                    f"got {self.every!r} (k = 1 would leave no luminosity pulse)")
        if self.kind == "periodic-DW":
            if self.period_s is None or not math.isfinite(self.period_s) or self.period_s <= 0:
                raise StrategyError(f"periodic-DW: the period T must be > 0 s, got {self.period_s!r}")
        if self.kind in DEFAULT_PULSES and (self.pulses is None or int(self.pulses) != self.pulses or self.pulses < 2):
            raise StrategyError(f"{self.kind}: nominal pulses per step must be an integer >= 2, got {self.pulses!r}")
        if not (isinstance(self.gain, (int, float)) and 0.0 < self.gain <= 1.0):
            raise StrategyError(f"{self.kind}: gain must be in (0, 1], got {self.gain!r}")
        if isinstance(self.averages, bool) or int(self.averages) != self.averages or self.averages < 1:
            raise StrategyError(f"{self.kind}: averages must be an integer >= 1, got {self.averages!r}")
        if self.burst_s is not None:
            _check_burst_kind(self.kind)
            if isinstance(self.burst_s, bool) or not isinstance(self.burst_s, (int, float)) \
                    or not math.isfinite(self.burst_s) or self.burst_s <= 0:
                raise StrategyError(f"{self.kind}: the burst T must be > 0 s, got {self.burst_s!r}")

    @classmethod
    def parse(cls, text: str, **options) -> "Strategy":
        """'none', 'one-to-one[:N]', 'golden-orbit[:N]', 'golden-line[:N]', 'periodic-DW:T',
        'DW-feedback:k', 'DW-golden:k', 'DW-guarded:k', 'DFS-online:k', 'DFS-golden:k', and for the
        last three 'kind:k/T' (window steps for the first T s only, burst_s);
        options: gain, averages (StrategyError on anything else)."""
        unknown = set(options) - {"gain", "averages"}
        if unknown:
            raise StrategyError(f"unknown strategy option(s) {sorted(unknown)}; known: averages, gain")
        kind, sep, arg = str(text).strip().partition(":")
        if kind not in KINDS:
            cls(kind)  # raises with the list of kinds
        if kind == "none":
            if sep:
                raise StrategyError("strategy 'none' takes no parameter")
            return cls(kind, **options)
        if kind in DEFAULT_PULSES and not sep:
            return cls(kind, pulses=DEFAULT_PULSES[kind], **options)
        if not sep or not arg:
            raise StrategyError(f"strategy {kind!r} needs its parameter: {kind}:<{_PARAM[kind]}>")
        burst = None
        if "/" in arg:  # kind:k/T, a burst of window steps (LINED kinds; __post_init__ refuses the others)
            arg, _, t = arg.partition("/")
            try:
                burst = float(t)
            except ValueError:
                raise StrategyError(f"strategy {kind!r}: burst {t!r} is not a number of seconds") from None
            _check_burst_kind(kind)  # here too: the other kinds' own checks would speak first
        try:
            value = float(arg)
        except ValueError:
            raise StrategyError(f"strategy {kind!r}: parameter {arg!r} is not a number") from None
        if kind == "periodic-DW":
            return cls(kind, period_s=value, **options)
        if not value.is_integer():
            raise StrategyError(f"strategy {kind!r}: {_PARAM[kind]} must be an integer, got {arg!r}")
        if burst is not None:
            return cls(kind, every=int(value), burst_s=burst, **options)  # __post_init__ checks T
        if kind in DEFAULT_PULSES:
            return cls(kind, pulses=int(value), **options)
        return cls(kind, every=int(value), **options)

    @property
    def name(self) -> str:
        """The strategy's name as `parse` reads it (one-to-one without its default N)."""
        if self.kind == "none":
            return "none"
        if self.kind in DEFAULT_PULSES:
            return self.kind if self.pulses == DEFAULT_PULSES[self.kind] else f"{self.kind}:{self.pulses}"
        if self.kind == "periodic-DW":
            return f"periodic-DW:{self.period_s:g}"
        return f"{self.kind}:{self.every}" + ("" if self.burst_s is None else f"/{self.burst_s:g}")

    @property
    def nominal_test_fraction(self) -> float:
        """The pattern's share of the beam (1/k for the feedbacks, else 0) [1]."""
        return 1.0 / self.every if self.kind in PATTERNED else 0.0

    def correction_settings(self, dw: CorrectionSettings | None = None) -> CorrectionSettings | None:
        """The correction settings the strategy runs (None for 'none'): DW (periodic-DW,
        DW-feedback; `dw`, default the seed's set-up), one-to-one, or DFS at a per-mille offset."""
        dw = dw if dw is not None else CorrectionSettings(method="DW")
        if self.kind in ("periodic-DW", "DW-feedback", "DW-golden", "DW-guarded"):
            return dw
        if self.kind in DEFAULT_PULSES:
            return dataclasses.replace(dw, method="one-to-one", schedule=[])
        if self.kind in ("DFS-online", "DFS-golden"):
            # the procedure's weights, as every strategy (docs/operation.md, the pilot: with the weight 100
            # chosen for a 1 % beam it steers nearly one-to-one; with the inverse-noise-variance weights
            # it follows the noise of the per-mille difference and the emittance grows)
            return dataclasses.replace(dw, method="DFS", delta=DFS_ONLINE_DELTA, schedule=[])
        return None

    def conditions(self, bpm_resolution: float, dw: CorrectionSettings | None = None) -> list:
        """The beam conditions whose responses the strategy's feedback needs (none for
        'none' and periodic-DW, whose procedure measures its own)."""
        if self.kind in ("none", "periodic-DW"):
            return []
        s = self.correction_settings(dw)
        return [NOMINAL] + [c for c, _ in s.terms(bpm_resolution)]


@dataclass
class StrategyRun:
    """A run's live state and its account (read by an observer of the pulses while it runs).

    dedicated: a dedicated procedure is running now (its pulses are no luminosity);
    dedicated_pulses: pulses of the dedicated procedures; procedures: how many ran;
    steps: feedback window steps; pulses: the run's pulses (interface count)."""

    strategy: Strategy
    dedicated: bool = False
    dedicated_pulses: int = 0
    procedures: int = 0
    steps: int = 0
    line_steps: int = 0  # steps of the whole-line orbit feedback (golden-line, DW-golden)
    pulses: int = 0
    beam: dict = field(default_factory=dict)  # the interface's beam account at the end


def machine_pulses(seconds: float) -> int:
    """The machine pulses in `seconds` of machine time (> 0; pulse n at n / 50 s), at least 1: a
    periodic-DW period, a burst's length (dw_corrector's feedback_burst_s counts it so too)."""
    return max(1, int(round(float(seconds) * PULSE_RATE)))


def _nominal_pulses(iface: MachineInterface, n: int) -> None:
    while n > 0:
        k = min(CHUNK, n)
        iface.acquire(k)
        n -= k


def run_strategy(iface: MachineInterface, strategy: Strategy, duration_pulses: int,
                 responses: dict | None = None, dw: CorrectionSettings | None = None,
                 run: StrategyRun | None = None, golden=None,
                 progress: Callable[[dict], None] | None = None) -> StrategyRun:
    """Run `strategy` for `duration_pulses` pulses of the interface from the machine as it is.

    responses: {BeamCondition: (R_x, R_y)} for `strategy.conditions(...)` (the feedbacks;
    KeyError naming the condition if one is missing); dw: the DW settings (default
    CorrectionSettings(method='DW')); golden: (x, y) reference readings [m] (golden-orbit);
    run: the StrategyRun to update (an observer may hold
    it). The last feedback step or procedure window may end up to one step after
    `duration_pulses` (a step is never cut); the caller counts only the pulses it wants.
    """
    if isinstance(duration_pulses, bool) or int(duration_pulses) != duration_pulses or duration_pulses < 0:
        raise StrategyError(f"duration must be a whole number of pulses >= 0, got {duration_pulses!r}")
    run = run if run is not None else StrategyRun(strategy)
    p0 = iface.pulses_used()
    end = p0 + int(duration_pulses)
    kind = strategy.kind
    if kind == "none":
        _nominal_pulses(iface, end - p0)
    elif kind == "periodic-DW":
        period = machine_pulses(strategy.period_s)
        settings = strategy.correction_settings(dw)
        next_start = p0 + period
        while iface.pulses_used() < end:
            now = iface.pulses_used()
            if now < next_start:
                _nominal_pulses(iface, min(next_start, end) - now)
                continue
            run.dedicated = True
            try:
                run_correction(iface, settings, stop=lambda: iface.pulses_used() >= end)
            finally:
                run.dedicated = False
            run.dedicated_pulses += iface.pulses_used() - now
            run.procedures += 1
            next_start = now + period  # T from one start to the next; back to back if a run is longer
    else:
        settings = strategy.correction_settings(dw)
        need = strategy.conditions(iface.layout.bpm_resolution, dw)
        if responses is None:
            raise StrategyError(f"{strategy.name}: give the responses (measured before the run); "
                                "a start-up measurement would fall inside the run")
        missing = [c for c in need if c not in responses]
        if missing:
            raise KeyError(f"{strategy.name}: no response given for condition(s) {missing}")
        if kind in ("golden-orbit", "golden-line") + LINED and golden is None:
            raise StrategyError(f"{kind}: give the golden orbit (the corrected machine's readings)")
        given = dict(responses_from=lambda _iface, conds: {c: responses[c] for c in conds}, max_pulses=end - p0)
        if kind in ORBIT:
            fb = FeedbackSettings(every=int(strategy.pulses), averages=1, gain=strategy.gain,
                                  golden=golden if kind == "golden-orbit" else None, **given)
        elif kind == "golden-line":
            fb = FeedbackSettings(line_every=int(strategy.pulses), line_gain=strategy.gain, golden=golden, **given)
        else:  # the patterned feedbacks; DW-golden and DFS-golden with the line feedback beside them
            line = dict(line_every=LINE_PULSES, line_gain=LINE_GAIN, golden=golden) if kind in LINED else {}
            if kind in TOWARD_TARGET:
                line["window_reference"] = "target"
            fb = FeedbackSettings(every=int(strategy.every), averages=int(strategy.averages), gain=strategy.gain,
                                  **line, **given)

        def step(entry):
            run.steps += 1
            if progress is not None:
                progress(entry)
        if strategy.burst_s is None:
            res = run_feedback(iface, settings, fb, progress=step)
        else:  # window steps for the burst only, then golden-line holding the golden orbit as they left it
            res = run_feedback_burst(iface, settings, fb, machine_pulses(strategy.burst_s), progress=step)
        run.line_steps = res.line_steps
    run.pulses = iface.pulses_used() - p0
    run.beam = iface.beam_account()
    return run


__all__ = ["CHUNK", "DEFAULT_PULSES", "DFS_ONLINE_DELTA", "DW_GOLDEN_GAIN", "KINDS", "LINED", "LINE_GAIN", "LINE_PULSES",
           "ONE_TO_ONE_PULSES", "ORBIT", "PATTERNED", "Strategy", "StrategyError", "StrategyRun", "TOWARD_TARGET",
           "machine_pulses", "run_strategy"]
