"""Tracking a bunch through the misaligned machine: kernel inputs per
longitudinal condition, the initial bunch, and one call of the kernel.

`Tracker` knows the lattice, the sliced bunch and the machine parameters;
it is what both the machine's pulses and the linear-model builder track
with. It holds no settings: the condition, the kicks and the
misalignments are arguments.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels
from .beam import SlicedBunch
from .config import MachineConfig
from .condition import Condition, offset_energy
from .constants import ELECTRON_REST_ENERGY
from .misalignment import Misalignment
from .lattice import Lattice, beam_loading_rf_scale, beam_loss_per_metre, rf_gain_per_metre
from .optics import chain_strengths, kick_scales
from .wakes import transverse_wake_matrix


# A resumable track keeps the bunch after every CHECKPOINT_BPMS-th BPM.
CHECKPOINT_BPMS = 48


def _copy_state(b: kernels.BeamState) -> kernels.BeamState:
    return kernels.BeamState(*(a.copy() for a in b))


@dataclass
class Resume:
    """What a full-line track leaves for the next one under the same
    longitudinal condition: its kicks [rad], BPM outputs and the bunch just
    after each checkpoint BPM (None: not reached with these kicks)."""

    lon: kernels.Longitudinal
    kicks_x: np.ndarray
    kicks_y: np.ndarray
    out: kernels.BpmOut
    states: list


class Tracker:
    def __init__(self, cfg: MachineConfig, lattice: Lattice, bunch: SlicedBunch,
                 gradient_errors: np.ndarray | None = None):
        self.cfg = cfg
        self.lattice = lattice
        self.bunch = bunch
        # relative strength error of every quadrupole [1] (static; imperfections.py), None: none
        self.gradient_errors = gradient_errors
        self.mslice = bunch.macro_slice().astype(np.int64)
        self.mweight = bunch.macro_weight()
        # wakes are linear in the bunch population: the slice-pair averages once, per particle
        self._loss_unit = beam_loss_per_metre(cfg, bunch, 1.0)
        # per unit charge fraction, so the kernel can sum weight-scaled offsets
        self._wake_unit = transverse_wake_matrix(bunch, 1.0, cfg.iris_radius, cfg.cell_gap,
                                                 cfg.cell_period) / bunch.slice_weight[None, :]

    @property
    def n_macro(self) -> int:
        return self.mweight.size

    def rf_scale(self, population: float, longitudinal_wake: bool) -> float:
        """RF amplitude [1] of the beam-loading compensation for this bunch population."""
        return beam_loading_rf_scale(self.cfg, self.bunch, self._loss_unit,
                                     population, longitudinal_wake)

    def longitudinal(self, c: Condition) -> tuple[kernels.Longitudinal, np.ndarray]:
        """Kernel inputs fixed by the condition and the initial macroparticle energies [eV]."""
        cfg, lat, b = self.cfg, self.lattice, self.bunch
        rf = rf_gain_per_metre(cfg, b)
        loss = self._loss_unit * c.population if c.longitudinal_wake else np.zeros(b.n_slices)
        factor = np.full(lat.n_structures, c.rf_scale)
        e0 = cfg.injection_energy * (1.0 + b.macro_energy_offset())
        d = c.energy_offset
        w = b.slice_weight
        # constant: (1 + delta) times every structure's mean gain, beam loading included
        e0 = offset_energy(c.energy_offset_mode, d, c.gradient_scaling_end, e0, factor, lat.struct_s,
                           (1.0 + d) * c.rf_scale - d * float(w @ loss) / float(w @ rf))
        if cfg.transverse_wake and c.transverse_wake:
            wake = self._wake_unit * c.population
        else:
            wake = np.zeros((b.n_slices, b.n_slices))
        strengths = chain_strengths(lat, c.scale_f, c.scale_d)
        if self.gradient_errors is not None:  # the optics of this machine: its responses are its own
            strengths = strengths * (1.0 + self.gradient_errors)
        lon = kernels.Longitudinal(strengths,
                                   kick_scales(lat, cfg, c.scale_f, c.scale_d), factor, rf, loss, wake,
                                   self.mslice, b.n_slices)
        return lon, e0

    def initial_beam(self, e0: np.ndarray) -> kernels.BeamState:
        """On-axis macroparticles at energies e0 with the matched design beam matrices."""
        cfg, lat = self.cfg, self.lattice
        n = e0.size
        sig = []
        for plane, emit in ((0, cfg.emittance_x), (1, cfg.emittance_y)):
            beta, alpha = lat.initial_twiss[plane]
            geo = emit / (e0 / ELECTRON_REST_ENERGY)
            s = np.empty((n, 3))
            s[:, 0] = geo * beta
            s[:, 1] = -geo * alpha
            s[:, 2] = geo * (1.0 + alpha ** 2) / beta
            sig.append(s)
        return kernels.BeamState(e0.copy(), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n),
                                 sig[0], sig[1], self.mweight.copy())

    def track(self, lon: kernels.Longitudinal, e0: np.ndarray, kicks_x, kicks_y, mis: Misalignment,
              want_profile: bool = False, want_snap: bool = False, upto_bpm: int | None = None,
              aperture: float | None = None, track_sigma: bool = True, initial=None):
        """Track one bunch; returns (BpmOut, final BeamState, quadrupole energy snapshot).

        kicks_x/y [rad at the design energy]. A partial track stops at BPM
        `upto_bpm` (views, no copies) and reports no final state beyond it.
        initial: (x [m], x' [rad], y [m], y' [rad]) offset of the whole
        bunch at injection (incoming jitter, imperfections.py); None: on axis.
        """
        lat = self.lattice
        beam = self.initial_beam(e0)
        if initial is not None:
            for arr, value in zip((beam.x, beam.xp, beam.y, beam.yp), initial):
                arr += value
        out = kernels.empty_bpm_out(lat.n_bpms)
        snap = np.zeros((lat.n_quads, e0.size)) if want_snap else np.zeros((1, 1))
        cl = lat.compiled(self.cfg.wake_kicks)
        arrays = cl.arrays if upto_bpm is None else cl.upto(int(cl.bpm_action[upto_bpm]) + 1)
        kicks = kernels.Kicks(np.asarray(kicks_x, dtype=float) * lat.quad_energy,
                              np.asarray(kicks_y, dtype=float) * lat.quad_energy)
        opt = kernels.TrackOptions(0, self.cfg.iris_radius if aperture is None else float(aperture),
                                   bool(track_sigma or want_profile), bool(want_profile), bool(want_snap))
        kernels.track(arrays, mis, lon, kicks, beam, out, opt, snap)
        return out, beam, snap

    def track_resumed(self, lon: kernels.Longitudinal, e0: np.ndarray, kicks_x, kicks_y, mis: Misalignment,
                      prev: "Resume | None" = None, upto_bpm: int | None = None
                      ) -> tuple[kernels.BpmOut, kernels.BeamState, Resume]:
        """A track (no profile, no beam matrices, the iris aperture) to the
        line end, or to BPM `upto_bpm` (a partial track: BPM outputs after it
        are not written), that starts from the last checkpoint of `prev` (a
        track under the same condition) before the first corrector whose kick
        changed: the bunch up to there is the same, to the bit, as the kernel
        does the same operations on the same numbers. -> (BpmOut, final
        BeamState (at the stop of a partial track), Resume for the next one,
        its checkpoints as far as this track reached). A correction changes a
        window of correctors at a time, so most of the line upstream of it is
        not tracked again."""
        lat = self.lattice
        cl = lat.compiled(self.cfg.wake_kicks)
        kx = np.array(kicks_x, dtype=float)
        ky = np.array(kicks_y, dtype=float)
        marks = np.arange(CHECKPOINT_BPMS - 1, lat.n_bpms - 1, CHECKPOINT_BPMS)
        stops = cl.bpm_action[marks] + 1  # the first action after each checkpoint BPM
        end = cl.arrays.action_type.size if upto_bpm is None else int(cl.bpm_action[upto_bpm]) + 1
        reached = int(np.searchsorted(stops, end, side="right"))  # checkpoints this track passes
        first = 0  # checkpoints before this one are taken from prev
        beam, start = None, 0
        if prev is not None and prev.lon is lon:
            changed = np.flatnonzero((kx != prev.kicks_x) | (ky != prev.kicks_y))
            a0 = cl.quad_action[changed[0]] if changed.size else cl.arrays.action_type.size
            # checkpoints entirely upstream of a0 (and not beyond this track's stop)
            first = min(int(np.searchsorted(stops, a0, side="right")), reached)
            while first > 0 and prev.states[first - 1] is None:
                first -= 1
            if first > 0:
                beam, start = _copy_state(prev.states[first - 1]), int(stops[first - 1])
        if beam is None:
            first = 0
            beam = self.initial_beam(e0)
        out = kernels.BpmOut(*(a.copy() for a in prev.out)) if first > 0 else kernels.empty_bpm_out(lat.n_bpms)
        states = list(prev.states[:first]) + [None] * (marks.size - first) if first > 0 else [None] * marks.size
        kicks = kernels.Kicks(kx * lat.quad_energy, ky * lat.quad_energy)
        opt = kernels.TrackOptions(start, self.cfg.iris_radius, False, False, False)
        snap = np.zeros((1, 1))
        for i in range(first, reached):
            stop = int(stops[i])
            kernels.track(cl.upto(stop), mis, lon, kicks, beam, out, opt._replace(start=start), snap)
            states[i] = _copy_state(beam)
            start = stop
        arrays = cl.arrays if upto_bpm is None else cl.upto(end)
        kernels.track(arrays, mis, lon, kicks, beam, out, opt._replace(start=start), snap)
        return out, beam, Resume(lon, kx, ky, out, states)
