"""Machine configuration: one YAML file per machine, every parameter with its
unit and provenance (seed / derived / chosen).

The file format is::

    machine: A
    description: free text
    parameters:
      injection_energy: {value: 9.0e9, unit: eV, status: chosen, why: "..."}
      ...

`load_machine_config` validates strictly: an unknown key, a missing key, a
wrong unit, NaN/inf, a negative length or an inconsistent combination raises
`ConfigError` naming the key, so a typo can never silently fall back to a
default.
"""
from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from typing import Any, Mapping

import yaml

MACHINE_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "machines")
STATUSES = ("seed", "derived", "chosen")


class ConfigError(ValueError):
    """A machine configuration is invalid; the message names the key."""


# name -> (unit, kind, type). kinds: positive, nonneg, any, fraction, int>=1, bool, str
_SCHEMA: dict[str, tuple[str, str, type]] = {
    # energy and RF
    "injection_energy": ("eV", "positive", float),
    "final_energy": ("eV", "positive", float),
    "rf_frequency": ("Hz", "positive", float),
    "rf_phase": ("deg", "any", float),
    "gradient": ("V/m", "positive", float),
    # structure geometry (Bane fit inputs)
    "iris_radius": ("m", "positive", float),
    "cell_gap": ("m", "positive", float),
    "cell_period": ("m", "positive", float),
    "structure_length": ("m", "positive", float),
    "structures_per_girder": ("1", "int>=1", int),
    "girder_length": ("m", "positive", float),
    # lattice
    "quadrupole_length": ("m", "positive", float),
    "phase_advance": ("deg", "positive", float),
    "first_half_cell_girders": ("1", "int>=1", int),
    "bpm_every_girders": ("1", "int>=1", int),
    "match_transitions": ("1", "bool", bool),
    # bunch
    "bunch_population": ("particles", "positive", float),
    "bunch_length": ("m", "positive", float),
    "cut_tail": ("sigma_z", "positive", float),
    "cut_head": ("sigma_z", "positive", float),
    "n_slices": ("1", "int>=1", int),
    "n_energies": ("1", "int>=1", int),
    "energy_spread": ("1", "nonneg", float),
    "emittance_x": ("m rad", "positive", float),
    "emittance_y": ("m rad", "positive", float),
    # imperfections and instrumentation
    "quadrupole_offset_rms": ("m", "nonneg", float),
    "structure_offset_rms": ("m", "nonneg", float),
    "bpm_offset_rms": ("m", "nonneg", float),
    "bpm_resolution": ("m", "nonneg", float),
    "corrector_limit": ("rad", "positive", float),
    # model switches
    "transverse_wake": ("1", "bool", bool),
    "longitudinal_wake": ("1", "bool", bool),
    "linear_cache": ("1", "bool", bool),
    "linear_guard": ("m", "positive", float),
}


@dataclass(frozen=True)
class MachineConfig:
    """Validated machine parameters, SI units (energies in eV, angles in deg
    where the name says phase/advance). See machines/*.yaml for provenance."""

    name: str
    injection_energy: float
    final_energy: float
    rf_frequency: float
    rf_phase: float
    gradient: float
    iris_radius: float
    cell_gap: float
    cell_period: float
    structure_length: float
    structures_per_girder: int
    girder_length: float
    quadrupole_length: float
    phase_advance: float
    first_half_cell_girders: int
    bpm_every_girders: int
    match_transitions: bool
    bunch_population: float
    bunch_length: float
    cut_tail: float
    cut_head: float
    n_slices: int
    n_energies: int
    energy_spread: float
    emittance_x: float
    emittance_y: float
    quadrupole_offset_rms: float
    structure_offset_rms: float
    bpm_offset_rms: float
    bpm_resolution: float
    corrector_limit: float
    transverse_wake: bool
    longitudinal_wake: bool
    linear_cache: bool
    linear_guard: float

    def replace(self, **changes: Any) -> "MachineConfig":
        """A copy with some parameters changed, validated like a file."""
        values = dataclasses.asdict(self)
        name = values.pop("name")
        unknown = set(changes) - set(values) - {"name"}
        if unknown:
            raise ConfigError(f"unknown parameter(s): {', '.join(sorted(unknown))}")
        name = changes.pop("name", name)
        values.update(changes)
        return _build(name, values)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _check_value(key: str, raw: Any) -> Any:
    unit, kind, typ = _SCHEMA[key]
    if typ is bool:
        if not isinstance(raw, bool):
            raise ConfigError(f"{key}: expected true/false, got {raw!r}")
        return raw
    if isinstance(raw, bool) or not isinstance(raw, (int, float)):
        raise ConfigError(f"{key}: expected a number in {unit}, got {raw!r}")
    if not math.isfinite(float(raw)):
        raise ConfigError(f"{key}: value must be finite, got {raw!r}")
    if typ is int:
        if float(raw) != int(raw):
            raise ConfigError(f"{key}: expected an integer, got {raw!r}")
        value = int(raw)
        if value < 1:
            raise ConfigError(f"{key}: must be >= 1, got {value}")
        return value
    value = float(raw)
    if kind == "positive" and not value > 0:
        raise ConfigError(f"{key}: must be > 0 {unit}, got {value}")
    if kind == "nonneg" and value < 0:
        raise ConfigError(f"{key}: must be >= 0 {unit}, got {value}")
    return value


def _build(name: str, values: Mapping[str, Any]) -> MachineConfig:
    missing = set(_SCHEMA) - set(values)
    if missing:
        raise ConfigError(f"missing parameter(s): {', '.join(sorted(missing))}")
    unknown = set(values) - set(_SCHEMA)
    if unknown:
        raise ConfigError(f"unknown parameter(s): {', '.join(sorted(unknown))}")
    checked = {k: _check_value(k, values[k]) for k in _SCHEMA}
    cfg = MachineConfig(name=str(name), **checked)
    _check_consistency(cfg)
    return cfg


def _check_consistency(c: MachineConfig) -> None:
    if c.final_energy <= c.injection_energy:
        raise ConfigError("final_energy: must exceed injection_energy")
    if c.structures_per_girder * c.structure_length >= c.girder_length:
        raise ConfigError(
            "structure_length: structures_per_girder * structure_length must be "
            "shorter than girder_length (room for interconnects)")
    if not c.phase_advance < 180.0:
        raise ConfigError("phase_advance: a FODO cell is stable only below 180 deg")
    if c.cell_gap >= c.cell_period:
        raise ConfigError("cell_gap: must be shorter than cell_period")
    if c.iris_radius >= c.cell_period:
        raise ConfigError("iris_radius: implausible, larger than cell_period")
    if not -90.0 < c.rf_phase < 90.0:
        raise ConfigError("rf_phase: must be within (-90, 90) deg to accelerate")
    if c.n_slices % 2 == 0:
        raise ConfigError("n_slices: use an odd number so one slice sits on the bunch centre")
    if c.linear_guard >= c.iris_radius:
        raise ConfigError("linear_guard: must be smaller than iris_radius")


def load_machine_config(name_or_path: str, **overrides: Any) -> MachineConfig:
    """Load machine 'A', 'B', 'C' (shipped files) or a YAML file path.

    ``overrides`` replace parameters after loading (validated the same way).
    """
    path = name_or_path
    if not os.path.exists(path):
        path = os.path.join(MACHINE_DIR, f"{name_or_path}.yaml")
    if not os.path.exists(path):
        raise ConfigError(f"no machine config named {name_or_path!r} "
                          f"(neither a file nor one of {available_machines()})")
    with open(path, "r", encoding="utf-8") as fh:
        doc = yaml.safe_load(fh)
    return parse_machine_document(doc, source=path, **overrides)


def parse_machine_document(doc: Any, source: str = "<document>", **overrides: Any) -> MachineConfig:
    if not isinstance(doc, dict):
        raise ConfigError(f"{source}: top level must be a mapping")
    top_unknown = set(doc) - {"machine", "description", "parameters"}
    if top_unknown:
        raise ConfigError(f"{source}: unknown top-level key(s): {', '.join(sorted(top_unknown))}")
    params = doc.get("parameters")
    if not isinstance(params, dict):
        raise ConfigError(f"{source}: 'parameters' must be a mapping")
    values: dict[str, Any] = {}
    for key, entry in params.items():
        if key not in _SCHEMA:
            raise ConfigError(f"unknown parameter(s): {key}")
        if not isinstance(entry, dict) or "value" not in entry:
            raise ConfigError(f"{key}: expected {{value, unit, status}}")
        extra = set(entry) - {"value", "unit", "status", "why"}
        if extra:
            raise ConfigError(f"{key}: unknown field(s) {', '.join(sorted(extra))}")
        unit = _SCHEMA[key][0]
        if entry.get("unit") != unit:
            raise ConfigError(f"{key}: unit must be {unit!r}, got {entry.get('unit')!r}")
        if entry.get("status") not in STATUSES:
            raise ConfigError(f"{key}: status must be one of {STATUSES}")
        values[key] = entry["value"]
    values.update(overrides)
    return _build(doc.get("machine", os.path.basename(source)), values)


def available_machines() -> list[str]:
    if not os.path.isdir(MACHINE_DIR):
        return []
    return sorted(f[:-5] for f in os.listdir(MACHINE_DIR) if f.endswith(".yaml"))


def provenance(name_or_path: str) -> dict[str, dict]:
    """The raw {key: {value, unit, status, why}} entries, for docs and logs."""
    path = name_or_path if os.path.exists(name_or_path) else os.path.join(MACHINE_DIR, f"{name_or_path}.yaml")
    with open(path, "r", encoding="utf-8") as fh:
        return yaml.safe_load(fh)["parameters"]


def schema_units() -> dict[str, str]:
    return {k: v[0] for k, v in _SCHEMA.items()}


__all__ = ["ConfigError", "MachineConfig", "load_machine_config", "parse_machine_document",
           "available_machines", "provenance", "schema_units"]
