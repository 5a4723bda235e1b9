"""CLIC main-linac lattice: FODO half-cells of whole girders.

The line is a sequence of half-cells. A half-cell is one quadrupole slot
(drift, thin-lens quadrupole + corrector at the slot centre, drift) followed
by n girders; each girder holds `structures_per_girder` accelerating
structures with interconnect drifts around them, and a BPM sits at the
downstream end of every `bpm_every_girders`-th girder. n starts at
`first_half_cell_girders` and grows as round(n0 (E/E0)^alpha) in whole girders
(alpha = `half_cell_energy_exponent`; 1/2 would give a spacing and beta
growing like sqrt(E)). The machines A, B, C have alpha = 0: constant cells
of 9.5 m (two 4.75 m half-cells of 5 girders), constant beta and
quadrupole strengths proportional to E, so no step is ever matched there.
Quadrupoles are set for `phase_advance` per cell at their design energy;
where n grows, six quadrupoles around the step are re-matched (thin-lens,
damped least squares, scipy) so the periodic Twiss of the old sector is
carried into the new one.

The lattice compiles into flat arrays (xtrack-style) that one tracking
kernel walks: element type, length, s at exit, and an index into the
per-type tables (quadrupoles, structures, BPMs).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from scipy.optimize import least_squares

from . import transport as tr
from .beam import SlicedBunch, make_bunch
from .config import ConfigError, MachineConfig
from .constants import BPM, C_LIGHT, D_CHAIN, DRIFT, ELEMENT_NAMES, F_CHAIN, QUADRUPOLE, STRUCTURE  # noqa: F401
from .kernels import LatticeArrays
from .wakes import longitudinal_loss


@dataclass
class Lattice:
    """Compiled lattice. Lengths [m], energies [eV], strengths [1/m].

    quad_k1l is the integrated normalized strength 1/f at the quadrupole's
    design energy, positive = focusing in x (and defocusing in y).
    """

    element_type: np.ndarray  # int8
    element_length: np.ndarray
    element_s: np.ndarray  # s at element exit
    element_index: np.ndarray  # into the per-type table, -1 for drifts
    quad_s: np.ndarray
    quad_k1l: np.ndarray
    quad_chain: np.ndarray
    quad_energy: np.ndarray
    quad_half_cell: np.ndarray  # half-cell length downstream of each quadrupole [m]
    struct_s: np.ndarray
    struct_length: np.ndarray
    struct_gradient: np.ndarray  # unloaded peak gradient [V/m]
    struct_girder: np.ndarray
    struct_energy_out: np.ndarray  # design (mean) energy after the structure
    bpm_s: np.ndarray
    bpm_energy: np.ndarray
    bpm_girder: np.ndarray
    initial_twiss: np.ndarray  # (2 planes x, y) x (beta [m], alpha)
    design_gain: float  # mean energy gain per structure at nominal charge [eV]
    length: float

    @property
    def n_quads(self) -> int:
        return len(self.quad_s)

    @property
    def n_structures(self) -> int:
        return len(self.struct_s)

    @property
    def n_bpms(self) -> int:
        return len(self.bpm_s)

    def compiled(self, wake_kicks: int = 1) -> "CompiledLattice":
        """Thin-action form for the kernel (cached per `wake_kicks`): every
        structure piece centre, quadrupole and BPM is an action preceded by
        the drift from the last one; a structure is `wake_kicks` pieces."""
        cache = self.__dict__.setdefault("_compiled", {})
        if wake_kicks not in cache:
            cache[wake_kicks] = compile_actions(self, wake_kicks)
        return cache[wake_kicks]

    def cells_before(self, s: float) -> float:
        """Number of FODO cells (two quadrupoles each) with a quadrupole before s."""
        return float(np.count_nonzero(self.quad_s < s)) / 2.0


@dataclass
class CompiledLattice:
    arrays: LatticeArrays  # what the kernel walks
    quad_action: np.ndarray  # action index of every quadrupole
    bpm_action: np.ndarray  # action index of every BPM

    def upto(self, stop: int) -> LatticeArrays:
        """The first `stop` actions (views, no copies) with no final drift."""
        a = self.arrays
        return LatticeArrays(a.action_type[:stop], a.action_pre[:stop], a.action_index[:stop],
                             a.action_length[:stop], 0.0)


def compile_actions(lat: "Lattice", wake_kicks: int = 1) -> CompiledLattice:
    """Drifts merge into the `action_pre` of the next thin action; a structure
    of length L becomes `wake_kicks` pieces of L / wake_kicks, each acting at
    its centre (one energy gain and one transverse wake kick per piece)."""
    if int(wake_kicks) < 1:
        raise ValueError("wake_kicks must be >= 1")
    n = int(wake_kicks)
    types, pre, idx, length = [], [], [], []
    pending = 0.0
    for t, L, i in zip(lat.element_type, lat.element_length, lat.element_index):
        if t == DRIFT:
            pending += L
        elif t == STRUCTURE:
            piece = L / n
            for _ in range(n):
                types.append(STRUCTURE)
                pre.append(pending + 0.5 * piece)
                idx.append(i)
                length.append(piece)
                pending = 0.5 * piece
        else:
            types.append(int(t))
            pre.append(pending + L)
            idx.append(i)
            length.append(0.0)
            pending = 0.0
    types = np.array(types, dtype=np.int8)
    arrays = LatticeArrays(types, np.array(pre), np.array(idx, dtype=np.int64), np.array(length), float(pending))
    return CompiledLattice(arrays, np.flatnonzero(types == QUADRUPOLE).astype(np.int64),
                           np.flatnonzero(types == BPM).astype(np.int64))


def rf_wavenumber(cfg: MachineConfig) -> float:
    return 2.0 * math.pi * cfg.rf_frequency / C_LIGHT


def rf_gain_per_metre(cfg: MachineConfig, bunch: SlicedBunch) -> np.ndarray:
    """RF energy gain of each slice per metre of structure [eV/m], no beam loading:
    G cos(phi + k z) (z > 0 is the head, so a positive phase favours the tail)."""
    return cfg.gradient * np.cos(math.radians(cfg.rf_phase) + rf_wavenumber(cfg) * bunch.z)


def beam_loss_per_metre(cfg: MachineConfig, bunch: SlicedBunch, population: float) -> np.ndarray:
    """Energy each slice loses to the longitudinal wake per metre of structure [eV/m]."""
    return longitudinal_loss(bunch, population, cfg.iris_radius, cfg.cell_gap, cfg.cell_period)


def beam_loading_rf_scale(cfg: MachineConfig, bunch: SlicedBunch, loss_per_particle: np.ndarray,
                          population: float, longitudinal_wake: bool) -> float:
    """RF amplitude [1] that keeps the bunch's mean energy gain per structure at
    the design's (lattice.design_gain) for this bunch population [particles per
    bunch] (beam-loading compensation, when the machine has it; else 1).

    loss_per_particle: `beam_loss_per_metre` of each slice per particle [eV/m]
    (the loss is linear in the population). The design RF (amplitude 1) already
    pays the design beam's loss, so only the difference to it is compensated:
    the design condition gets amplitude 1 exactly (bit for bit the machine it
    started as, after a reset or a wake switched off and on again)."""
    if not cfg.beam_loading_compensation:
        return 1.0
    w = bunch.slice_weight
    mean_loss = float(w @ loss_per_particle)
    design_loss = mean_loss * float(cfg.bunch_population) if cfg.longitudinal_wake else 0.0
    loss = mean_loss * float(population) if longitudinal_wake else 0.0
    return 1.0 + (loss - design_loss) / float(w @ rf_gain_per_metre(cfg, bunch))


def slice_energy_gain(cfg: MachineConfig, bunch: SlicedBunch, population: float) -> np.ndarray:
    """Energy gain of each slice in one structure of the design [eV]: RF minus
    beam loading (if the machine's longitudinal wake is on)."""
    gain = rf_gain_per_metre(cfg, bunch)
    if cfg.longitudinal_wake:
        gain = gain - beam_loss_per_metre(cfg, bunch, population)
    return gain * cfg.structure_length


def _thin_fodo_k(half_cell: float, mu_deg: float) -> float:
    """1/f of a symmetric thin-lens FODO with the given half-cell length."""
    return 2.0 * math.sin(math.radians(mu_deg) / 2.0) / half_cell


def _cell_twiss(segs, k1l, j, sign):
    """Periodic Twiss just before kick j of the cell kick j .. kick j+2 (plane sign +-1)."""
    m = segs[j + 2] @ tr.thin_kick(sign * k1l[j + 1]) @ segs[j + 1] @ tr.thin_kick(sign * k1l[j])
    return tr.periodic_twiss(m)


def _match_transition(segs: list[np.ndarray], strengths0: np.ndarray, start: list[tuple],
                      target: list[tuple]) -> np.ndarray | None:
    """Match n thin quadrupoles so both planes reach the target Twiss.

    segs: the n+1 symplectic segment maps start->Q1, Q1->Q2, ..., Qn->target.
    strengths0: nominal 1/f of Q1..Qn (x-plane sign convention).
    start/target: [(beta, alpha) x, (beta, alpha) y].
    Damped least squares (scipy, Levenberg-Marquardt) on the 4 Twiss
    conditions plus a weak pull towards the nominal strengths, which picks
    the gentlest of the many solutions; then minimum-norm Gauss-Newton steps
    on the Twiss conditions alone remove the pull's bias. Returns None if the
    Twiss conditions cannot be met to 1e-9.
    """
    n = len(strengths0)
    k_nom = strengths0.astype(float)
    reg = 1e-4

    def twiss_residual(ks):
        out = []
        for plane, sgn in ((0, 1.0), (1, -1.0)):
            b, a = start[plane]
            m = segs[0]
            for i, kq in enumerate(ks):
                m = segs[i + 1] @ tr.thin_kick(sgn * kq) @ m
            b1, a1 = tr.transport_twiss(b, a, m)
            out += [(b1 - target[plane][0]) / target[plane][0], a1 - target[plane][1]]
        return np.array(out)

    def residual(ks):
        return np.concatenate([twiss_residual(ks), reg * (ks - k_nom) / np.abs(k_nom)])

    ks = least_squares(residual, k_nom, method="lm", x_scale=np.abs(k_nom), xtol=1e-15, ftol=1e-15,
                       gtol=1e-15, max_nfev=2000).x
    for _ in range(20):
        rt = twiss_residual(ks)
        if np.max(np.abs(rt)) < 1e-12:
            break
        jac = np.empty((4, n))
        for j in range(n):
            dk = 1e-7 * abs(k_nom[j])
            kp = ks.copy()
            kp[j] += dk
            jac[:, j] = (twiss_residual(kp) - rt) / dk
        ks = ks - np.linalg.lstsq(jac, rt, rcond=None)[0]
    ok = np.all(np.sign(ks) == np.sign(k_nom)) and np.all(np.abs(ks) < 2.0 * np.abs(k_nom))
    return ks if ok and np.max(np.abs(twiss_residual(ks))) < 1e-9 else None


MAX_STRUCTURES = 100_000  # a lattice beyond this would not fit in memory with its models (full A: 6850)


def build_lattice(cfg: MachineConfig, bunch: SlicedBunch | None = None) -> Lattice:
    """Build the linac for `cfg`: add half-cells until the design energy reaches final_energy."""
    if bunch is None:
        bunch = make_bunch(cfg.bunch_length, cfg.cut_tail, cfg.cut_head, cfg.n_slices,
                           cfg.n_energies, cfg.energy_spread)
    gain = slice_energy_gain(cfg, bunch, cfg.bunch_population)
    design_gain = float(np.dot(gain, bunch.slice_weight))
    if design_gain <= 0.0:
        raise ValueError("beam loading exceeds the RF gain: no acceleration")
    n_needed = (cfg.final_energy - cfg.injection_energy) / design_gain
    if n_needed > MAX_STRUCTURES:  # refused before memory is taken, not by running out of it
        raise ConfigError(f"final_energy: {cfg.final_energy:.3g} eV needs about {n_needed:.3g} accelerating "
                          f"structures at {design_gain:.3g} eV each, more than {MAX_STRUCTURES} (about 15 times "
                          f"machine A's 6850); not a linac this simulator builds")

    n_sg = cfg.structures_per_girder
    spacer = (cfg.girder_length - n_sg * cfg.structure_length) / n_sg  # drift around each structure
    Lq = cfg.quadrupole_length
    etype, elen, eidx = [], [], []
    quad_energy, quad_half, quad_chain = [], [], []
    struct_girder, struct_eout = [], []
    bpm_girder, bpm_energy = [], []
    energy = cfg.injection_energy
    n_prev = cfg.first_half_cell_girders
    girder = 0
    chain = F_CHAIN
    done = False
    while not done:
        n = max(n_prev, int(round(cfg.first_half_cell_girders
                                  * (energy / cfg.injection_energy) ** cfg.half_cell_energy_exponent)))
        n_prev = n
        # quadrupole slot
        etype += [DRIFT, QUADRUPOLE, DRIFT]
        elen += [Lq / 2, 0.0, Lq / 2]
        eidx += [-1, len(quad_energy), -1]
        quad_energy.append(energy)
        quad_half.append(Lq + n * cfg.girder_length)
        quad_chain.append(chain)
        chain = 1 - chain
        for _ in range(n):
            for _s in range(n_sg):
                etype += [DRIFT, STRUCTURE, DRIFT]
                elen += [spacer / 2, cfg.structure_length, spacer / 2]
                eidx += [-1, len(struct_girder), -1]
                energy += design_gain
                struct_girder.append(girder)
                struct_eout.append(energy)
            if girder % cfg.bpm_every_girders == cfg.bpm_every_girders - 1:
                etype.append(BPM)
                elen.append(0.0)
                eidx.append(len(bpm_girder))
                bpm_girder.append(girder)
                bpm_energy.append(energy)
            girder += 1
            if energy >= cfg.final_energy:
                done = True
                break

    etype = np.array(etype, dtype=np.int8)
    elen = np.array(elen, dtype=float)
    es = np.cumsum(elen)
    eidx = np.array(eidx, dtype=np.int64)
    quad_half = np.array(quad_half)
    quad_chain = np.array(quad_chain, dtype=np.int64)
    k_nom = np.array([_thin_fodo_k(h, cfg.phase_advance) for h in quad_half])
    sign = np.where(quad_chain == F_CHAIN, 1.0, -1.0)
    k1l = sign * k_nom
    # the quadrupole where the spacing changes sits between two lengths: use the mean
    for i in range(1, len(k1l)):
        if quad_half[i] != quad_half[i - 1]:
            k1l[i] = sign[i] * _thin_fodo_k(0.5 * (quad_half[i] + quad_half[i - 1]), cfg.phase_advance)

    segs = tr.segment_matrices(etype, elen, design_gain, cfg.injection_energy)
    if cfg.match_transitions:
        k1l = _match_all_transitions(k1l, quad_half, segs)
    # initial Twiss: periodic solution of the first cell, carried back to the entrance
    twiss0 = np.zeros((2, 2))
    for plane, sg in ((0, 1.0), (1, -1.0)):
        b, a = _cell_twiss(segs, k1l, 0, sg)
        twiss0[plane] = tr.transport_twiss(b, a, np.linalg.inv(segs[0]))

    quad_rows = np.flatnonzero(etype == QUADRUPOLE)
    struct_rows = np.flatnonzero(etype == STRUCTURE)
    bpm_rows = np.flatnonzero(etype == BPM)
    return Lattice(
        element_type=etype, element_length=elen, element_s=es, element_index=eidx,
        quad_s=es[quad_rows], quad_k1l=k1l, quad_chain=quad_chain,
        quad_energy=np.array(quad_energy), quad_half_cell=quad_half,
        struct_s=es[struct_rows] - cfg.structure_length / 2,
        struct_length=np.full(len(struct_rows), cfg.structure_length),
        struct_gradient=np.full(len(struct_rows), cfg.gradient),
        struct_girder=np.array(struct_girder, dtype=np.int64),
        struct_energy_out=np.array(struct_eout),
        bpm_s=es[bpm_rows], bpm_energy=np.array(bpm_energy),
        bpm_girder=np.array(bpm_girder, dtype=np.int64),
        initial_twiss=twiss0, design_gain=design_gain, length=float(es[-1]),
    )


def _match_all_transitions(k1l, quad_half, segs, n_match=6):
    """Re-match the `n_match` quadrupoles around every spacing step.

    The Twiss is carried along the design line (with damping scaled out);
    at a step after quadrupole i the quadrupoles i-h .. i+h-1 (h = n_match/2)
    are matched from the Twiss just after quadrupole i-h-1 to the periodic
    Twiss of the new sector's first cell just before quadrupole i+h.
    Carrying the actual Twiss corrects residual mismatch from acceleration.
    """
    k1l = k1l.copy()
    n = len(k1l)
    h = n_match // 2
    for i in range(h + 1, n - h - 2):
        if quad_half[i] == quad_half[i - 1]:
            continue
        if np.any(quad_half[i - h - 1:i] != quad_half[i - 1]) or np.any(quad_half[i:i + h + 2] != quad_half[i]):
            continue  # steps too close to match independently; keep mean strengths
        first = i - h  # first matched quadrupole
        start, target = [], []
        for sg in (1.0, -1.0):  # x, y
            m = np.eye(2)
            for j in range(first):  # kick 0 .. kick first-1, with the segments between
                m = tr.thin_kick(sg * k1l[j]) @ m
                if j < first - 1:
                    m = segs[j + 1] @ m
            start.append(tr.transport_twiss(*_cell_twiss(segs, k1l, 0, sg), m))
            target.append(_cell_twiss(segs, k1l, first + n_match, sg))
        ks = _match_transition(segs[first:first + n_match + 1], k1l[first:first + n_match], start, target)
        if ks is not None:
            k1l[first:first + n_match] = ks
    return k1l


@functools.lru_cache(maxsize=8)
def design_line(cfg: MachineConfig) -> tuple[SlicedBunch, Lattice]:
    """The sliced bunch and the design lattice of a machine configuration.

    Cached: every machine of a study shares its configuration's lattice (it
    is never modified; only its compiled form is added lazily)."""
    from threadpoolctl import threadpool_limits

    bunch = make_bunch(cfg.bunch_length, cfg.cut_tail, cfg.cut_head, cfg.n_slices, cfg.n_energies,
                       cfg.energy_spread)
    with threadpool_limits(limits=1, user_api="blas"):  # reproducible bits in every process
        return bunch, build_lattice(cfg, bunch)
