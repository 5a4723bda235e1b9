"""Export of a built machine as plain tables, so another code can rebuild it.

`export_machine(machine, path)` writes JSON (one document) or, for a path
ending in .csv, an element table plus `<stem>_beam.csv` with the slices and
energy macroparticles. Every element row has: index, type, s_end [m],
length [m], strength (quadrupole: k1l [1/m] at its design energy, positive
focusing in x; structure: unloaded gradient [V/m]), design_energy [eV],
dx, dy offsets [m], and chain (F/D) for quadrupoles.
"""
from __future__ import annotations

import csv
import json
import os

import numpy as np

from .constants import BPM, ELEMENT_NAMES, QUADRUPOLE, STRUCTURE
from .machine import Machine

COLUMNS = ("index", "type", "s_end", "length", "strength", "design_energy", "dx", "dy", "chain")


def element_rows(machine: Machine) -> list[dict]:
    lat, mis = machine.lattice, machine.misalignment
    rows = []
    energy = machine.cfg.injection_energy
    for e, (t, L, s, i) in enumerate(zip(lat.element_type, lat.element_length, lat.element_s,
                                         lat.element_index)):
        row = dict(index=e, type=ELEMENT_NAMES[int(t)], s_end=float(s), length=float(L), strength=0.0,
                   design_energy=energy, dx=0.0, dy=0.0, chain="")
        if t == QUADRUPOLE:
            row.update(strength=float(lat.quad_k1l[i]), design_energy=float(lat.quad_energy[i]),
                       dx=float(mis.quad_dx[i]), dy=float(mis.quad_dy[i]),
                       chain="F" if lat.quad_chain[i] == 0 else "D")
        elif t == STRUCTURE:
            energy = float(lat.struct_energy_out[i])
            row.update(strength=float(lat.struct_gradient[i]), design_energy=energy,
                       dx=float(mis.struct_dx[i]), dy=float(mis.struct_dy[i]))
        elif t == BPM:
            row.update(design_energy=float(lat.bpm_energy[i]), dx=float(mis.bpm_dx[i]), dy=float(mis.bpm_dy[i]))
        rows.append(row)
    return rows


def beam_rows(machine: Machine) -> list[dict]:
    b = machine.bunch
    w = b.macro_weight()
    return [dict(macroparticle=m, slice=int(m // b.n_energies), z=float(b.z[m // b.n_energies]),
                 slice_weight=float(b.slice_weight[m // b.n_energies]),
                 energy_offset=float(b.energy_offset[m % b.n_energies]), weight=float(w[m]))
            for m in range(b.n_macro)]


def export_machine(machine: Machine, path: str) -> list[str]:
    """Write the machine; returns the files written."""
    cfg = machine.cfg.as_dict()
    meta = dict(config=cfg, seed=machine.seed, initial_twiss=machine.lattice.initial_twiss.tolist(),
                design_gain_per_structure_eV=machine.lattice.design_gain,
                units=dict(s_end="m", length="m", strength="1/m (quadrupole k1l) or V/m (structure gradient)",
                           design_energy="eV", dx="m", dy="m", z="m (head > 0)"))
    if path.endswith(".csv"):
        stem = path[:-4]
        files = [path, stem + "_beam.csv", stem + "_meta.json"]
        _write_csv(path, element_rows(machine), COLUMNS)
        _write_csv(files[1], beam_rows(machine), ("macroparticle", "slice", "z", "slice_weight",
                                                  "energy_offset", "weight"))
        with open(files[2], "w", encoding="utf-8") as fh:
            json.dump(meta, fh, indent=1)
        return files
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(dict(meta, elements=element_rows(machine), beam=beam_rows(machine)), fh)
    return [path]


def _write_csv(path, rows, columns):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns))
        w.writeheader()
        w.writerows(rows)


def rebuild_offsets(rows: list[dict]) -> dict[str, np.ndarray]:
    """Per-type offset arrays from element rows (used to check an export round trip)."""
    out = {}
    for kind in ("quadrupole", "structure", "bpm"):
        sel = [r for r in rows if r["type"] == kind]
        out[kind + "_dx"] = np.array([float(r["dx"]) for r in sel])
        out[kind + "_dy"] = np.array([float(r["dy"]) for r in sel])
    return out
