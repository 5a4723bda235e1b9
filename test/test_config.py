"""Machine configuration loader: strict validation, provenance present."""
import math

import pytest
import yaml

from clic_vacc.engine.config import (ConfigError, MACHINE_DIR, available_machines, load_machine_config,
                                     parse_machine_document, provenance)


def _doc(name="A"):
    with open(f"{MACHINE_DIR}/{name}.yaml", encoding="utf-8") as fh:
        return yaml.safe_load(fh)


def test_shipped_machines_load_with_provenance():
    assert available_machines() == ["A", "A-bane", "B", "B-bane", "C", "C-bane"]
    for name in available_machines():
        a = load_machine_config(name)
        if name.startswith("C"):
            assert (a.bunch_population, a.bunch_length, a.rf_phase, a.cut_tail, a.cut_head) == (8e9, 0.2e-3, 12.0, 2.0, 1.0)
        else:
            assert (a.bunch_population, a.bunch_length, a.rf_phase, a.cut_tail, a.cut_head) == (6e9, 0.17e-3, 7.0, 3.0, 3.0)
        for key, entry in provenance(name).items():
            assert entry["status"] in ("seed", "derived", "chosen", "calibrated"), key
            assert entry.get("why"), f"{name}: {key} has no documented reason"
    # a calibrated parameter names the seed fact it was calibrated against
    calibrated = {k: e for k, e in provenance("A").items() if e["status"] == "calibrated"}
    assert set(calibrated) == {"iris_radius", "first_half_cell_girders", "half_cell_energy_exponent"}
    assert all("seed" in e["why"] for e in calibrated.values())
    # the variants keep the earlier parameter set
    assert load_machine_config("A-bane").iris_radius == 2.0e-3
    assert load_machine_config("A-bane").half_cell_energy_exponent == 0.5


@pytest.mark.parametrize("mutate, key", [
    (lambda p: p.update(bogus={"value": 1, "unit": "m", "status": "chosen"}), "bogus"),
    (lambda p: p["girder_length"].update(value=-0.9), "girder_length"),
    (lambda p: p["bunch_population"].update(value=float("nan")), "bunch_population"),
    (lambda p: p["gradient"].update(value=math.inf), "gradient"),
    (lambda p: p["iris_radius"].update(unit="mm"), "iris_radius"),
    (lambda p: p["rf_phase"].update(status="guessed"), "rf_phase"),
    (lambda p: p.pop("bunch_length"), "bunch_length"),
    (lambda p: p["final_energy"].update(value=5e9), "final_energy"),  # below injection
    (lambda p: p["structure_length"].update(value=0.5), "structure_length"),  # 2 x 0.5 > girder
    (lambda p: p["n_slices"].update(value=30), "n_slices"),  # even
    (lambda p: p["n_energies"].update(value=2.5), "n_energies"),
    (lambda p: p["transverse_wake"].update(value="yes"), "transverse_wake"),
])
def test_bad_documents_are_rejected_naming_the_key(mutate, key):
    doc = _doc()
    mutate(doc["parameters"])
    with pytest.raises(ConfigError) as err:
        parse_machine_document(doc)
    assert key in str(err.value)


def test_overrides_are_validated_too():
    cfg = load_machine_config("A", final_energy=20e9)
    assert cfg.final_energy == 20e9
    with pytest.raises(ConfigError, match="nonsense"):
        cfg.replace(nonsense=1.0)
    with pytest.raises(ConfigError, match="bunch_length"):
        cfg.replace(bunch_length=-1.0)


def test_a_linac_too_long_to_build_is_refused_before_memory_is_taken():
    """final_energy 1e99 eV would need about 3e91 structures: a clear error, not an exhausted memory."""
    from clic_vacc.engine.lattice import build_lattice

    with pytest.raises(ConfigError, match="final_energy: .* accelerating structures"):
        build_lattice(load_machine_config("A", final_energy=1e99))


def test_unknown_machine_name():
    with pytest.raises(ConfigError, match="Z"):
        load_machine_config("Z")


def test_dw_corrector_params_file_matches_the_correction_settings(repo_root):
    """config/dw_corrector.yaml lists every CorrectionSettings field with its
    default (correction/settings.py is the one home of names, defaults and ranges)."""
    import math

    import yaml

    from clic_vacc.correction.settings import setting_docs

    doc = yaml.safe_load((repo_root / "config" / "dw_corrector.yaml").read_text())
    params = doc["/**/dw_corrector"]["ros__parameters"]
    for d in setting_docs():
        assert d["name"] in params, f"{d['name']} missing from config/dw_corrector.yaml"
        value, default = params[d["name"]], d["default"]
        if isinstance(default, list):
            assert yaml.safe_load(value) == default, d["name"]
        elif isinstance(default, float):
            assert isinstance(value, float) and (value == default or (math.isinf(value) and math.isinf(default))), \
                f"{d['name']}: {value!r} in the file, {default!r} in CorrectionSettings"
        else:
            assert value == default, f"{d['name']}: {value!r} in the file, {default!r} in CorrectionSettings"
    node_own = {"timeout_s", "linger_s", "mode", "feedback_every", "feedback_averages", "feedback_gain",
                "feedback_line_every", "feedback_line_gain", "feedback_golden_pulses", "feedback_window_reference",
                "feedback_burst_s"}
    extra = set(params) - {d["name"] for d in setting_docs()} - node_own
    assert not extra, f"unknown parameters in config/dw_corrector.yaml: {sorted(extra)}"
