"""The error-cost table and figures (clic_vacc/studies/error_cost.py) on hand-made study records."""
import json
import math
import os

import pytest

from clic_vacc.studies import error_cost


def _record(recipe, seed, eps, mov=None, pulses=None, status="done"):
    return dict(machine="A", recipe=recipe, seed=seed, bpm_resolution=1e-7, status=status,
                overrides={"pulses": pulses} if pulses else {}, machine_overrides=mov or {},
                emittance_y=eps, transmission=1.0, pulses=100, wall_s=1.0)


def _write(path, records):
    os.makedirs(path, exist_ok=True)
    with open(os.path.join(path, "results.jsonl"), "w", encoding="utf-8") as fh:
        for r in records:
            fh.write(json.dumps(r) + "\n")


def test_classify_places_one_error_and_refuses_mixtures():
    assert error_cost.classify({}) == ("baseline", 0.0)
    assert error_cost.classify({"energy_jitter": 1e-3}) == ("energy_jitter", 1e-3)
    both = {"incoming_jitter_position": 0.3, "incoming_jitter_angle": 0.3}
    assert error_cost.classify(both) == ("incoming_jitter", 0.3)
    assert error_cost.classify({"incoming_jitter_position": 0.3}) is None  # angle left at 0: not the scanned error
    assert error_cost.classify({"energy_jitter": 1e-3, "bpm_scale_error_rms": 0.05}) is None
    assert error_cost.classify({"iris_radius": 2.6e-3}) is None


def test_crossing_interpolates_log_log_and_says_when_never_or_already():
    # medians 1e-8 at 0.1 and 1e-6 at 10: 10e-8 = 1e-7 is reached half way in log, at 1.0
    how, at = error_cost.crossing([0.0, 0.1, 10.0], [0.5e-8, 1e-8, 1e-6])
    assert how == "at" and at == pytest.approx(1.0, rel=1e-12)
    assert error_cost.crossing([0.0, 0.1], [1e-8, 2e-8]) == ("never", None)
    assert error_cost.crossing([0.0, 0.1], [20e-8, 30e-8]) == ("below", 0.0)
    assert error_cost.crossing([0.0, 0.1, 1.0], [1e-8, 2e-8, math.inf]) == ("at", 1.0)


def test_collect_groups_levels_pulses_and_baseline_and_writes_table_and_figure(tmp_path):
    root = tmp_path / "errcost"
    _write(str(root / "baseline"), [_record("DW", s, 1e-8 * s) for s in (1, 2, 3)])
    jit = [_record("DW", s, 4e-8 * s, {"energy_jitter": 1e-3}) for s in (1, 2, 3)]
    jit += [_record("DW", s, 40e-8 * s, {"energy_jitter": 1e-2}) for s in (1, 2, 3)]
    jit += [_record("DW", s, 2e-8 * s, {"energy_jitter": 1e-2}, pulses=4) for s in (1, 2, 3)]
    jit += [_record("DW", 9, None, {"energy_jitter": 1e-2}, status="failed")]
    jit += [_record("DW", 1, 1e-8, {"energy_jitter": 1e-3, "bpm_scale_error_rms": 0.1})]
    _write(str(root / "energy"), jit)
    from clic_vacc.engine.profiles import load_profile
    _write(str(root / "profile"), [_record("DW", s, 3e-8 * s, load_profile("operational")) for s in (1, 2, 3)])
    rows, notes = error_cost.collect([str(root)])
    mine = {(r["level"], r["pulses"]): r for r in rows if r["error"] == "energy_jitter"}
    assert set(mine) == {(0.0, 1), (1e-3, 1), (1e-2, 1), (1e-2, 4)}
    assert mine[(1e-2, 1)]["median"] == pytest.approx(80e-8) and mine[(1e-2, 1)]["n"] == 3
    assert mine[(0.0, 1)]["median"] == pytest.approx(2e-8)
    assert any("failed task" in n for n in notes) and any("unplaced" in n for n in notes)
    assert sum("unplaced" in n for n in notes) == 1  # the profile's records are placed
    (prof,) = [r for r in rows if r["error"] == "profile operational"]
    assert prof["median"] == pytest.approx(6e-8) and prof["n"] == 3
    text = error_cost.table(rows)
    assert "| profile operational | - | 1 | DW | 3 | 6 | " in text and "| 3 | 3/3 |" in text  # 6 / 2 against no error
    # median 8e-8 at 1e-3, 80e-8 at 1e-2: 10e-8 at 1e-3 * 10**(log(10/8)/log(10))
    expect = 1e-3 * 10 ** (math.log10(10 / 8))
    assert f"| energy_jitter | 1 | DW | {expect:.3g} |" in text
    assert "| energy_jitter | 4 | DW | not reached up to 0.01 |" in text
    assert "| energy_jitter | 0.01 | 1 | DW | 3 | 80 |" in text
    out = tmp_path / "figs"
    assert error_cost.main([str(root), "--out", str(out)]) == 0
    assert (out / "error_cost_energy_jitter.png").stat().st_size > 10000
    assert not (out / "error_cost_bpm_offset_drift.png").exists()  # only its baseline: no figure


def test_no_results_is_an_error(tmp_path, capsys):
    assert error_cost.main([str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "no results" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
