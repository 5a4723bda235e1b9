"""The operation study (issue 14 item 4): strategies against time on drifting machines.

One task is (machine, seed, strategy, duration, profile, machine overrides,
options). It runs in two phases:

1. **Static phase** (not machine time of the run): the machine's static
   twin (the task's machine with ground motion, vibration and BPM offset
   drift set to zero; the same seed, so the same misalignment and the same
   static errors: BPM gains, corrector calibration, gradient errors) is
   corrected by the DW procedure, and then the full-line responses of every
   condition a feedback strategy needs (nominal, DW's N/10 at p0 +- delta,
   on-line DFS's p0 + 1e-3) are measured on it by the procedure's +-dtheta
   kicks. Measured rather than taken from the design model because they then
   carry this machine's BPM gains, corrector calibration and gradient errors,
   as a control room's measurement would; measured before machine time 0
   because the responses do not depend on the offsets that ground motion
   moves (linear_model.py: R is offset independent), so a start-up
   measurement inside the run would only add its dedicated pulses and its
   kicked-orbit emittance to the averages. Its pulses are counted apart
   (`static_pulses`). Last, GOLDEN_PULSES nominal pulses are averaged: the
   golden orbit of the golden-orbit feedback. The phase is cached per machine, seed, static
   parameters, DW settings and version in `<out>/static/` (a file lock: two
   workers never correct the same machine twice), so every strategy of a
   machine starts from the very same corrected state.
2. **Run**: the moving machine (pulse n at n / 50 s from 0) gets the static
   phase's kicks and runs the strategy (correction/strategies.py) for
   `duration_s`. Every pulse is watched: the truth gamma eps_y of the
   delivered (nominal, not dedicated) pulses, the BPM orbit rms of those
   pulses, and the pulses spent on tests (pattern pulses and every pulse of a
   dedicated procedure). Every `sample_s` of machine time one sample is kept:
   the mean and last delivered eps_y, the eps_y of the beam as set (no jitter,
   `Machine.final_truth_emittance`), the orbit rms, the pulse counts. A 24 h
   run at 30 s is 2880 samples.

The same ground-motion seed and the same jitter draws (both from the machine
seed) make every strategy of a machine see the same moving machine, so
strategies compare pulse by pulse. The BPM noise stream is the task's own.

Results append to `results.jsonl` keyed like the error study's (task
fields, strategy, resolved machine parameters, version), so a rerun resumes
and does no task twice; `write_operation_summary` and `plot_operation` make
the table and the two figures (eps vs time per strategy; time-averaged eps
vs test fraction).
"""
from __future__ import annotations

import dataclasses
import fcntl
import functools
import json
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

from .. import __version__
from ..control.in_process import InProcessMachine
from ..correction.feedback import measure_responses
from ..correction.loop import run_correction
from ..correction.settings import NOMINAL, BeamCondition, CorrectionSettings
from ..correction.strategies import KINDS, Strategy, StrategyError, StrategyRun, run_strategy
from ..engine.config import load_machine_config
from ..engine.ground_motion import PULSE_RATE
from ..engine.machine import Machine
from ..engine.test_pattern import is_nominal
from .study import _ends_with_newline, _execute, _hash, _latest_by, is_failed, load_results, machine_parameters, \
    machine_seed, write_failed

# the time-dependent parameters the static twin sets to zero
MOVING_PARAMETERS = ("ground_motion_atl", "quadrupole_vibration_rms", "bpm_offset_drift")
GOLDEN_PULSES = 100  # nominal pulses averaged for the golden orbit (the BPM noise / 10)
# the DW feedback beside the whole-line orbit feedback (DW-golden) at the four fractions; the
# window-step DW feedback alone (DW-feedback:k) degrades full A (docs/operation.md) and stays a named choice
DEFAULT_STRATEGIES = ("none", "one-to-one", "golden-orbit", "golden-line", "periodic-DW:600", "DW-golden:10",
                      "DW-golden:50", "DW-golden:200", "DW-golden:1000", "DFS-online:10", "DFS-golden:10")
SAMPLE_FIELDS = ("t_s", "eps_mean", "eps_last", "eps_set", "orbit_rms_y", "delivered", "tests", "lost")


@dataclass
class OperationTask:
    """One run. duration_s, sample_s: machine time [s]; profile: 'name[:variant]' or '' (applied
    before machine_overrides); settings: CorrectionSettings overrides of the DW set-up (the static
    correction, periodic-DW, the feedbacks); options: strategy gain/averages; bpm_resolution [m]
    (None: the machine file's); longitudinal_jitter: 'tracked' (default: every pulse with
    population or energy jitter tracked, exact) or 'derivative' (jitter_model.py: cheaper only where the kicks and offsets stay
    put; on a moving full A with the profile's vibration it refreshes every 25 pulses and is slower,
    docs/operation.md)."""

    machine: str
    seed: int
    strategy: str
    duration_s: float
    profile: str = "operational:noisy"
    machine_overrides: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    options: dict = field(default_factory=dict)
    sample_s: float = 30.0
    bpm_resolution: float | None = None
    longitudinal_jitter: str = "tracked"  # Machine's: pulses with population/energy jitter (jitter_model.py)

    @property
    def task_id(self) -> str:
        return _hash(dataclasses.asdict(self))

    @property
    def key(self) -> str:
        """Resume key: the task's fields, the strategy and the correction settings it runs, the resolved
        machine parameters, the version."""
        strategy = self.parsed()
        runs = strategy.correction_settings(self.dw_settings())  # what it runs, so an edited strategy reruns
        return _hash(dict(task=dataclasses.asdict(self), strategy=dataclasses.asdict(strategy),
                          correction=None if runs is None else dataclasses.asdict(runs),
                          machine=machine_parameters(self.machine, self.overrides()), version=__version__))

    def parsed(self) -> Strategy:
        return Strategy.parse(self.strategy, **self.options)

    def overrides(self) -> dict:
        """The machine parameter overrides: the profile's, then machine_overrides."""
        return _overrides(self.profile, self.machine_overrides)

    def dw_settings(self) -> CorrectionSettings:
        return CorrectionSettings.from_dict(dict(dict(method="DW"), **self.settings))


def _overrides(profile: str, machine_overrides: dict) -> dict:
    over = {}
    if profile:
        from ..engine.profiles import load_profile

        name, _, variant = profile.partition(":")
        over.update(load_profile(name, variant or None))
    over.update(machine_overrides or {})
    return over


def make_operation_tasks(machines, seeds, strategies, duration_s: float, profile: str = "operational:noisy",
                         machine_overrides: dict | None = None, settings: dict | None = None,
                         options: dict | None = None, sample_s: float = 30.0,
                         bpm_resolution: float | None = None,
                         longitudinal_jitter: str = "tracked") -> list[OperationTask]:
    """The tasks, strategy-major (so parallel workers start on different machines); every input is
    checked first (ValueError with the reason: unknown strategy, k < 2, duration or sample <= 0,
    a machine file or profile that does not load, a bad DW setting), before anything runs."""
    if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"operation: duration must be > 0 s of machine time, got {duration_s!r}")
    if not (isinstance(sample_s, (int, float)) and math.isfinite(sample_s) and sample_s > 0):
        raise ValueError(f"operation: sample interval must be > 0 s, got {sample_s!r}")
    if sample_s * PULSE_RATE < 1:
        raise ValueError(f"operation: sample interval {sample_s} s is shorter than one pulse")
    from ..engine.jitter_model import LONGITUDINAL_JITTER_MODES

    if longitudinal_jitter not in LONGITUDINAL_JITTER_MODES:
        raise ValueError(f"operation: longitudinal_jitter must be one of {LONGITUDINAL_JITTER_MODES}, "
                         f"got {longitudinal_jitter!r}")
    seeds = [int(s) for s in seeds]
    if not seeds or not list(machines):
        raise ValueError("operation: no machine or no seed")
    parsed = [Strategy.parse(s, **(options or {})) for s in strategies]  # StrategyError (a ValueError)
    if not parsed:
        raise ValueError("operation: no strategy")
    CorrectionSettings.from_dict(dict(dict(method="DW"), **(settings or {})))
    over = _overrides(profile, machine_overrides or {})
    for m in machines:
        load_machine_config(m, **over)  # ConfigError names the key
    names = list(dict.fromkeys(p.name for p in parsed))
    return [OperationTask(m, s, n, float(duration_s), profile, dict(machine_overrides or {}), dict(settings or {}),
                          dict(options or {}), float(sample_s), bpm_resolution, longitudinal_jitter)
            for m in machines for n in names for s in seeds]


# ------------------------------------------------------------------ static phase
def _condition_key(c: BeamCondition) -> str:
    return json.dumps(dataclasses.asdict(c), sort_keys=True)


def feedback_conditions(bpm_resolution: float, dw: CorrectionSettings) -> list[BeamCondition]:
    """Every condition whose response some feedback strategy needs (nominal first)."""
    out = [NOMINAL]
    for text in ("one-to-one", "DW-feedback:10", "DFS-online:10"):
        for c in Strategy.parse(text).conditions(bpm_resolution, dw):
            if c not in out:
                out.append(c)
    return out


def static_key(task: OperationTask) -> str:
    over = dict(task.overrides(), **{k: 0.0 for k in MOVING_PARAMETERS})
    return _hash(dict(machine=task.machine, seed=machine_seed(task.machine, task.seed),
                      params=machine_parameters(task.machine, over), settings=dataclasses.asdict(task.dw_settings()),
                      bpm_resolution=task.bpm_resolution, longitudinal_jitter=task.longitudinal_jitter,
                      version=__version__))


def static_phase(task: OperationTask, cache_dir: str | None) -> dict:
    """The DW-corrected static twin and its measured responses (cached in cache_dir, locked)."""
    key = static_key(task)
    if cache_dir is None:
        return _static_phase(task, key)
    os.makedirs(cache_dir, exist_ok=True)
    path = os.path.join(cache_dir, f"{task.machine.replace('/', '_')}_{key}.npz")
    with open(path + ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # a second worker waits for the first and then reads its file
        try:
            if os.path.exists(path):
                return _load_static(path)
            st = _static_phase(task, key)
            _save_static(path, st)
            return st
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _static_phase(task: OperationTask, key: str) -> dict:
    t0 = time.perf_counter()
    over = dict(task.overrides(), **{k: 0.0 for k in MOVING_PARAMETERS})
    m = Machine(load_machine_config(task.machine, **over), seed=machine_seed(task.machine, task.seed),
                noise_seed=int(key[:8], 16), bpm_resolution=task.bpm_resolution,
                longitudinal_jitter=task.longitudinal_jitter)
    iface = InProcessMachine(m)
    dw = task.dw_settings()
    res = run_correction(iface, dw)
    dw_pulses = iface.pulses_used()
    conds = feedback_conditions(iface.layout.bpm_resolution, dw)
    resp = measure_responses(iface, dataclasses.replace(dw, response="measured"), conds)
    response_pulses = iface.pulses_used() - dw_pulses
    golden = iface.acquire(GOLDEN_PULSES)
    out, _ = m.track_truth()
    return dict(kicks_x=np.asarray(res.kicks_x, dtype=float), kicks_y=np.asarray(res.kicks_y, dtype=float),
                emittance_y=float(out.emittance_y[-1]), emittance_x=float(out.emittance_x[-1]),
                dw_pulses=int(dw_pulses), response_pulses=int(response_pulses), golden_pulses=GOLDEN_PULSES,
                golden_x=np.asarray(golden.x, dtype=float), golden_y=np.asarray(golden.y, dtype=float), responses=resp,
                wall_s=time.perf_counter() - t0, key=key)


def _save_static(path: str, st: dict) -> None:
    conds = list(st["responses"])
    arrays = {f"rx{i}": st["responses"][c][0] for i, c in enumerate(conds)}
    arrays.update({f"ry{i}": st["responses"][c][1] for i, c in enumerate(conds)})
    meta = {k: v for k, v in st.items() if k not in ("kicks_x", "kicks_y", "golden_x", "golden_y", "responses")}
    meta["conditions"] = [_condition_key(c) for c in conds]
    tmp = path + ".tmp.npz"
    np.savez(tmp, kicks_x=st["kicks_x"], kicks_y=st["kicks_y"], golden_x=st["golden_x"], golden_y=st["golden_y"],
             meta=np.array(json.dumps(meta)), **arrays)
    os.replace(tmp, path)


def _load_static(path: str) -> dict:
    with np.load(path) as z:
        meta = json.loads(str(z["meta"]))
        resp = {BeamCondition(**json.loads(c)): (z[f"rx{i}"].copy(), z[f"ry{i}"].copy())
                for i, c in enumerate(meta.pop("conditions"))}
        return dict(meta, kicks_x=z["kicks_x"].copy(), kicks_y=z["kicks_y"].copy(), golden_x=z["golden_x"].copy(),
                    golden_y=z["golden_y"].copy(), responses=resp, cached=True)


# ------------------------------------------------------------------ the run
class _Observer:
    """Watches every pulse of the run: delivered-pulse truth and orbit, test pulses, samples."""

    def __init__(self, machine: Machine, run: StrategyRun, n_total: int, every: int):
        self.m, self.run, self.n_total, self.every = machine, run, n_total, every
        self.nominal = machine.cfg.bunch_population
        self.samples = {k: [] for k in SAMPLE_FIELDS}
        self.first = None
        self._made = {}  # deferred pulse -> (dedicated, its 'as set' truth at a sample) at its moment (made)
        self._reset()
        self.sum_eps = 0.0
        self.delivered = 0
        self.tests = 0
        self.lost = 0

    def _reset(self):
        self._eps, self._orbit, self._last, self._tests, self._lost = [], [], None, 0, 0

    def _sample(self, i: int) -> bool:
        return i % self.every == 0 or i == self.n_total

    def made(self, p) -> None:
        """At the moment of pulse p (its readings may come later, Machine.pulse(defer=True)):
        whether the run is in a dedicated procedure, and at a sample pulse the beam as set without
        jitter, from the machine as it is now. A pulse read already (not deferred: the watcher
        ran inside Machine.pulse, at the pulse's moment) was taken then."""
        i = p.pulse_id
        if p.truth is None and i <= self.n_total:
            self._made[i] = (self.run.dedicated, self._eps_set_now() if self._sample(i) else None)

    def _eps_set_now(self):
        if is_nominal(self.m.condition, self.nominal) and not self.run.dedicated:
            e = self.m.final_truth_emittance()[1]
            return float(e) if math.isfinite(e) else None
        return None

    def __call__(self, p) -> None:
        i = p.pulse_id
        if i > self.n_total:
            return
        deferred = self._made.pop(i, None)
        dedicated = self.run.dedicated if deferred is None else deferred[0]
        if dedicated or not is_nominal(p.condition, self.nominal):
            self._tests += 1
            self.tests += 1
        else:
            e = float(p.truth.emittance_y)
            if math.isfinite(e):
                self._eps.append(e)
                self._last = e
                self.sum_eps += e
                self.delivered += 1
                if self.first is None:
                    self.first = e
                with np.errstate(invalid="ignore"):
                    self._orbit.append(float(np.sqrt(np.nanmean(np.where(p.valid, p.bpm_y, np.nan) ** 2))))
            else:
                self._lost += 1
                self.lost += 1
        if self._sample(i):
            self._flush(i, self._eps_set_now() if deferred is None else deferred[1])

    def _flush(self, i: int, eps_set) -> None:
        row = dict(t_s=i / PULSE_RATE, eps_mean=float(np.mean(self._eps)) if self._eps else None,
                   eps_last=self._last, eps_set=eps_set,
                   orbit_rms_y=float(np.mean(self._orbit)) if self._orbit else None,
                   delivered=len(self._eps), tests=self._tests, lost=self._lost)
        for k in SAMPLE_FIELDS:
            self.samples[k].append(row[k])
        self._reset()


def _observe(m: Machine, obs: _Observer) -> None:
    """Install obs on m: at the moment of every pulse, whoever asks for it (the samples' 'as set'
    truth), and on every pulse's readings and truth (made later for a deferred block)."""
    inner = m.pulse

    def pulse(**kw):
        p = inner(**kw)
        obs.made(p)
        return p
    m.pulse = pulse
    m.watchers.append(obs)


def _record(task: OperationTask) -> dict:
    return dict(dataclasses.asdict(task), key=task.key, task_id=task.task_id, version=__version__)


def failed_operation(task: OperationTask, error: str, wall_s: float = 0.0) -> dict:
    return dict(_record(task), status="failed", error=error, wall_s=wall_s)


def run_operation_task(task: OperationTask | dict, cache_dir: str | None = None) -> dict:
    """Run one task (static phase, cached in cache_dir; then the run); a JSON-serialisable result.
    A machine that cannot be built or a crash is a 'failed' record, not an exception."""
    if isinstance(task, dict):
        task = OperationTask(**task)
    t0 = time.perf_counter()
    try:
        strategy = task.parsed()
        cfg = load_machine_config(task.machine, **task.overrides())
        st = static_phase(task, cache_dir)
    except Exception as exc:  # noqa: BLE001 - recorded, the study goes on
        return failed_operation(task, f"static phase: {type(exc).__name__}: {exc}", time.perf_counter() - t0)
    t1 = time.perf_counter()
    try:
        m = Machine(cfg, seed=machine_seed(task.machine, task.seed), noise_seed=int(task.task_id[:8], 16),
                    bpm_resolution=task.bpm_resolution, longitudinal_jitter=task.longitudinal_jitter)
        iface = InProcessMachine(m)
        iface.set_correctors(st["kicks_x"], st["kicks_y"])
        if m.time != 0.0:
            raise RuntimeError(f"the run must start at machine time 0, not {m.time} s")
    except Exception as exc:  # noqa: BLE001
        return failed_operation(task, f"moving machine: {type(exc).__name__}: {exc}", time.perf_counter() - t0)
    n = int(round(task.duration_s * PULSE_RATE))
    run = StrategyRun(strategy)
    obs = _Observer(m, run, n, max(1, int(round(task.sample_s * PULSE_RATE))))
    _observe(m, obs)
    error = None
    try:
        run_strategy(iface, strategy, n, responses=st["responses"], dw=task.dw_settings(), run=run,
                     golden=(st["golden_x"], st["golden_y"]))
    except Exception as exc:  # noqa: BLE001 - a diverging run is a result with its error
        error = f"{type(exc).__name__}: {exc}"
    try:
        m.flush()  # a block cut short by the error: the pulses it made are counted too
    except Exception as exc:  # noqa: BLE001
        error = error or f"{type(exc).__name__}: {exc}"
    total = obs.delivered + obs.tests + obs.lost
    means = [v for v in obs.samples["eps_mean"] if v is not None]
    sets = [v for v in obs.samples["eps_set"] if v is not None]
    return dict(_record(task), status="done", error=error, machine_seed=machine_seed(task.machine, task.seed),
                strategy_name=strategy.name, kind=strategy.kind,
                static_emittance_y=st["emittance_y"], static_emittance_x=st["emittance_x"],
                static_pulses=st["dw_pulses"] + st["response_pulses"] + st["golden_pulses"],
                static_dw_pulses=st["dw_pulses"],
                static_response_pulses=st["response_pulses"], static_cached=bool(st.get("cached", False)),
                emittance_y_start=obs.first,
                emittance_y_mean=obs.sum_eps / obs.delivered if obs.delivered else None,
                emittance_y_end=means[-1] if means else None,
                emittance_y_set_mean=float(np.mean(sets)) if sets else None,
                pulses=total, delivered=obs.delivered, test_pulses=obs.tests, lost_pulses=obs.lost,
                test_fraction=obs.tests / total if total else None,
                dedicated_pulses=run.dedicated_pulses, procedures=run.procedures, steps=run.steps,
                line_steps=run.line_steps,
                pulses_run=run.pulses, beam=run.beam, samples=obs.samples,
                jitter_model=None if m.noise_free.jitters is None else m.noise_free.jitters.stats(),
                wall_s=time.perf_counter() - t0, wall_static_s=t1 - t0, wall_run_s=time.perf_counter() - t1)


def run_operation_study(tasks: list[OperationTask], out_dir: str, workers: int | None = None,
                        scheduler: str | None = None, progress_bar: bool = True) -> list[dict]:
    """Run the tasks not yet done in out_dir/results.jsonl (workers 0: here, one after the
    other; else Dask workers as the error study's); returns the latest result of every task."""
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "results.jsonl")
    done = {r["key"] for r in load_results(path) if not is_failed(r)}
    todo = [t for t in tasks if t.key not in done]
    cache = os.path.join(out_dir, "static")
    if todo and workers == 0:
        with open(path, "a", encoding="utf-8") as fh:
            if fh.tell() > 0 and not _ends_with_newline(path):
                fh.write("\n")
            for t in todo:
                fh.write(json.dumps(run_operation_task(t, cache)) + "\n")
                fh.flush()
    elif todo:
        _execute(todo, path, workers, scheduler, progress_bar, fn=functools.partial(_run_dict, cache_dir=cache),
                 failed=failed_operation, desc="operation")
    keys = {t.key for t in tasks}
    return _latest_by([r for r in load_results(path) if r.get("key") in keys], lambda r: r["key"])


def _run_dict(task: dict, cache_dir: str) -> dict:
    return run_operation_task(OperationTask(**task), cache_dir)


def operation_results(out_dir: str) -> list[dict]:
    """Every task of a study directory once (the last completed record of each task_id)."""
    return _latest_by(load_results(os.path.join(out_dir, "results.jsonl")), lambda r: r["task_id"])


# ------------------------------------------------------------------ summary
def _group_key(r: dict) -> tuple:
    return (r["machine"], r["duration_s"], r["profile"], json.dumps(r.get("machine_overrides") or {}, sort_keys=True),
            json.dumps(r.get("settings") or {}, sort_keys=True))


def summarize_operation(results: list[dict]) -> list[dict]:
    """Per (machine, duration, profile, overrides, settings) and strategy: machines n, the static
    optimum (median), the time-averaged eps_y (median, p90 over machines), the end (median, p90),
    the ratio time-average / static optimum per machine (median, p90), the test fraction (mean)."""
    from .tables import percentile

    groups: dict = {}
    for r in results:
        if not is_failed(r):
            groups.setdefault(_group_key(r) + (r["strategy_name"],), []).append(r)
    rows = []
    for (machine, dur, prof, over, sett, name), rs in groups.items():
        def arr(k):
            return np.array([np.inf if r[k] is None else r[k] for r in rs], dtype=float)
        mean, end, stat = arr("emittance_y_mean"), arr("emittance_y_end"), arr("static_emittance_y")
        as_set = arr("emittance_y_set_mean")
        ratio = mean / stat
        rows.append(dict(machine=machine, duration_s=dur, profile=prof, machine_overrides=json.loads(over),
                         settings=json.loads(sett), strategy=name, kind=rs[0]["kind"], n=len(rs),
                         static=float(np.median(stat)), mean=float(np.median(mean)), mean_p90=percentile(mean, 90),
                         end=float(np.median(end)), end_p90=percentile(end, 90), set_mean=float(np.median(as_set)),
                         ratio=float(np.median(ratio)), ratio_p90=percentile(ratio, 90),
                         test_fraction=float(np.mean([r["test_fraction"] or 0.0 for r in rs])),
                         errors=sum(1 for r in rs if r.get("error")),
                         wall_run_s=float(np.median([r["wall_run_s"] for r in rs]))))
    order = {k: i for i, k in enumerate(KINDS)}
    rows.sort(key=lambda r: (r["machine"], r["duration_s"], r["profile"], order.get(r["kind"], 9), r["test_fraction"]))
    return rows


def write_operation_summary(results: list[dict], out_dir: str) -> list[str]:
    """summary.json and summary.md (eps in 1e-8 m rad)."""
    rows = summarize_operation(results)
    files = [os.path.join(out_dir, "summary.json"), os.path.join(out_dir, "summary.md")]
    with open(files[0], "w", encoding="utf-8") as fh:
        json.dump(rows, fh, indent=1)
    with open(files[1], "w", encoding="utf-8") as fh:
        fh.write("| machine | duration [s] | strategy | n | static optimum | time-averaged (median) | p90 | end (median) "
                 "| p90 | as set, time-averaged | mean / static (median) | p90 | beam on tests | errors |\n"
                 "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n")
        for r in rows:
            fh.write(f"| {r['machine']} | {r['duration_s']:g} | {r['strategy']} | {r['n']} | {_e8(r['static'])} "
                     f"| {_e8(r['mean'])} | {_e8(r['mean_p90'])} | {_e8(r['end'])} | {_e8(r['end_p90'])} | {_e8(r['set_mean'])} "
                     f"| {r['ratio']:.3g} | {r['ratio_p90']:.3g} | {r['test_fraction']:.4f} | {r['errors']} |\n")
        fh.write("\ngamma eps_y in 1e-8 m rad, medians and 90th percentiles over the machines: the truth of the "
                 "delivered (nominal, jittered) pulses, time-averaged over the run and over its last sample; 'as set': "
                 "the beam as set without jitter, averaged over the samples; static optimum: the DW-corrected static "
                 "machine, beam as set.\n")
        write_failed(fh, results, "strategy")
    return files


def _e8(v) -> str:
    return "lost" if v is None or not math.isfinite(v) else f"{v / 1e-8:.3g}"


def plot_operation(results: list[dict], out_dir: str) -> list[str]:
    """Per (machine, duration, profile, overrides): eps_y against time per strategy, and the
    time-averaged eps_y against the test fraction. Draws with pyplot; the caller picks the backend."""
    import matplotlib.pyplot as plt

    from . import figures
    from ..logs.report import save_figure

    files = []
    groups: dict = {}
    for r in results:
        if not is_failed(r):
            groups.setdefault(_group_key(r), []).append(r)
    for i, (gk, rs) in enumerate(sorted(groups.items())):
        machine, dur = gk[0], gk[1]
        tag = f"{machine}_{dur:g}s" + (f"_{i}" if len(groups) > 1 else "")
        by = {}
        for r in rs:
            by.setdefault(r["strategy_name"], []).append(r)
        fig, ax = plt.subplots(figsize=(9, 5))
        figures.emittance_vs_time(by, ax=ax, title=f"machine {machine} ({gk[2] or 'no profile'}): "
                                                   r"$\gamma\epsilon_y$ of the delivered pulses, median over machines")
        files.append(save_figure(fig, out_dir, f"emittance_vs_time_{tag}.png"))
        fig, ax = plt.subplots(figsize=(8, 5))
        figures.emittance_vs_test_fraction(by, ax=ax, title=f"machine {machine}, {dur:g} s: time-averaged "
                                                            r"$\gamma\epsilon_y$ against the beam spent on tests")
        files.append(save_figure(fig, out_dir, f"tradeoff_{tag}.png"))
    return files


__all__ = ["DEFAULT_STRATEGIES", "MOVING_PARAMETERS", "OperationTask", "StrategyError", "feedback_conditions",
           "make_operation_tasks", "operation_results", "plot_operation", "run_operation_study", "run_operation_task",
           "static_phase", "summarize_operation", "write_operation_summary"]
