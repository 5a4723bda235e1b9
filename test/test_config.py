"""Machine configuration loader: strict validation, provenance present."""
import math

import pytest
import yaml

from clic_vacc.config import (ConfigError, MACHINE_DIR, available_machines, load_machine_config,
                              parse_machine_document, provenance)


def _doc(name="A"):
    with open(f"{MACHINE_DIR}/{name}.yaml", encoding="utf-8") as fh:
        return yaml.safe_load(fh)


def test_shipped_machines_load_with_provenance():
    assert available_machines() == ["A", "B", "C"]
    a, c = load_machine_config("A"), load_machine_config("C")
    assert (a.bunch_population, a.bunch_length, a.rf_phase, a.cut_tail, a.cut_head) == (6e9, 0.17e-3, 7.0, 3.0, 3.0)
    assert (c.bunch_population, c.bunch_length, c.rf_phase, c.cut_tail, c.cut_head) == (8e9, 0.2e-3, 12.0, 2.0, 1.0)
    for key, entry in provenance("A").items():
        assert entry["status"] in ("seed", "derived", "chosen"), key
        assert entry.get("why"), f"{key} has no documented reason"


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


def test_unknown_machine_name():
    with pytest.raises(ConfigError, match="Z"):
        load_machine_config("Z")
