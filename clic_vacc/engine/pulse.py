"""One pulse's physics without noise: from the exact linear model where it
provably loses nothing, else tracked (linear_model.py has the bound).

`Truth` and `Pulse` are what a machine pulse returns.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..control.settings import SettingError
from . import kernels
from .beam import correlated_energy_spread
from .condition import Condition
from .imperfections import PulseBeam
from .linear_model import ConditionCache, Reach
from .misalignment import Misalignment
from .tracking import Tracker


@dataclass
class Truth:
    """Simulation truth: never used by a correction."""

    centroid_x: np.ndarray  # beam centroid at each BPM, w.r.t. the straight line [m]
    centroid_y: np.ndarray
    transmission: np.ndarray  # surviving charge fraction at each BPM
    emittance_x: float  # final normalized projected emittance [m rad]
    emittance_y: float
    profile_x: np.ndarray | None = None  # normalized emittance at each BPM [m rad]
    profile_y: np.ndarray | None = None
    energy_spread_correlated: float = float("nan")  # final rms of slice mean energies [1]

    def copy(self) -> "Truth":
        """A copy whose arrays are the caller's own."""
        return dataclasses.replace(self, **{f: v.copy() for f, v in vars(self).items() if isinstance(v, np.ndarray)})


@dataclass
class Pulse:
    pulse_id: int
    bpm_x: np.ndarray  # readings [m]: centroid - BPM offset + noise; NaN if invalid
    bpm_y: np.ndarray
    valid: np.ndarray  # bool per BPM
    condition: Condition
    truth: Truth
    tracked: bool = False  # True if fully tracked, False if from the exact linear model


def linear_truth(tracker: Tracker, c: Condition, lm, bx, by, ux, uy, bpm_dx, bpm_dy, n_read: int,
                 beam: PulseBeam | None, inc, jitter, deltas, spread: float | None = None):
    """A linear pulse's readings and Truth from the set condition's linear outputs (bx, by: BPM
    centroids minus offsets [m]; ux, uy: final (u, u') or None for a partial read): the offset
    bunch's response added (exact), the population and energy jitter's derivative terms
    (jitter_model.py) added where `deltas` is given. -> (bx, by, Truth)."""
    offset = None if beam is None else beam.offset
    if inc is not None:  # the offset bunch's motion adds (linear in the initial centroid)
        bx = bx + inc.bpm_x[:n_read] @ offset[:2]
        by = by + inc.bpm_y[:n_read] @ offset[2:]
        if ux is not None:
            ux = ux + np.tensordot(offset[:2], inc.final_x, 1)
            uy = uy + np.tensordot(offset[2:], inc.final_y, 1)
    energy, sigx, sigy = lm.final_energy, lm.final_sigx, lm.final_sigy
    if deltas and inc is not None:  # the offset bunch at this pulse's own condition (second order)
        dbx, dby, dux, duy = jitter.incoming_terms(tracker, c, beam, deltas, n_read, ux is not None)
        bx, by = bx + dbx, by + dby
        if dux is not None:
            ux, uy = ux + dux, uy + duy
    if deltas:
        bx, by, ux, uy, energy, sigx, sigy = jitter.apply(deltas, bx, by, ux, uy, energy, sigx, sigy, n_read)
        spread = None  # the pulse's own energies
    if ux is not None:
        ex, ey = final_emittance(lm.weight, energy, ux, uy, sigx, sigy)
    else:
        ex = ey = float("nan")
    if spread is None:
        spread = correlated_energy_spread(energy, lm.weight, tracker.bunch.n_energies)
    truth = Truth(bx + bpm_dx[:n_read], by + bpm_dy[:n_read], np.ones(n_read), ex, ey,
                  energy_spread_correlated=spread)
    return bx, by, truth


def noise_free_pulse(tracker: Tracker, cache: ConditionCache, mis: Misalignment, c: Condition, kx, ky,
                     upto_bpm: int | None, n_read: int, profile: bool, force_tracking: bool,
                     beam: PulseBeam | None = None, jitter=None):
    """The noise-free part of a pulse, ((BPM centroids minus BPM offsets x,
    y, transmission, Truth, tracked), final): final is False for a pulse
    tracked only because its linear model is not built yet. `beam`: this
    pulse's incoming beam where it differs from the set one (jitter,
    imperfections.py): an offset bunch stays linear, a jittered
    longitudinal condition is tracked, or, with `jitter` (a
    jitter_model.ConditionJitter refreshed for this pulse, covering its
    deltas), taken from the linear model plus the derivative terms."""
    lat, m, cfg = tracker.lattice, mis, tracker.cfg
    nb = lat.n_bpms
    offset = None if beam is None else beam.offset
    own_lon = beam is not None and beam.longitudinal_changed
    deltas = jitter.deltas(beam, c) if jitter is not None and own_lon else None
    tracked = profile or force_tracking or not cfg.linear_cache or (own_lon and deltas is None)
    truth = None
    lm = None if tracked else cache.linear(c, wait=False)
    final = tracked or lm is not None
    if lm is None:
        tracked = True  # no linear model (yet): track this pulse
    else:
        # exact while nothing is lost: take it from the model only where the bound
        # proves the bunch stays inside the iris (linear_model.py), else track
        # (checked first: a pulse that is tracked anyway skips the matrix products)
        upto = nb if upto_bpm is None else n_read - 1
        inc = None if offset is None else beam.response(c, cache)
        extra = 0.0 if inc is None else inc.bound(offset)
        if deltas is not None:
            extra += jitter.reach(deltas)
        if cache.loss_free_bound(c, kx, ky, upto) + extra < cfg.iris_radius:
            bx, by = np.empty(n_read), np.empty(n_read)
            kernels.affine(lm.base_x, lm.resp_x.T, kx, n_read, bx)
            kernels.affine(lm.base_y, lm.resp_y.T, ky, n_read, by)
            ux = uy = None
            if upto_bpm is None:
                ux, uy = np.empty_like(lm.final_base_x), np.empty_like(lm.final_base_y)
                kernels.affine_final(lm.final_base_x, lm.final_resp_x, kx, ux)
                kernels.affine_final(lm.final_base_y, lm.final_resp_y, ky, uy)
            bx, by, truth = linear_truth(tracker, c, lm, bx, by, ux, uy, m.bpm_dx, m.bpm_dy, n_read, beam, inc,
                                         jitter, deltas)
            trans = truth.transmission
        else:
            tracked = True
    if tracked:
        # beam matrices depend only on the longitudinal condition (not on offsets,
        # kicks or losses): track them only for profiles, else take the cached ones
        if own_lon:  # a jittered condition: its own kernel inputs and beam matrices (not cached)
            lon, e0 = beam.longitudinal(tracker, c)
            out, fin, _ = tracker.track(lon, e0, kx, ky, mis, want_profile=profile, upto_bpm=upto_bpm,
                                        initial=offset)
        elif profile or force_tracking or offset is not None:
            out, fin, _ = track(tracker, cache, mis, c, kx, ky, want_profile=profile,
                                upto_bpm=upto_bpm, track_sigma=profile, initial=offset)
        else:  # to the end or to upto_bpm, from the last checkpoint upstream of the first changed kick (tracking.py)
            lon, e0 = cache.longitudinal(c)
            out, fin, resume = tracker.track_resumed(lon, e0, kx, ky, mis, cache.take_resume(c), upto_bpm)
            cache.keep_resume(c, resume)
        if not own_lon and np.all(fin.weight > 0.0):  # lost nothing: a reference for later linear pulses
            # an offset bunch's reach, widened by its offset's excursion, bounds any offset's
            # (|o - o_ref| <= |o| + |o_ref|; the linear branch adds |o|'s)
            widen = 0.0 if offset is None else beam.response(c, cache).bound(offset)
            cache.remember(c, Reach.from_track(kx, ky, out.max_offset + widen, upto_bpm))
        bx, by, trans = out.x[:n_read], out.y[:n_read], out.transmission[:n_read]
        if upto_bpm is None:
            ux = np.stack([fin.x, fin.xp], 1)
            uy = np.stack([fin.y, fin.yp], 1)
            sigx, sigy = (fin.sigx, fin.sigy) if profile or own_lon else cache.final_sigma(c)
            ex, ey = final_emittance(fin.weight, fin.energy, ux, uy, sigx, sigy)
            spread = correlated_energy_spread(fin.energy, fin.weight, tracker.bunch.n_energies)
        else:
            ex = ey = spread = float("nan")
        truth = Truth(bx + m.bpm_dx[:n_read], by + m.bpm_dy[:n_read], trans, ex, ey,
                      out.emittance_x[:n_read].copy() if profile else None,
                      out.emittance_y[:n_read].copy() if profile else None, spread)
    return (bx, by, trans, truth, tracked), final


MOVING_BASES = ("exact", "bounded")  # how a moving machine keeps its linear bases (Machine's moving_base)


def _make_moving(tracker: Tracker, static: Misalignment, mode: str, atl: float, resolution: float):
    from .moving_base import MovingBase, refresh_schedule, shared_structures

    def make(lon, e0, lm):
        if mode == "exact":  # rebase before every pulse read: one track per pulse, exact to rounding
            mb = MovingBase(tracker, lon, e0, lm, static)
            mb.schedule, mb.error_bound = (1, 1), 0.0
            return mb
        sr, h_coherent, h_residual = shared_structures(tracker, lon, e0, static)
        mb = MovingBase(tracker, lon, e0, lm, static, structures=sr)
        m, k = refresh_schedule(atl, h_coherent, h_residual, resolution)
        mb.schedule = (m, k)
        from .moving_base import block_error_bound
        # the orbit error left out, at 5 sigma (moving_base: the statistical bound)
        mb.error_bound = block_error_bound(atl, h_coherent, m) + block_error_bound(atl, h_residual, k)
        return mb
    return make


def moving_pulse(tracker: Tracker, cache: ConditionCache, static: Misalignment, ground, c: Condition, kx, ky,
                 upto_bpm: int | None, n_read: int, profile: bool, force_tracking: bool, pulse_index: int,
                 mode: str, resolution: float, beam: PulseBeam | None = None, jitters=None, defer: bool = False):
    """noise_free_pulse for a machine whose offsets move (`ground`: a GroundMotion already
    advanced to this pulse): from the condition's MovingBase (moving_base.py), rebased or
    refreshed on its schedule, where the loss-free bound proves it exact; else tracked with
    the offsets of the moment. `beam`: a jittered incoming beam, taken on the linear path
    only with `jitters` (a jitter_model.JitterModels) for its longitudinal jitter (an offset
    alone is exact); else tracked at its own condition. defer: a linear pulse's result is a
    PendingLinear (its matrix products left for `resolve_pending`, batched with other pulses).
    -> (result, final, the offsets used [Misalignment])."""
    lat, cfg = tracker.lattice, tracker.cfg
    nb = lat.n_bpms
    tracked = profile or force_tracking or not cfg.linear_cache
    jitter = deltas = fresh = None
    if beam is not None and beam.longitudinal_changed and not tracked:
        if jitters is not None:
            jitter, fresh = jitters.prepare(tracker, c, beam, kx, ky, lambda: ground.offsets(static), pulse_index,
                                            resolution)
        if jitter is None:
            tracked = True
        else:
            deltas = jitter.deltas(beam, c)
    mb = None if tracked else cache.moving(c, _make_moving(tracker, static, mode, ground.params.atl_coefficient,
                                                           resolution))
    if mb is not None and fresh is not None:
        # the refresh's track of the set condition (these kicks, the offsets of now) lost nothing:
        # a loss-free reference for the linear pulses, as a tracked pulse of the set condition is
        ref_mis, ref = fresh
        tkx, tky = mb.total_kicks(kx, ky, ref_mis)
        mb.tracked_reach = (Reach(tkx, tky, ref.cum_max), mb.structure_shift(ref_mis) + mb.correction_size(),
                            mb.rebases)
    if mb is not None:
        m_refresh, k_rebase = mb.schedule
        filled = getattr(mb, "filled", None)  # (structure fill count, shift + correction size) of the last check
        if mb.due(pulse_index, k_rebase):
            mis = ground.offsets(static)
            mb.rebase(mis, pulse_index)
            filled = None
        else:
            if mb.refresh_due(pulse_index, m_refresh):
                mis = ground.offsets(static)
                mb.refresh_structures(mis, pulse_index)
                filled = None
            else:  # the structures as last filled (their motion since: inside the error bound)
                qx, qy, bx, by = ground.fast_offsets()
                g = ground.structures
                mis = Misalignment(static.quad_dx + qx, static.quad_dy + qy, static.struct_dx + g[0],
                                   static.struct_dy + g[1], static.bpm_dx + bx, static.bpm_dy + by)
        upto = nb if upto_bpm is None else n_read - 1
        tkx, tky = mb.total_kicks(kx, ky, mis)
        if filled is None or filled[0] != ground.fills:  # changes only when the structures are filled
            filled = mb.filled = (ground.fills, mb.structure_shift(mis), mb.correction_size())
        shift = filled[1]
        reach = mb.reach.bound(tkx, tky, mb.lm.resp_max, upto) + shift + filled[2]
        tracked_ref = getattr(mb, "tracked_reach", None)  # the last lossless tracked pulse since the rebase
        if tracked_ref is not None and tracked_ref[2] == mb.rebases:
            ref, ref_shift, _ = tracked_ref
            reach = min(reach, ref.bound(tkx, tky, mb.lm.resp_max, upto) + shift + ref_shift + filled[2])
        inc = None if beam is None or beam.offset is None else beam.response(c, cache)
        if inc is not None:
            reach += inc.bound(beam.offset)
        if deltas is not None:
            reach += jitter.reach(deltas)
        if reach + mb.error_bound < cfg.iris_radius:
            lm = mb.lm
            spread = getattr(mb, "spread", None)
            if spread is None:  # of the condition's energies only: once per moving base
                spread = mb.spread = correlated_energy_spread(lm.final_energy, lm.weight, tracker.bunch.n_energies)
            if defer and deltas is None:  # the products later, batched with the block's other pulses
                return PendingLinear(tracker, c, mb, tkx, tky, mis, n_read, upto_bpm is None, beam, inc, spread), True, mis
            bx, by = mb.readings(kx, ky, mis, n_read, total=(tkx, tky))
            ux = uy = None
            if upto_bpm is None:
                ux, uy = mb.final_coordinates(kx, ky, mis, total=(tkx, tky))
            bx, by, truth = linear_truth(tracker, c, lm, bx, by, ux, uy, mis.bpm_dx, mis.bpm_dy, n_read, beam, inc,
                                         jitter, deltas, spread)
            return (bx, by, truth.transmission, truth, False), True, mis
    # tracked with the offsets of the moment (no resumed track: the offsets changed)
    mis = ground.offsets(static)
    before = cache.tracked_reach(c) if mb is not None else None
    # a jittered beam is tracked at its own condition; an offset bunch of the set condition that lost
    # nothing is remembered by noise_free_pulse widened by its offset's excursion, so it is a reference
    # for the following linear pulses as a pulse of the set beam is (mb is None for a jittered condition)
    result, final = noise_free_pulse(tracker, cache, mis, c, kx, ky, upto_bpm, n_read, profile, True, beam)
    if mb is not None and upto_bpm is None and cache.tracked_reach(c) is not before:  # remembered: lost nothing
        # lost nothing: a loss-free reference for the following linear pulses, its kicks as the
        # base's total kicks and its structure shift kept (valid until the next rebase)
        tkx, tky = mb.total_kicks(kx, ky, mis)
        got = cache.tracked_reach(c)
        if got is not None:
            mb.tracked_reach = (Reach(tkx, tky, got.cum_max), mb.structure_shift(mis) + mb.correction_size(),
                                mb.rebases)
    return result, final, mis


class _BpmOffsets(NamedTuple):
    """The BPM offsets [m] of a Misalignment (what a PendingLinear reads of it)."""

    bpm_dx: np.ndarray
    bpm_dy: np.ndarray


class PendingLinear:
    """A moving machine's linear pulse whose matrix products are still to do (`resolve_pending`).

    It keeps what the pulse's own moment fixed: the moving base's arrays, reference offsets
    and structure correction as they were (a later rebase or refresh replaces them, never
    changes them in place), the total kicks and the BPM offsets of the pulse (`mis`: only its
    bpm_dx, bpm_dy are read; the quadrupole and structure offsets, 5x more on full A, are not kept
    for the block)."""

    __slots__ = ("tracker", "c", "lm", "base", "final_base", "reference", "struct_corr", "kicks", "mis", "n_read",
                 "final", "beam", "inc", "spread")

    def __init__(self, tracker, c, mb, tkx, tky, mis, n_read: int, final: bool, beam, inc, spread):
        self.tracker, self.c, self.lm = tracker, c, mb.lm
        self.base = (mb.base_x, mb.base_y)
        self.final_base = (mb.final_base_x, mb.final_base_y)
        self.reference, self.struct_corr = mb.reference, mb._struct_corr
        self.kicks, self.n_read, self.final = (tkx, tky), int(n_read), bool(final)
        self.mis = _BpmOffsets(mis.bpm_dx, mis.bpm_dy)
        self.beam, self.inc, self.spread = beam, inc, spread

    def group(self):
        """Pulses with the same key share their response matrices and shapes: one batched product."""
        return id(self.lm), self.n_read, self.final


def resolve_pending(items) -> list:
    """The results (as noise_free_pulse's: bx, by, transmission, Truth, tracked) of PendingLinear
    pulses, in their order: the affine products batched per group (kernels.affine_many: each
    pulse with the bits of its own product), then each pulse finished as moving_pulse would."""
    from .moving_base import MovingBase, resolve_corrections

    resolve_corrections([it.struct_corr for it in items])  # the block's refreshes, batched
    groups: dict = {}
    for j, it in enumerate(items):
        groups.setdefault(it.group(), []).append(j)
    products = [None] * len(items)
    for members in groups.values():
        first = items[members[0]]
        lm, n, b = first.lm, first.n_read, len(members)
        out = []
        for p, resp in ((0, lm.resp_x), (1, lm.resp_y)):
            base = np.stack([items[j].base[p][:n] for j in members])
            kicks = np.stack([items[j].kicks[p] for j in members])
            o = np.empty((b, n))
            kernels.affine_many(base, resp.T, kicks, n, o)
            out.append(o)
        fin = [None, None]
        if first.final:
            for p, resp in ((0, lm.final_resp_x), (1, lm.final_resp_y)):
                base = np.stack([items[j].final_base[p] for j in members])
                kicks = np.stack([items[j].kicks[p] for j in members])
                f = np.empty_like(base)
                kernels.affine_final_many(base, resp, kicks, f)
                fin[p] = f
        for r, j in enumerate(members):
            products[j] = (out[0][r], out[1][r], None if fin[0] is None else fin[0][r],
                           None if fin[1] is None else fin[1][r])
    results = []
    for it, (bx, by, ux, uy) in zip(items, products):
        bx, by = MovingBase.finish_readings(bx, by, it.mis, it.reference, it.struct_corr)
        if ux is not None:
            ux, uy = MovingBase.finish_final(ux, uy, it.struct_corr)
        bx, by, truth = linear_truth(it.tracker, it.c, it.lm, bx, by, ux, uy, it.mis.bpm_dx, it.mis.bpm_dy, it.n_read,
                                     it.beam, it.inc, None, None, it.spread)
        results.append((bx, by, truth.transmission, truth, False))
    return results


class NoiseFreePulses:
    """The noise-free pulses of one machine, whose element offsets are static
    (`ground` None) or move (`ground`: a ground_motion.GroundMotion, advanced
    one pulse of machine time per pulse).

    Static offsets: a repeat of the last pulse's result when its repeat key
    is unchanged (ConditionCache.repeat), else noise_free_pulse (kept for the
    next repeat). Moving offsets: never a repeat; moving_pulse, its linear
    bases following the offsets as `moving_base` (MOVING_BASES) says.
    An offset bunch (incoming position/angle jitter) is linear (exact) on
    both, where the loss-free bound allows, and a tracked one that lost
    nothing is a reference for the following linear pulses.

    longitudinal_jitter (jitter_model.LONGITUDINAL_JITTER_MODES): 'tracked'
    (default) tracks every pulse with population or energy jitter at its own
    condition (at the offsets of now on a moving machine); 'derivative'
    takes such pulses from the linear model plus jitter_model's derivative
    terms (`jitters`: its JitterModels), where the loss-free bound allows.
    """

    def __init__(self, tracker: Tracker, cache: ConditionCache, static: Misalignment, ground=None,
                 moving_base: str = "bounded", longitudinal_jitter: str = "tracked"):
        from .jitter_model import LONGITUDINAL_JITTER_MODES, JitterModels

        if moving_base not in MOVING_BASES:
            raise SettingError(f"moving_base must be one of {MOVING_BASES}, got {moving_base!r}")
        if longitudinal_jitter not in LONGITUDINAL_JITTER_MODES:
            raise SettingError(f"longitudinal_jitter must be one of {LONGITUDINAL_JITTER_MODES}, "
                               f"got {longitudinal_jitter!r}")
        self.tracker, self.cache, self.static, self.ground, self.moving_base = tracker, cache, static, ground, moving_base
        self.longitudinal_jitter = longitudinal_jitter
        cfg = tracker.cfg
        self.jitters = None
        if longitudinal_jitter == "derivative":
            self.jitters = JitterModels(cfg.bunch_population_jitter, cfg.energy_jitter)

    def offsets(self) -> Misalignment:
        """The offsets of the elements now: static + ground motion (the static ones if nothing moves)."""
        return self.static if self.ground is None else self.ground.offsets(self.static)

    def next(self, c: Condition, kx, ky, upto_bpm: int | None, n_read: int, profile: bool, force_tracking: bool,
             beam: PulseBeam | None, key, pulse_index: int, resolution: float, defer: bool = False):
        """The next pulse, pulse_index (1, 2, ...), at condition c with applied kicks kx, ky [rad] and
        incoming beam `beam` (None: as set): (BPM centroids minus BPM offsets x, y, transmission,
        Truth, tracked). key: the repeat key (None: no repeat); resolution: the BPM resolution [m]
        (a moving base's refresh schedule). defer: a moving machine's linear pulse may come back as a
        PendingLinear (`resolve_pending` makes its result, batched with others)."""
        if self.ground is not None:
            self.ground.advance_pulses(1)
            return moving_pulse(self.tracker, self.cache, self.static, self.ground, c, kx, ky, upto_bpm, n_read,
                                profile, force_tracking, pulse_index, self.moving_base, resolution, beam,
                                self.jitters, defer)[0]
        if (rep := self.cache.repeat(c, key)) is not None:
            bx, by, trans, truth, tracked = rep
            return bx, by, trans, truth.copy(), tracked
        jitter = None
        if self.jitters is not None and beam is not None and beam.longitudinal_changed and not (
                profile or force_tracking):
            jitter, fresh = self.jitters.prepare(self.tracker, c, beam, kx, ky, lambda: self.static, pulse_index,
                                                 resolution)
            if fresh is not None:  # the refresh's own track of c is a loss-free reference for its linear pulses
                self.cache.remember(c, fresh[1])
        result, final = noise_free_pulse(self.tracker, self.cache, self.static, c, kx, ky,
                                         upto_bpm, n_read, profile, force_tracking, beam, jitter)
        self.cache.keep_pulse(key, result, final)
        return result


def track(tracker: Tracker, cache: ConditionCache, mis: Misalignment, c: Condition, kx, ky, **kw):
    """Track the bunch under condition c with kicks kx, ky [rad] (Tracker.track's keywords)."""
    lon, e0 = cache.longitudinal(c)
    return tracker.track(lon, e0, kx, ky, mis, **kw)


def final_truth_emittance(tracker: Tracker, cache: ConditionCache, mis: Misalignment, c: Condition, kx, ky,
                          resume=None, moving: bool = False) -> tuple[float, float, object]:
    """(gamma eps_x, gamma eps_y [m rad], resume) at the line end under condition
    c with kicks kx, ky [rad], noise-free: the same bits as a full track's final
    bunch, from a track that starts at the last checkpoint of `resume` (this
    function's previous return, a tracking.Resume) upstream of the first
    changed kick; the beam matrices are the condition's
    (ConditionCache.final_sigma: they depend on nothing else). Leaves the
    pulses' own checkpoints alone. moving (ground motion): a full track."""
    if moving:
        _, fin, _ = track(tracker, cache, mis, c, kx, ky, want_profile=True)
        sigx, sigy, resume = fin.sigx, fin.sigy, None
    else:
        lon, e0 = cache.longitudinal(c)
        _, fin, resume = tracker.track_resumed(lon, e0, kx, ky, mis, resume)
        sigx, sigy = cache.final_sigma(c)
    ex = kernels.projected_emittance(fin.weight, fin.energy, fin.x, fin.xp, sigx)
    ey = kernels.projected_emittance(fin.weight, fin.energy, fin.y, fin.yp, sigy)
    return ex, ey, resume


def final_emittance(weight, energy, ux, uy, sigx, sigy) -> tuple[float, float]:
    """Normalized projected emittances (x, y) [m rad] of macroparticles (u, u') and beam matrices."""
    ex = kernels.projected_emittance(weight, energy, ux[:, 0].copy(), ux[:, 1].copy(), sigx)
    ey = kernels.projected_emittance(weight, energy, uy[:, 0].copy(), uy[:, 1].copy(), sigy)
    return ex, ey


def bpm_readings(bx, by, valid, n_bpms: int, resolution: float, rng: np.random.Generator):
    """BPM readings (x, y) [m] of all n_bpms BPMs and their validity from the
    noise-free centroids of the first len(bx) BPMs: Gaussian noise of rms
    `resolution` [m] (x drawn first), NaN where invalid or not read."""
    n_read = len(bx)
    rx = np.full(n_bpms, np.nan)
    ry = np.full(n_bpms, np.nan)
    if resolution > 0:
        bx = bx + rng.normal(0.0, resolution, n_read)
        by = by + rng.normal(0.0, resolution, n_read)
    rx[:n_read] = np.where(valid, bx, np.nan)
    ry[:n_read] = np.where(valid, by, np.nan)
    valid_all = np.zeros(n_bpms, dtype=bool)
    valid_all[:n_read] = valid
    return rx, ry, valid_all


def read_range(upto_bpm: int | None, n_bpms: int) -> tuple[int | None, int]:
    """(upto_bpm, number of BPMs read): upto_bpm None for the whole line
    (also when it names the last BPM); SettingError beyond the line."""
    if upto_bpm is not None:
        upto_bpm = int(upto_bpm)
        if not 0 <= upto_bpm < n_bpms:
            raise SettingError(f"upto_bpm must be in 0..{n_bpms - 1}")
        if upto_bpm == n_bpms - 1:
            upto_bpm = None
    return upto_bpm, n_bpms if upto_bpm is None else upto_bpm + 1
