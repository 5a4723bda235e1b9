"""The operation study's strategies and runner (correction/strategies.py, studies/operation.py).

Short machine A (cut at 20 GeV: 32 correctors, 78 BPMs), one machine, one minute
of machine time per run: every strategy runs and reports, the runs are paired
(the same machine at t = 0), a rerun does no task twice, one-to-one holds the
orbit of a drifting machine, bad input is refused before anything runs.
"""
import json
import os

import numpy as np
import pytest

from clic_vacc.cli import main as cli_main
from clic_vacc.control.in_process import InProcessMachine
from clic_vacc.correction.settings import CorrectionSettings
from clic_vacc.correction.strategies import Strategy, StrategyError, run_strategy
from clic_vacc.engine.config import load_machine_config
from clic_vacc.engine.machine import Machine
from clic_vacc.studies.operation import (OperationTask, make_operation_tasks, operation_results, plot_operation,
                                         run_operation_study, write_operation_summary)

SHORT = {"final_energy": 20e9}
STRATEGIES = ["none", "one-to-one", "golden-orbit", "periodic-DW:20", "DW-feedback:10", "DFS-online:10"]


def _lines(path):
    with open(path, encoding="utf-8") as fh:
        return [ln for ln in fh if ln.strip()]


@pytest.mark.slow
@pytest.mark.timeout(600)  # about 40 s unloaded: 6 runs of 3000 pulses and one static phase
def test_every_strategy_runs_reports_and_resumes(tmp_path):
    """The operational profile's noisy site with every operational error, 60 s per strategy."""
    import matplotlib

    matplotlib.use("Agg")
    out = str(tmp_path / "op")
    tasks = make_operation_tasks(["A"], [1], STRATEGIES, 60.0, profile="operational:noisy", machine_overrides=SHORT,
                                 sample_s=10.0)
    assert [t.strategy for t in tasks] == STRATEGIES
    results = run_operation_study(tasks, out, workers=0)
    by = {r["strategy_name"]: r for r in results}
    assert sorted(by) == sorted(STRATEGIES)
    for name, r in by.items():
        assert r["status"] == "done" and r["error"] is None, (name, r.get("error"))
        assert r["pulses"] == 3000 and r["pulses_run"] >= 3000
        assert len(r["samples"]["t_s"]) == 6 and r["samples"]["t_s"][-1] == pytest.approx(60.0)
        assert sum(r["samples"]["delivered"]) + sum(r["samples"]["tests"]) + sum(r["samples"]["lost"]) == 3000
        assert np.isfinite(r["emittance_y_mean"]) and r["emittance_y_mean"] > 0
        assert r["static_pulses"] > 0 and r["static_response_pulses"] > 0
    # one static phase for the machine, shared: the same optimum, the same machine at t = 0
    assert [r["static_cached"] for r in results] == [False] + [True] * (len(STRATEGIES) - 1)
    assert len({r["static_emittance_y"] for r in results}) == 1
    assert len({r["emittance_y_start"] for r in results}) == 1
    # beam on tests: none and one-to-one spend none; the patterns 1/k; the procedures their own pulses
    assert by["none"]["test_fraction"] == 0.0 and by["one-to-one"]["test_fraction"] == 0.0
    assert by["one-to-one"]["steps"] >= 50  # 3000 pulses at 50 a step
    for name in ("DW-feedback:10", "DFS-online:10"):
        assert by[name]["test_pulses"] == 300 and by[name]["test_fraction"] == pytest.approx(0.1)
        assert by[name]["steps"] > 10
    p = by["periodic-DW:20"]
    assert p["procedures"] == 2 and p["dedicated_pulses"] > 0  # at 20 s and 40 s (the next start, 60 s, is the end)
    assert p["test_pulses"] == p["dedicated_pulses"]
    assert p["test_fraction"] == pytest.approx(p["dedicated_pulses"] / 3000)
    # a rerun does no task twice; a new strategy runs alone
    path = os.path.join(out, "results.jsonl")
    before = _lines(path)
    again = run_operation_study(tasks, out, workers=0)
    assert _lines(path) == before and sorted(r["key"] for r in again) == sorted(r["key"] for r in results)
    more = make_operation_tasks(["A"], [1], STRATEGIES + ["DW-feedback:50"], 60.0, machine_overrides=SHORT,
                                sample_s=10.0)
    run_operation_study(more, out, workers=0)
    added = _lines(path)[len(before):]
    assert [json.loads(ln)["strategy"] for ln in added] == ["DW-feedback:50"]
    # the summary and the figures
    res = operation_results(out)
    files = write_operation_summary(res, out) + plot_operation(res, out)
    assert all(os.path.getsize(f) > 0 for f in files) and len(files) == 4
    rows = json.load(open(files[0], encoding="utf-8"))
    assert {r["strategy"] for r in rows} == set(STRATEGIES) | {"DW-feedback:50"}


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_one_to_one_holds_the_orbit_of_a_drifting_machine(tmp_path):
    """Ground motion at ATL 1e-13 m^2/(s m) (a test scenario, 1e5 x the quiet site), no other error:
    the free orbit (BPM readings of the delivered pulses) grows; both orbit feedbacks keep it well below,
    one-to-one (toward zero) even below the corrected machine's orbit."""
    over = dict(SHORT, ground_motion_atl=1e-13)
    tasks = make_operation_tasks(["A"], [1], ["none", "one-to-one", "golden-orbit"], 60.0, profile="",
                                 machine_overrides=over, sample_s=10.0)
    by = {r["strategy_name"]: r for r in run_operation_study(tasks, str(tmp_path / "oto"), workers=0)}
    free, zero, golden = (np.array(by[n]["samples"]["orbit_rms_y"]) for n in ("none", "one-to-one", "golden-orbit"))
    assert free[-1] > 1.5 * free[0]  # the machine drifts
    assert np.mean(zero[-3:]) < 0.6 * np.mean(free[-3:])
    assert np.mean(golden[-3:]) < 0.6 * np.mean(free[-3:])
    assert np.mean(zero[-3:]) < free[0]  # toward zero: below the corrected machine's readings (its BPM offsets)


def _short_machine(**over):
    cfg = load_machine_config("A", **dict(SHORT, **over))
    return Machine(cfg, seed=1, noise_seed=7)


def _model_responses(iface, strategy="DW-golden:10"):
    from clic_vacc.correction.feedback import measure_responses

    s = CorrectionSettings(method="DW", response="model")
    conds = Strategy.parse(strategy).conditions(iface.layout.bpm_resolution, s)
    return measure_responses(iface, s, conds)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_golden_line_holds_the_golden_orbit_of_a_drifting_machine():
    """ATL 1e-13 m^2/(s m) (a test scenario), no other error, 40 s: the free machine's readings leave
    the golden orbit by about 17 um rms; the whole-line feedback keeps them within a fifth of that.
    What is left is its lag: the free drift grows by about 17 um sqrt(0.2 s / 40 s) = 1.2 um per
    10-pulse step, and at gain 0.5 the feedback trails it by about two steps (measured 2.2 um)."""
    devs = {}
    for name in ("none", "golden-line"):
        iface = InProcessMachine(_short_machine(ground_motion_atl=1e-13))
        resp = _model_responses(iface)
        g = iface.acquire(100)
        run = run_strategy(iface, Strategy.parse(name), 2000, responses=resp, golden=(g.x, g.y))
        u = iface.acquire(50)
        devs[name] = float(np.sqrt(np.mean((u.y - g.y) ** 2)))
        if name == "golden-line":
            assert run.line_steps == 200 and run.steps == 0
    assert devs["golden-line"] < 0.2 * devs["none"], devs


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("alone, lined", [("DW-feedback:10", "DW-golden:10"), ("DFS-online:10", "DFS-golden:10")])
def test_window_step_beside_the_line_feedback_is_closed_downstream(alone, lined):
    """One window step (DW, or the on-line DFS's per-mille DFS) on the misaligned static machine (20
    cycles averaged, so only one step in the run): alone its kick change runs on downstream of the window
    as an oscillation; beside the line feedback (DW-golden, DFS-golden) the orbit downstream of the
    window's correctors is brought back to the golden orbit (to a tenth), while inside the span it moves
    to the step's new orbit."""
    from clic_vacc.correction.solver import windows_for

    moved = {}
    for name in (alone, lined):
        iface = InProcessMachine(_short_machine())
        resp = _model_responses(iface, lined)
        g = iface.acquire(100)
        strategy = Strategy.parse(name, averages=20, gain=0.5)  # the same step in both
        n_tests = len(strategy.correction_settings().terms(iface.layout.bpm_resolution))  # DW 2, DFS 1
        span = 10 * n_tests * 20  # pulses until the first window step
        closing = min(300, span - 10)  # the line feedback's pulses after the step, before the next one
        run = run_strategy(iface, strategy, span + (closing if name == lined else 0), responses=resp,
                           golden=(g.x, g.y))
        assert run.steps == 1
        u = iface.acquire(100)
        lay = iface.layout
        corr, _ = windows_for(lay, strategy.correction_settings())[0]
        after = lay.corrector_s[corr[-1] + 1]
        down = np.asarray(lay.bpm_s) > after + 1.0
        inside = (np.asarray(lay.bpm_s) > lay.corrector_s[corr[0]]) & (np.asarray(lay.bpm_s) < after)
        moved[name] = (float(np.sqrt(np.mean((u.y - g.y)[down] ** 2))), float(np.sqrt(np.mean((u.y - g.y)[inside] ** 2))))
    free_down, free_in = moved[alone]
    line_down, line_in = moved[lined]
    assert free_down > 1e-6, moved  # the step is a real change (um), not noise
    assert line_down < 0.1 * free_down, moved
    assert line_in > 0.3 * free_in, moved  # the step itself is kept


@pytest.mark.parametrize("strategies, duration, sample, message", [
    (["nonsense"], 60.0, 10.0, "unknown strategy 'nonsense'"),
    (["DW-feedback:1"], 60.0, 10.0, "must be an integer >= 2"),
    (["DW-golden:1"], 60.0, 10.0, "must be an integer >= 2"),
    (["golden-line:1"], 60.0, 10.0, "must be an integer >= 2"),
    (["DW-feedback:0"], 60.0, 10.0, "must be an integer >= 2"),
    (["DFS-online:-5"], 60.0, 10.0, "must be an integer >= 2"),
    (["DW-feedback:2.5"], 60.0, 10.0, "must be an integer"),
    (["DW-feedback"], 60.0, 10.0, "needs its parameter"),
    (["periodic-DW:0"], 60.0, 10.0, "period T must be > 0"),
    (["none:3"], 60.0, 10.0, "takes no parameter"),
    (["none"], -10.0, 10.0, "duration must be > 0"),
    (["none"], 0.0, 10.0, "duration must be > 0"),
    (["none"], 60.0, 0.0, "sample interval must be > 0"),
])
def test_bad_input_refused_before_anything_runs(tmp_path, strategies, duration, sample, message):
    with pytest.raises(ValueError, match=message):
        make_operation_tasks(["A"], [1], strategies, duration, machine_overrides=SHORT, sample_s=sample)
    out = tmp_path / "never"
    rc = cli_main(["operation", "--strategies", ",".join(strategies), "--duration", str(duration),
                   "--sample", str(sample), "--set", json.dumps(SHORT), "--workers", "0", "--out", str(out)])
    assert rc == 2 and not out.exists()


def test_bad_options_and_machine_refused():
    with pytest.raises(StrategyError, match="gain must be in"):
        Strategy.parse("DW-feedback:10", gain=0.0)
    with pytest.raises(StrategyError, match="unknown strategy option"):
        Strategy.parse("DW-feedback:10", colour=1)
    with pytest.raises(ValueError, match="not_a_parameter"):
        make_operation_tasks(["A"], [1], ["none"], 60.0, machine_overrides={"not_a_parameter": 1.0})


def test_the_key_sees_what_a_strategy_runs(monkeypatch):
    """Editing what a strategy runs (its correction settings) reruns its tasks, as editing a recipe does."""
    import dataclasses

    from clic_vacc.correction import strategies

    t = OperationTask("A", 1, "DFS-online:10", 60.0)
    before = t.key
    dfs = Strategy.parse("DFS-online:10").correction_settings()
    assert (dfs.method, dfs.delta, dfs.weight_diff) == ("DFS", 1e-3, CorrectionSettings().weight_diff)
    original = strategies.Strategy.correction_settings
    monkeypatch.setattr(strategies.Strategy, "correction_settings",
                        lambda self, dw=None: dataclasses.replace(original(self, dw), weight_diff=7.0))
    assert t.key != before


def test_strategy_names_round_trip_and_fractions():
    for text in STRATEGIES + ["one-to-one:20", "periodic-DW:1800", "golden-line", "golden-line:5", "DW-golden:50"]:
        assert Strategy.parse(Strategy.parse(text).name) == Strategy.parse(text)
    assert Strategy.parse("DW-feedback:200").nominal_test_fraction == pytest.approx(1 / 200)
    assert Strategy.parse("periodic-DW:600").nominal_test_fraction == 0.0
    assert Strategy.parse("DW-golden:50").nominal_test_fraction == pytest.approx(1 / 50)
    assert Strategy.parse("golden-line").nominal_test_fraction == 0.0 and Strategy.parse("golden-line").pulses == 10
    t = OperationTask("A", 1, "DW-feedback:10", 60.0)
    assert t.key != OperationTask("A", 1, "DW-feedback:50", 60.0).key  # the resume key sees the strategy
    assert t.key != OperationTask("A", 2, "DW-feedback:10", 60.0).key


def test_feedback_without_responses_refused_before_a_pulse():
    m = Machine(load_machine_config("A", **SHORT), seed=1)
    iface = InProcessMachine(m)
    with pytest.raises(StrategyError, match="give the responses"):
        run_strategy(iface, Strategy.parse("DW-feedback:10"), 100)
    with pytest.raises(StrategyError, match="duration"):
        run_strategy(iface, Strategy.parse("none"), -1)
    assert iface.pulses_used() == 0 and m.time == 0.0


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_dask_workers_share_the_static_phase(tmp_path):
    """The Dask path (one worker process): the results come back keyed, the static phase is computed
    once and read by the second task, a rerun does nothing."""
    tasks = make_operation_tasks(["A"], [1], ["none", "DW-feedback:10"], 5.0, profile="", machine_overrides=SHORT,
                                 sample_s=1.0)
    out = str(tmp_path / "dask")
    results = run_operation_study(tasks, out, workers=1, progress_bar=False)
    assert sorted(r["key"] for r in results) == sorted(t.key for t in tasks)
    assert all(r["status"] == "done" and r["pulses"] == 250 for r in results), results
    assert sorted(r["static_cached"] for r in results) == [False, True]
    n = len(_lines(os.path.join(out, "results.jsonl")))
    run_operation_study(tasks, out, workers=1, progress_bar=False)
    assert len(_lines(os.path.join(out, "results.jsonl"))) == n == 2


def test_cli_default_strategies_are_the_study_defaults():
    from clic_vacc.cli import build_parser
    from clic_vacc.studies.operation import DEFAULT_STRATEGIES

    args = build_parser().parse_args(["operation"])
    assert tuple(args.strategies.split(",")) == DEFAULT_STRATEGIES
    assert Strategy.parse("DW-golden:10").gain == 0.1 and Strategy.parse("DW-feedback:10").gain == 0.5
    assert Strategy.parse("DFS-golden:10").gain == 0.1 and Strategy.parse("DFS-online:10").gain == 0.5
    assert Strategy.parse("DFS-golden:10").correction_settings().method == "DFS"
    assert Strategy.parse("DW-golden:10", gain=0.3).gain == 0.3


def test_the_observer_samples_the_beam_as_set_of_pulses_read_at_once_and_of_deferred_ones():
    """The run's observer takes a sample pulse's 'as set' truth at the pulse's moment, whether the
    pulse is read at once (Machine.pulse: its watcher runs inside the pulse) or deferred (an
    acquisition block of the in-process interface: read at the block's end)."""
    from clic_vacc.correction.strategies import StrategyRun
    from clic_vacc.studies.operation import _observe, _Observer

    m = Machine(load_machine_config("A", final_energy=20e9), seed=1)
    iface = InProcessMachine(m)
    obs = _Observer(m, StrategyRun(Strategy.parse("none")), 12, 2)
    _observe(m, obs)
    want = m.final_truth_emittance()[1]  # a static machine, kicks unchanged: the same at every pulse
    for _ in range(3):
        m.pulse()  # read at once: samples at pulses 2
    iface.acquire(5)  # deferred: 4, 6, 8
    for _ in range(4):
        m.pulse()  # 10, 12
    assert obs.samples["t_s"] == [i / 50.0 for i in (2, 4, 6, 8, 10, 12)]
    assert obs.samples["eps_set"] == [want] * 6
    assert obs.delivered == 12 and not obs._made


def test_the_observer_classifies_a_deferred_pulse_by_the_run_at_its_moment():
    """Pulses made in a dedicated procedure count as its pulses even if read after it ended
    (a block cut short by an error is read later), as when each is watched as it is made."""
    from clic_vacc.correction.strategies import StrategyRun
    from clic_vacc.studies.operation import _observe, _Observer

    m = Machine(load_machine_config("A", final_energy=20e9), seed=1)
    run = StrategyRun(Strategy.parse("none"))
    obs = _Observer(m, run, 10, 5)
    _observe(m, obs)
    run.dedicated = True
    for _ in range(3):
        m.pulse(defer=True)
    run.dedicated = False
    for _ in range(2):
        m.pulse(defer=True)
    m.flush()
    assert (obs.tests, obs.delivered) == (3, 2)
    assert obs.samples["eps_set"] == [m.final_truth_emittance()[1]]  # pulse 5: made outside the procedure


def test_an_operation_run_cut_short_inside_a_block_counts_the_pulses_it_made(monkeypatch):
    """A run whose machine fails in the middle of an acquisition block (deferred pulses) reports
    the pulses made before the error, as a run whose pulses were read one by one did."""
    from clic_vacc.control.machine_control import MachineControl
    from clic_vacc.studies import operation

    def no_static_phase(task, cache_dir):
        m = Machine(load_machine_config(task.machine, **task.overrides()), seed=1)
        n = m.n_correctors
        return dict(kicks_x=np.zeros(n), kicks_y=np.zeros(n), golden_x=None, golden_y=None, responses={},
                    emittance_y=None, emittance_x=None, dw_pulses=0, response_pulses=0, golden_pulses=0)
    monkeypatch.setattr(operation, "static_phase", no_static_phase)
    real = MachineControl.pulse

    def failing(self, *a, **kw):
        if self.machine._pulse_id == 37:
            raise RuntimeError("the machine failed")
        return real(self, *a, **kw)
    monkeypatch.setattr(MachineControl, "pulse", failing)
    task = OperationTask("A", 1, "none", 2.0, machine_overrides=dict(final_energy=20e9), sample_s=0.2)
    r = operation.run_operation_task(task)
    assert r["error"] == "RuntimeError: the machine failed"
    assert r["pulses"] == 37 and r["delivered"] + r["lost_pulses"] == 37
    assert len(r["samples"]["t_s"]) == 3  # pulses 10, 20, 30
