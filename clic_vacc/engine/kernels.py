"""The tracking kernel: one compiled loop over the flat lattice arrays.

The kernel's inputs are grouped into named tuples, so that two arrays of the
same shape cannot be swapped silently (a wrong group is a type error at
compile time, a wrong field name an attribute error):

    LatticeArrays  the compiled line: thin actions and the drifts between them
    Errors         misalignments of quadrupoles, structures and BPMs [m]
    Longitudinal   everything fixed by the longitudinal condition: chain-scaled
                   quadrupole strengths, RF gain, beam loading, wake matrix
    Kicks          corrector kicks times the design energy [eV]
    BeamState      the macroparticles (updated in place)
    BpmOut         what the BPMs record (written in place)
    TrackOptions   where to start and what to compute

State per macroparticle m: energy [eV], x, xp, y, yp [m, rad], beam
matrices sigx, sigy [(n_macro, 3): s11 m^2, s12 m rad, s22 rad^2], weight
(charge fraction; set to 0 when the macroparticle is lost).

Element maps (thin-lens quadrupole, split-step structure piece):
  drift L:      u += L u', beam matrix drifted;
  quadrupole:   y' += (k1l E_design / E)(y - y_quad) in y (focusing sign in x),
                plus the corrector kick theta E_design / E (times the chain
                scale where the steering follows the quadrupole);
  structure:    (the drift to its centre comes before) energy gain of the
                slice, (f rf_gain - beam_loss) * length; y' *= E_old / E_new
                (adiabatic damping); transverse wake kick
                length * sum_{j <= i} wake[i, j] (y_j - y_struct) / E_new from
                the slices ahead and the slice's own charge ahead of it. A
                macroparticle whose centroid leaves the iris aperture is lost
                (weight 0, removed from the wake sum). A structure may be
                compiled as several pieces (several wake kicks), each with its
                share of the length;
  BPM:          records the charge-weighted centroid of the surviving charge,
                the transmitted fraction, and optionally the projected
                normalized emittance.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit
# numba imports this module at the first kernel call, and its import registers two
# typeof handlers; another thread typing arguments at that moment (the linear-model
# builder beside the pulse loop) then iterates the registry as it changes
# ("dictionary changed size during iteration"). Imported here, in the importing thread.
import numba.experimental.function_type  # noqa: E402,F401

from .constants import BPM, DRIFT, ELECTRON_REST_ENERGY, QUADRUPOLE, STRUCTURE


class LatticeArrays(NamedTuple):
    """The line as thin actions (structure piece centre, quadrupole, BPM)."""

    action_type: np.ndarray  # int8 element code (constants.STRUCTURE, QUADRUPOLE, BPM)
    action_pre: np.ndarray  # drift before the action [m]
    action_index: np.ndarray  # int64 index into the per-type table
    action_length: np.ndarray  # structure pieces: the length they stand for [m]; 0 otherwise
    final_drift: float  # from the last action to the line end [m]


class Errors(NamedTuple):
    """Transverse offsets [m] of every quadrupole, structure and BPM."""

    quad_dx: np.ndarray
    quad_dy: np.ndarray
    struct_dx: np.ndarray
    struct_dy: np.ndarray
    bpm_dx: np.ndarray
    bpm_dy: np.ndarray


class Longitudinal(NamedTuple):
    """Kernel inputs fixed by the longitudinal condition.

    quad_strength[q] = k1l * E_design * chain scale [eV/m];
    kick_scale[q]: factor on corrector q's kick (its chain scale where the
    steering follows the quadrupole, e.g. a quadrupole mover; else 1);
    struct_factor[k]: RF amplitude factor of structure k (gradient scaling);
    rf_gain[i], beam_loss[i]: energy gain of slice i per metre of structure
    from RF and its loss to the longitudinal wake [eV/m]; a piece of length
    L gains (struct_factor * rf_gain - beam_loss) * L;
    wake[i, j] = e q_j W_T(i <- j) / (nominal charge fraction of slice j)
    [V/m^2], lower triangular (j <= i; the diagonal is the slice's own
    charge ahead of itself), so the kick sums surviving weight-scaled offsets.
    """

    quad_strength: np.ndarray
    kick_scale: np.ndarray
    struct_factor: np.ndarray
    rf_gain: np.ndarray
    beam_loss: np.ndarray
    wake: np.ndarray
    mslice: np.ndarray  # int64 slice of every macroparticle
    n_slices: int


class Kicks(NamedTuple):
    """Corrector kick times the quadrupole's design energy [eV] (theta E_design)."""

    x: np.ndarray
    y: np.ndarray


class BeamState(NamedTuple):
    energy: np.ndarray  # [eV]
    x: np.ndarray  # [m]
    xp: np.ndarray  # [rad]
    y: np.ndarray
    yp: np.ndarray
    sigx: np.ndarray  # (n_macro, 3) beam matrices
    sigy: np.ndarray
    weight: np.ndarray  # charge fraction, 0 = lost


class BpmOut(NamedTuple):
    x: np.ndarray  # centroid - BPM offset [m], NaN if nothing survives
    y: np.ndarray
    transmission: np.ndarray  # surviving charge fraction
    emittance_x: np.ndarray  # normalized projected emittance [m rad] (if requested)
    emittance_y: np.ndarray
    # largest |offset| of any surviving macroparticle from a structure's axis, either
    # plane [m], over the structures before BPM j (since BPM j-1); entry n_bpms: after
    # the last BPM. It bounds how close the bunch came to the iris (linear_model.py).
    max_offset: np.ndarray


class TrackOptions(NamedTuple):
    start: int  # first action to track
    aperture: float  # iris radius for loss [m]; 1e300 = no aperture
    track_sigma: bool  # transport the beam matrices
    want_emittance: bool  # emittance at every BPM (needs track_sigma)
    want_snap: bool  # record every macroparticle's energy at every quadrupole


def empty_bpm_out(n_bpms: int) -> BpmOut:
    return BpmOut(*(np.zeros(n_bpms) for _ in range(5)), np.zeros(n_bpms + 1))


@njit(cache=True, nogil=True)
def projected_emittance(weight, energy, u, up, sig):
    """Normalized projected emittance [m rad] of the weighted set (centroids + beam matrices).

    Uses p = gamma u' so the value is invariant under acceleration and
    includes the chromatic spread of the macroparticles.
    """
    wsum = 0.0
    mu = 0.0
    mp = 0.0
    for m in range(weight.size):
        w = weight[m]
        if w > 0.0:
            g = energy[m] / ELECTRON_REST_ENERGY
            wsum += w
            mu += w * u[m]
            mp += w * g * up[m]
    if wsum <= 0.0:
        return np.nan
    mu /= wsum
    mp /= wsum
    suu = 0.0
    spp = 0.0
    sup = 0.0
    for m in range(weight.size):
        w = weight[m]
        if w > 0.0:
            g = energy[m] / ELECTRON_REST_ENERGY
            du = u[m] - mu
            dp = g * up[m] - mp
            suu += w * (du * du + sig[m, 0])
            spp += w * (dp * dp + g * g * sig[m, 2])
            sup += w * (du * dp + g * sig[m, 1])
    suu /= wsum
    spp /= wsum
    sup /= wsum
    det = suu * spp - sup * sup
    if not det >= 0.0:
        return np.nan  # overflowed coordinates: no meaningful emittance
    return math.sqrt(det)


@njit(cache=True, nogil=True)
def track(lat, err, lon, kicks, b, out, opt, quad_energy_snap):
    """Track the BeamState `b` in place from action opt.start to the line end.

    BPM outputs are written only for BPMs at or after the start.
    quad_energy_snap[q, m] receives the energy of macroparticle m at
    quadrupole q when opt.want_snap. Returns the number of macroparticles lost.
    """
    # Each action is one pass over the bunch; the drift before it is written
    # once, in that pass. (A helper function taking the arrays was 5x slower:
    # numba reference-counts array arguments on every call.)
    atype, apre, aidx, alen = lat.action_type, lat.action_pre, lat.action_index, lat.action_length
    energy, x, xp, y, yp, sigx, sigy, weight = b
    quad_strength, kick_scale, struct_factor, rf_gain, beam_loss, wake, mslice, n_slices = lon
    aperture, ts = opt.aperture, opt.track_sigma
    n_macro = energy.size
    sy = np.zeros(n_slices)
    sx = np.zeros(n_slices)
    ky = np.zeros(n_slices)
    kx = np.zeros(n_slices)
    lost = 0
    seg_max = 0.0
    n_actions = atype.size
    for e in range(opt.start, n_actions + 1):
        if e < n_actions:
            t = atype[e]
            L = apre[e]
            k = aidx[e]  # index of the structure, quadrupole or BPM
        else:  # after the last action: the drift to the line end
            t = DRIFT
            L = lat.final_drift
            k = 0
            if L == 0.0:
                break
        if t == STRUCTURE:
            for i in range(n_slices):
                sx[i] = 0.0
                sy[i] = 0.0
        wsum = 0.0
        mx = 0.0
        my = 0.0
        # one pass over the bunch: the drift to the action, then the action's first step
        for m in range(n_macro):
            x[m] += L * xp[m]
            y[m] += L * yp[m]
            if ts:
                sigx[m, 0] += L * (2.0 * sigx[m, 1] + L * sigx[m, 2])
                sigx[m, 1] += L * sigx[m, 2]
                sigy[m, 0] += L * (2.0 * sigy[m, 1] + L * sigy[m, 2])
                sigy[m, 1] += L * sigy[m, 2]
            if t == STRUCTURE:
                # offsets w.r.t. the structure feed the wake; outside the iris the charge is lost
                if weight[m] > 0.0:
                    ox = x[m] - err.struct_dx[k]
                    oy = y[m] - err.struct_dy[k]
                    if abs(ox) > aperture or abs(oy) > aperture:
                        weight[m] = 0.0
                        lost += 1
                    else:
                        seg_max = max(seg_max, abs(ox), abs(oy))
                        i = mslice[m]
                        sx[i] += weight[m] * ox
                        sy[i] += weight[m] * oy
            elif t == QUADRUPOLE:
                inv_e = 1.0 / energy[m]
                kk = quad_strength[k] * inv_e
                xp[m] += -kk * (x[m] - err.quad_dx[k]) + kicks.x[k] * kick_scale[k] * inv_e
                yp[m] += kk * (y[m] - err.quad_dy[k]) + kicks.y[k] * kick_scale[k] * inv_e
                if ts:
                    # thin lens: x focused by +kk, y by -kk
                    sigx[m, 2] += -2.0 * kk * sigx[m, 1] + kk * kk * sigx[m, 0]
                    sigx[m, 1] += -kk * sigx[m, 0]
                    sigy[m, 2] += 2.0 * kk * sigy[m, 1] + kk * kk * sigy[m, 0]
                    sigy[m, 1] += kk * sigy[m, 0]
                if opt.want_snap:
                    quad_energy_snap[k, m] = energy[m]
            elif t == BPM:
                w = weight[m]
                if w > 0.0:  # a lost macroparticle's coordinates may have run off to inf
                    wsum += w
                    mx += w * x[m]
                    my += w * y[m]
        if t == STRUCTURE:
            length = alen[e]
            for i in range(n_slices):
                vx = 0.0
                vy = 0.0
                for j in range(i + 1):
                    c = wake[i, j]
                    vx += c * sx[j]
                    vy += c * sy[j]
                kx[i] = length * vx
                ky[i] = length * vy
            f = struct_factor[k]
            for m in range(n_macro):
                i = mslice[m]
                e_old = energy[m]
                e_new = e_old + (f * rf_gain[i] - beam_loss[i]) * length
                if e_new <= 0.0:
                    if weight[m] > 0.0:
                        weight[m] = 0.0
                        lost += 1
                    e_new = e_old
                inv = 1.0 / e_new
                r = e_old * inv
                energy[m] = e_new
                xp[m] = xp[m] * r + kx[i] * inv
                yp[m] = yp[m] * r + ky[i] * inv
                if ts:
                    # dipole kicks leave the beam matrix alone; damping scales the angle terms
                    sigx[m, 1] *= r
                    sigx[m, 2] *= r * r
                    sigy[m, 1] *= r
                    sigy[m, 2] *= r * r
        elif t == BPM:
            out.max_offset[k] = seg_max
            seg_max = 0.0
            out.transmission[k] = wsum
            if wsum > 0.0:
                out.x[k] = mx / wsum - err.bpm_dx[k]
                out.y[k] = my / wsum - err.bpm_dy[k]
            else:
                out.x[k] = np.nan
                out.y[k] = np.nan
            if opt.want_emittance:
                out.emittance_x[k] = projected_emittance(weight, energy, x, xp, sigx)
                out.emittance_y[k] = projected_emittance(weight, energy, y, yp, sigy)
    out.max_offset[out.x.size] = seg_max  # structures after the last BPM (0 for a partial track)
    return lost


@njit(cache=True, nogil=True)
def corrector_responses(lat, lon, quad_action, quad_energy_design, macro_weight, quad_energy_snap,
                        resp_x, resp_y, final_x, final_y, resp_max):
    """Exact linear response of BPM centroids and final macroparticle centroids
    to a unit (1 rad at design energy) kick of every corrector, both planes.

    Tracks a difference bunch (no misalignments, no initial offset) from each
    corrector to the end, with the macroparticle energies the full bunch had
    there (quad_energy_snap is taken just after the quadrupole, where the
    energy is the same as at its kick). resp_x/y[b, q] [m/rad];
    final_x/y[q, m, 0:2] (u, u') per rad; resp_max[q]: the largest offset of
    any macroparticle at any structure per rad of corrector q, either plane.
    """
    n_quads = quad_action.size
    n_macro = lon.mslice.size
    n_bpms = resp_x.shape[0]
    zq = np.zeros(n_quads)
    zs = np.zeros(lon.struct_factor.size)
    zb = np.zeros(n_bpms)
    err = Errors(zq, zq, zs, zs, zb, zb)
    dummy_sig = np.zeros((n_macro, 3))
    out = BpmOut(np.zeros(n_bpms), np.zeros(n_bpms), np.zeros(n_bpms), zb, zb, np.zeros(n_bpms + 1))
    snap = np.zeros((1, 1))
    cx = np.zeros(n_quads)
    cy = np.zeros(n_quads)
    for q in range(n_quads):
        b = BeamState(quad_energy_snap[q].copy(), np.zeros(n_macro), np.zeros(n_macro), np.zeros(n_macro),
                      np.zeros(n_macro), dummy_sig, dummy_sig, macro_weight.copy())
        cx[:] = 0.0
        cy[:] = 0.0
        cx[q] = quad_energy_design[q]
        cy[q] = quad_energy_design[q]
        for j in range(n_bpms):
            out.x[j] = 0.0
            out.y[j] = 0.0
        out.max_offset[:] = 0.0
        # no aperture: the response is the derivative; losses are not linear
        track(lat, err, lon, Kicks(cx, cy), b, out, TrackOptions(quad_action[q], 1e300, False, False, False), snap)
        for j in range(n_bpms):
            resp_x[j, q] = out.x[j]
            resp_y[j, q] = out.y[j]
        resp_max[q] = np.max(out.max_offset)
        for m in range(n_macro):
            final_x[q, m, 0] = b.x[m]
            final_x[q, m, 1] = b.xp[m]
            final_y[q, m, 0] = b.y[m]
            final_y[q, m, 1] = b.yp[m]


@njit(cache=True, nogil=True)
def affine(base, resp_t, kicks, n, out):
    """out[i] = base[i] + sum_q resp_t[q, i] kicks[q] for i < n: a linear-model reading.

    resp_t is the response matrix corrector-major (n_quad, n_bpm), so the
    inner loop runs over contiguous memory and vectorises. Here rather than
    numpy's BLAS: single-threaded and in a fixed order (for each i the sum
    runs q = 0, 1, ... as a plain row loop would; a zero kick adds nothing),
    so a pulse gives the same bits whatever the BLAS thread count of the
    process (a study worker and the main process must agree), and a busy
    second core cannot slow it down (BLAS threads spin-wait)."""
    for i in range(n):
        out[i] = base[i]
    for q in range(kicks.size):
        k = kicks[q]
        if k != 0.0:
            r = resp_t[q]
            for i in range(n):
                out[i] += r[i] * k


@njit(cache=True, nogil=True)
def brownian_bridge_fill(z, ds, variance_per_metre, order, left, right, inner, w, d, out):
    """One plane's structure fill (ground_motion.GroundMotion.structure_offsets), in place on out.

    z: standard normals, one per element of the merged line (fast elements then structures)
    taken in order along s; ds: the sorted elements' steps along s [m]; order: the sorted
    position -> element index; left/right: each structure's bracketing fast elements (left -1:
    the line start; right >= n_fast: none, free continuation); inner: it has a right one; w:
    the right one's interpolation weight; d: the fast elements' motion since the last fill [m].
    W = cumsum(z sqrt(variance ds)) is a Brownian along the line (the same sums, in the same
    order, as numpy's cumsum); each structure moves by the interpolation of d plus the bridge
    W(s) - W(a) - w (W(b) - W(a))."""
    n = z.size
    nf = n - out.size
    wm = np.empty(n)
    acc = 0.0
    for k in range(n):
        acc += z[k] * np.sqrt(variance_per_metre * ds[k])
        wm[order[k]] = acc
    for j in range(out.size):
        wa = wm[left[j]] if left[j] >= 0 else 0.0
        ya = d[left[j]] if left[j] >= 0 else 0.0
        rb = min(right[j], nf - 1)
        wb = wm[rb] if inner[j] else 0.0
        yb = d[rb] if inner[j] else 0.0
        out[j] += (1.0 - w[j]) * ya + w[j] * yb + (wm[nf + j] - wa - w[j] * (wb - wa))


@njit(cache=True, nogil=True)
def affine_many(base, resp_t, kicks, n, out):
    """`affine` for a block of pulses at once: out[b, i] = base[b, i] + sum_q resp_t[q, i] kicks[b, q]
    for i < n (base, kicks, out: one row per pulse).

    Each element is summed in the same order as `affine` sums it (q = 0, 1, ...;
    a zero kick adds nothing), so every row has the bits of its own `affine`
    call; but each response row is read from memory once for the whole block
    instead of once per pulse: the product is memory-bound (a full-A response
    is 9 MB per plane, larger than the caches once several are in use), and a
    block of pulses shares it."""
    n_pulses = kicks.shape[0]
    for b in range(n_pulses):
        for i in range(n):
            out[b, i] = base[b, i]
    for q in range(kicks.shape[1]):
        r = resp_t[q]
        for b in range(n_pulses):
            k = kicks[b, q]
            if k != 0.0:
                o = out[b]
                for i in range(n):
                    o[i] += r[i] * k


@njit(cache=True, nogil=True)
def affine_final_many(base, resp, kicks, out):
    """`affine_final` for a block of pulses (base, out: (n_pulses, n_macro, 2); kicks (n_pulses, n_quad)),
    each row with the bits of its own `affine_final` call (same order of the sums)."""
    n_pulses, n_macro = base.shape[0], base.shape[1]
    for b in range(n_pulses):
        for m in range(n_macro):
            for c in range(2):
                out[b, m, c] = base[b, m, c]
    for q in range(kicks.shape[1]):
        for b in range(n_pulses):
            k = kicks[b, q]
            if k != 0.0:
                for m in range(n_macro):
                    for c in range(2):
                        out[b, m, c] += k * resp[q, m, c]


@njit(cache=True, nogil=True)
def affine_final(base, resp, kicks, out):
    """out[m, c] = base[m, c] + sum_q kicks[q] resp[q, m, c]: final macroparticle coordinates."""
    n_macro = base.shape[0]
    for m in range(n_macro):
        for c in range(2):
            out[m, c] = base[m, c]
    for q in range(kicks.size):
        k = kicks[q]
        if k != 0.0:
            for m in range(n_macro):
                for c in range(2):
                    out[m, c] += k * resp[q, m, c]


@njit(cache=True, nogil=True)
def corrector_response_block(lat, lon, quad_action, quad_energy_design, macro_weight, quad_energy_snap,
                             first, count, resp_x, resp_y, final_x, final_y, resp_max):
    """`corrector_responses` for the `count` correctors from `first` on, tracked together.

    The same difference bunches, column by column the same operations in the
    same order (so the same bits), but one pass over the line for the whole
    block from its first corrector on: each column joins at its own
    corrector; the energies, which do not depend on the transverse motion,
    are computed once for all columns, and the columns' sums (wake, BPM
    centroid) run side by side, one order per column, instead of one long
    dependent chain each. Returns False, having written nothing
    trustworthy, if the energy snapshot is not that of a track through this
    line (a column's energy at its corrector differs from the block's): the
    caller then uses `corrector_responses`.
    """
    atype, apre, aidx, alen = lat.action_type, lat.action_pre, lat.action_index, lat.action_length
    quad_strength, kick_scale, struct_factor, rf_gain, beam_loss, wake, mslice, n_slices = lon
    n_macro = mslice.size
    n_bpms = resp_x.shape[0]
    n_actions = atype.size
    nc = count
    aperture = 1e300  # no aperture: the response is the derivative; losses are not linear
    # per macroparticle m and column c (columns side by side in memory)
    x = np.zeros((n_macro, nc))
    xp = np.zeros((n_macro, nc))
    y = np.zeros((n_macro, nc))
    yp = np.zeros((n_macro, nc))
    weight = np.zeros((n_macro, nc))
    energy = quad_energy_snap[first].copy()  # the same in every column (checked as each joins)
    sx = np.zeros((n_slices, nc))
    sy = np.zeros((n_slices, nc))
    kx = np.zeros((n_slices, nc))
    ky = np.zeros((n_slices, nc))
    vx = np.zeros(nc)
    vy = np.zeros(nc)
    seg_max = np.zeros(nc)
    seg_before = np.zeros(nc)
    wsum = np.zeros(nc)
    mx = np.zeros(nc)
    my = np.zeros(nc)
    kick = np.zeros(nc)
    max_off = np.zeros((n_bpms + 1, nc))
    starts = quad_action[first:first + nc]
    for c in range(nc):
        for j in range(n_bpms):
            resp_x[j, first + c] = 0.0
            resp_y[j, first + c] = 0.0
    # While every weight of every started column is > 0 (no loss: the usual case) the
    # weight tests are skipped; a structure offset beyond the aperture then shows in
    # seg_max, and that structure is done again with the tests (same bits either way).
    alive = True
    n_on = 0  # columns started: their correctors are at or before this action
    for e in range(starts[0], n_actions + 1):
        if e < n_actions:
            t = atype[e]
            L = apre[e]
            k = aidx[e]
        else:
            t = DRIFT
            L = lat.final_drift
            k = 0
            if L == 0.0:
                break
        while n_on < nc and starts[n_on] == e:
            # a new column: a zero difference bunch with the full weights, at its corrector
            q = first + n_on
            for m in range(n_macro):
                if energy[m] != quad_energy_snap[q, m]:
                    return False
                weight[m, n_on] = macro_weight[m]
                if not macro_weight[m] > 0.0:
                    alive = False
            n_on += 1
        for m in range(n_macro):
            for c in range(n_on):
                x[m, c] += L * xp[m, c]
                y[m, c] += L * yp[m, c]
        if t == STRUCTURE:
            for i in range(n_slices):
                for c in range(n_on):
                    sx[i, c] = 0.0
                    sy[i, c] = 0.0
            careful = not alive
            if alive:
                for c in range(n_on):
                    seg_before[c] = seg_max[c]
                for m in range(n_macro):
                    i = mslice[m]
                    for c in range(n_on):
                        ox = x[m, c]
                        oy = y[m, c]
                        seg_max[c] = max(seg_max[c], abs(ox), abs(oy))
                        sx[i, c] += weight[m, c] * ox
                        sy[i, c] += weight[m, c] * oy
                for c in range(n_on):
                    if seg_max[c] > aperture:
                        careful = True
                if careful:  # something left the aperture: again, with the tests
                    for c in range(n_on):
                        seg_max[c] = seg_before[c]
                    for i in range(n_slices):
                        for c in range(n_on):
                            sx[i, c] = 0.0
                            sy[i, c] = 0.0
            if careful:
                for m in range(n_macro):
                    i = mslice[m]
                    for c in range(n_on):
                        if weight[m, c] > 0.0:
                            ox = x[m, c]
                            oy = y[m, c]
                            if abs(ox) > aperture or abs(oy) > aperture:
                                weight[m, c] = 0.0
                                alive = False
                            else:
                                seg_max[c] = max(seg_max[c], abs(ox), abs(oy))
                                sx[i, c] += weight[m, c] * ox
                                sy[i, c] += weight[m, c] * oy
            length = alen[e]
            for i in range(n_slices):
                for c in range(n_on):
                    vx[c] = 0.0
                    vy[c] = 0.0
                for j in range(i + 1):
                    cw = wake[i, j]
                    for c in range(n_on):
                        vx[c] += cw * sx[j, c]
                        vy[c] += cw * sy[j, c]
                for c in range(n_on):
                    kx[i, c] = length * vx[c]
                    ky[i, c] = length * vy[c]
            f = struct_factor[k]
            for m in range(n_macro):
                i = mslice[m]
                e_old = energy[m]
                e_new = e_old + (f * rf_gain[i] - beam_loss[i]) * length
                if e_new <= 0.0:
                    for c in range(n_on):
                        weight[m, c] = 0.0
                    alive = False
                    e_new = e_old
                inv = 1.0 / e_new
                r = e_old * inv
                energy[m] = e_new
                for c in range(n_on):
                    xp[m, c] = xp[m, c] * r + kx[i, c] * inv
                    yp[m, c] = yp[m, c] * r + ky[i, c] * inv
        elif t == QUADRUPOLE:
            for c in range(n_on):
                kick[c] = quad_energy_design[k] if first + c == k else 0.0
            ks = kick_scale[k]
            for m in range(n_macro):
                inv_e = 1.0 / energy[m]
                kk = quad_strength[k] * inv_e
                for c in range(n_on):
                    xp[m, c] += -kk * x[m, c] + kick[c] * ks * inv_e
                    yp[m, c] += kk * y[m, c] + kick[c] * ks * inv_e
        elif t == BPM:
            for c in range(n_on):
                wsum[c] = 0.0
                mx[c] = 0.0
                my[c] = 0.0
            if alive:
                for m in range(n_macro):
                    for c in range(n_on):
                        w = weight[m, c]
                        wsum[c] += w
                        mx[c] += w * x[m, c]
                        my[c] += w * y[m, c]
            else:
                for m in range(n_macro):
                    for c in range(n_on):
                        w = weight[m, c]
                        if w > 0.0:
                            wsum[c] += w
                            mx[c] += w * x[m, c]
                            my[c] += w * y[m, c]
            for c in range(n_on):
                max_off[k, c] = seg_max[c]
                seg_max[c] = 0.0
                if wsum[c] > 0.0:
                    resp_x[k, first + c] = mx[c] / wsum[c]
                    resp_y[k, first + c] = my[c] / wsum[c]
                else:
                    resp_x[k, first + c] = np.nan
                    resp_y[k, first + c] = np.nan
    for c in range(nc):
        q = first + c
        max_off[n_bpms, c] = seg_max[c]
        resp_max[q] = np.max(max_off[:, c])
        for m in range(n_macro):
            final_x[q, m, 0] = x[m, c]
            final_x[q, m, 1] = xp[m, c]
            final_y[q, m, 0] = y[m, c]
            final_y[q, m, 1] = yp[m, c]
    return True
