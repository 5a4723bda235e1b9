"""Design optics of the lattice: what the control room's model knows.

`design_optics` walks the element list with 2x2 maps of the design
particle (no wakes, no misalignments): beta [m] and betatron phase [rad]
at every BPM and quadrupole, both planes. `design_response` gives the
model's corrector-to-BPM responses R12-like [m/rad] for an on-axis design
particle, optionally energy-offset or with scaled quadrupole chains, using
the same kernel as the machine.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import kernels
from . import transport as tr
from .config import MachineConfig
from .constants import BPM, DRIFT, F_CHAIN, QUADRUPOLE, STRUCTURE
from .lattice import Lattice


@dataclass
class DesignOptics:
    """Design s, energy, Twiss and phase along the line (control-room knowledge)."""

    bpm_s: np.ndarray  # [m]
    bpm_energy: np.ndarray  # [eV]
    quad_s: np.ndarray
    quad_energy: np.ndarray
    quad_chain: np.ndarray
    beta_x: np.ndarray  # at BPMs [m]
    beta_y: np.ndarray
    phase_x: np.ndarray  # at BPMs [rad], from the line entrance
    phase_y: np.ndarray
    quad_beta_x: np.ndarray  # just after each quadrupole kick [m]
    quad_beta_y: np.ndarray


def chain_scale(lat: Lattice, scale_f: float = 1.0, scale_d: float = 1.0) -> np.ndarray:
    """The chain scaling of every quadrupole [1]."""
    return np.where(lat.quad_chain == F_CHAIN, scale_f, scale_d)


def chain_strengths(lat: Lattice, scale_f: float = 1.0, scale_d: float = 1.0) -> np.ndarray:
    """k1l * E_design * chain scale [eV/m] of every quadrupole (the kernel's quad_strength)."""
    return lat.quad_k1l * lat.quad_energy * chain_scale(lat, scale_f, scale_d)


def kick_scales(lat: Lattice, cfg: MachineConfig, scale_f: float = 1.0, scale_d: float = 1.0) -> np.ndarray:
    """Factor on every corrector's kick under a chain scaling: the chain scale where
    the steering follows its quadrupole (cfg.corrector_follows_quadrupole), else 1."""
    if cfg.corrector_follows_quadrupole:
        return chain_scale(lat, scale_f, scale_d)
    return np.ones(lat.n_quads)


def design_optics(lat: Lattice, cfg: MachineConfig) -> DesignOptics:
    """Twiss and phase of the design particle along the line."""
    energy = cfg.injection_energy
    mats = [np.eye(2), np.eye(2)]
    out = {k: [] for k in ("bx", "by", "px", "py", "qbx", "qby")}
    prev_phase = [0.0, 0.0]
    turns = [0.0, 0.0]

    def beta_phase(plane):
        b0, a0 = lat.initial_twiss[plane]
        beta, ph = tr.twiss_phase(b0, a0, tr.symplectic(mats[plane]))
        if ph < prev_phase[plane] - 1e-12:
            turns[plane] += 2.0 * math.pi  # the phase only grows: count the turns of atan2
        prev_phase[plane] = ph
        return beta, ph + turns[plane]

    for t, L, i in zip(lat.element_type, lat.element_length, lat.element_index):
        if t == DRIFT and L != 0.0:
            d = tr.drift(L)
            mats = [d @ mm for mm in mats]
        elif t == STRUCTURE:
            step = tr.structure(L, energy, energy + lat.design_gain)
            mats = [step @ mm for mm in mats]
            energy += lat.design_gain
        elif t == QUADRUPOLE:
            k = lat.quad_k1l[i] * lat.quad_energy[i] / energy
            mats = [tr.thin_kick(k) @ mats[0], tr.thin_kick(-k) @ mats[1]]
            out["qbx"].append(beta_phase(0)[0])
            out["qby"].append(beta_phase(1)[0])
        elif t == BPM:
            bx, px = beta_phase(0)
            by, py = beta_phase(1)
            out["bx"].append(bx)
            out["by"].append(by)
            out["px"].append(px)
            out["py"].append(py)
    return DesignOptics(lat.bpm_s.copy(), lat.bpm_energy.copy(), lat.quad_s.copy(), lat.quad_energy.copy(),
                        lat.quad_chain.copy(), *(np.array(out[k]) for k in ("bx", "by", "px", "py", "qbx", "qby")))


def design_response(lat: Lattice, cfg: MachineConfig, energy_offset: float = 0.0, scale_f: float = 1.0,
                    scale_d: float = 1.0, mode: str = "injection", gradient_end: float = 0.0):
    """Model responses (resp_x, resp_y) [m/rad], shape (n_bpms, n_quads), of a
    design particle: one slice, no wakes, the design gain per structure."""
    factor = np.ones(lat.n_structures)
    e0 = cfg.injection_energy
    if mode == "injection":
        e0 = e0 * (1.0 + energy_offset)
    elif mode == "gradient":
        factor[lat.struct_s < gradient_end] = 1.0 + energy_offset
    else:  # constant relative offset all along
        e0 = e0 * (1.0 + energy_offset)
        factor[:] = 1.0 + energy_offset
    lon = kernels.Longitudinal(chain_strengths(lat, scale_f, scale_d), kick_scales(lat, cfg, scale_f, scale_d), factor,
                               np.array([lat.design_gain / cfg.structure_length]), np.zeros(1),
                               np.zeros((1, 1)), np.zeros(1, dtype=np.int64), 1)
    # energy of the design particle at each quadrupole
    quad_elem = np.flatnonzero(lat.element_type == QUADRUPOLE)
    n_struct_before = np.searchsorted(np.flatnonzero(lat.element_type == STRUCTURE), quad_elem)
    cum = np.concatenate([[0.0], np.cumsum(factor * lat.design_gain)])
    snap = (e0 + cum[n_struct_before]).reshape(-1, 1)
    nb, nq = lat.n_bpms, lat.n_quads
    rx, ry = np.zeros((nb, nq)), np.zeros((nb, nq))
    fx, fy = np.zeros((nq, 1, 2)), np.zeros((nq, 1, 2))
    cl = lat.compiled()
    kernels.corrector_responses(cl.arrays, lon, cl.quad_action, lat.quad_energy, np.ones(1), snap, rx, ry, fx, fy,
                                np.zeros(nq))
    return rx, ry
