"""The tracking kernel: one compiled loop over the flat lattice arrays.

State per macroparticle m (arrays of length n_macro):
    energy [eV], x, xp, y, yp [m, rad], sigma_x, sigma_y [(n_macro, 3): s11 m^2, s12 m rad, s22 rad^2],
    weight (charge fraction; set to 0 when the macroparticle is lost).

Element maps (thin-lens quadrupole, split-step structure):
  drift L:      y += L y', sigma drifted;
  quadrupole:   y' += (k1l E_design / E)(y - y_quad) in y (focusing sign in x),
                plus the corrector kick theta E_design / E;
  structure:    half drift; energy gain of the slice (RF - beam loading);
                y' *= E_old / E_new (adiabatic damping); transverse wake kick
                L sum_j T[i, j] (y_j - y_struct) / E_new from the slices ahead;
                half drift. A macroparticle whose centroid leaves the iris
                aperture is lost (weight 0, removed from the wake sum);
  BPM:          records the charge-weighted centroid of the surviving charge,
                the transmitted fraction, and optionally the projected
                normalized emittance.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .beam import ELECTRON_REST_ENERGY

DRIFT, STRUCTURE, QUADRUPOLE, BPM = 0, 1, 2, 3


@njit(cache=True, inline="always")
def _drift_sigma(s, m, L):
    s[m, 0] += L * (2.0 * s[m, 1] + L * s[m, 2])
    s[m, 1] += L * s[m, 2]


@njit(cache=True)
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


@njit(cache=True, fastmath=False)
def track(atype, apre, aidx, final_drift, struct_length,
          quad_strength, quad_dx, quad_dy, corr_x, corr_y,
          struct_factor, struct_dx, struct_dy, rf_gain, beam_loss, wake_c,
          bpm_dx, bpm_dy, aperture, mslice, n_slices,
          energy, x, xp, y, yp, sigx, sigy, weight,
          start, track_sigma, want_emittance,
          bpm_x, bpm_y, bpm_trans, bpm_ex, bpm_ey, quad_energy_snap, want_snap):
    """Track the bunch state in place from action `start` to the line end.

    The lattice is compiled into thin actions (structure centre, quadrupole,
    BPM), each preceded by the drift `apre` from the previous action; a
    structure's own length is split around its centre (struct_length is used
    for the wake). quad_strength[q] = k1l * E_design * chain scale [eV/m];
    corr_x/y[q] = theta * E_design [eV]. rf_gain[i], beam_loss[i]: energy
    gain [eV] of slice i per structure from RF and loading; structure k gains
    struct_factor[k] * rf_gain - beam_loss. wake_c[i, j] = e q_j W_T(z_j - z_i)
    / (nominal charge fraction of slice j) [V/m^2], so the kick sums the
    surviving charge-weighted offsets. bpm_* outputs are written only for BPMs
    at or after `start`. Returns the number of macroparticles lost.
    """
    n_macro = energy.size
    sy = np.zeros(n_slices)
    sx = np.zeros(n_slices)
    ky = np.zeros(n_slices)
    kx = np.zeros(n_slices)
    lost = 0
    for e in range(start, atype.size):
        t = atype[e]
        L = apre[e]
        if t == STRUCTURE:
            k = aidx[e]
            dxs = struct_dx[k]
            dys = struct_dy[k]
            for i in range(n_slices):
                sx[i] = 0.0
                sy[i] = 0.0
            for m in range(n_macro):
                x[m] += L * xp[m]
                y[m] += L * yp[m]
                if track_sigma:
                    _drift_sigma(sigx, m, L)
                    _drift_sigma(sigy, m, L)
                if weight[m] > 0.0:
                    ox = x[m] - dxs
                    oy = y[m] - dys
                    if abs(ox) > aperture or abs(oy) > aperture:
                        weight[m] = 0.0
                        lost += 1
                    else:
                        i = mslice[m]
                        sx[i] += weight[m] * ox
                        sy[i] += weight[m] * oy
            ls = struct_length[k]
            for i in range(n_slices):
                vx = 0.0
                vy = 0.0
                for j in range(i):
                    c = wake_c[i, j]
                    vx += c * sx[j]
                    vy += c * sy[j]
                kx[i] = ls * vx
                ky[i] = ls * vy
            f = struct_factor[k]
            for m in range(n_macro):
                i = mslice[m]
                e_old = energy[m]
                e_new = e_old + f * rf_gain[i] - beam_loss[i]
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
                if track_sigma:
                    # dipole kicks leave the beam matrix alone; damping scales the angle terms
                    sigx[m, 1] *= r
                    sigx[m, 2] *= r * r
                    sigy[m, 1] *= r
                    sigy[m, 2] *= r * r
        elif t == QUADRUPOLE:
            q = aidx[e]
            ks = quad_strength[q]
            dxq = quad_dx[q]
            dyq = quad_dy[q]
            cx = corr_x[q]
            cy = corr_y[q]
            for m in range(n_macro):
                x[m] += L * xp[m]
                y[m] += L * yp[m]
                inv_e = 1.0 / energy[m]
                kk = ks * inv_e
                xp[m] += -kk * (x[m] - dxq) + cx * inv_e
                yp[m] += kk * (y[m] - dyq) + cy * inv_e
                if track_sigma:
                    _drift_sigma(sigx, m, L)
                    _drift_sigma(sigy, m, L)
                    # thin lens: x focused by +kk, y by -kk
                    sigx[m, 2] += -2.0 * kk * sigx[m, 1] + kk * kk * sigx[m, 0]
                    sigx[m, 1] += -kk * sigx[m, 0]
                    sigy[m, 2] += 2.0 * kk * sigy[m, 1] + kk * kk * sigy[m, 0]
                    sigy[m, 1] += kk * sigy[m, 0]
            if want_snap:
                for m in range(n_macro):
                    quad_energy_snap[q, m] = energy[m]
        else:  # BPM
            b = aidx[e]
            wsum = 0.0
            mx = 0.0
            my = 0.0
            for m in range(n_macro):
                x[m] += L * xp[m]
                y[m] += L * yp[m]
                if track_sigma:
                    _drift_sigma(sigx, m, L)
                    _drift_sigma(sigy, m, L)
                w = weight[m]
                if w > 0.0:  # a lost macroparticle's coordinates may have run off to inf
                    wsum += w
                    mx += w * x[m]
                    my += w * y[m]
            bpm_trans[b] = wsum
            if wsum > 0.0:
                bpm_x[b] = mx / wsum - bpm_dx[b]
                bpm_y[b] = my / wsum - bpm_dy[b]
            else:
                bpm_x[b] = np.nan
                bpm_y[b] = np.nan
            if want_emittance:
                bpm_ex[b] = projected_emittance(weight, energy, x, xp, sigx)
                bpm_ey[b] = projected_emittance(weight, energy, y, yp, sigy)
    if final_drift != 0.0:
        for m in range(n_macro):
            x[m] += final_drift * xp[m]
            y[m] += final_drift * yp[m]
            if track_sigma:
                _drift_sigma(sigx, m, final_drift)
                _drift_sigma(sigy, m, final_drift)
    return lost


@njit(cache=True)
def corrector_responses(atype, apre, aidx, final_drift, struct_length, quad_action, quad_strength,
                        quad_energy_design, struct_factor, rf_gain, beam_loss, wake_c,
                        mslice, macro_weight, n_slices, quad_energy_snap, n_bpms,
                        resp_x, resp_y, final_x, final_y):
    """Exact linear response of BPM centroids and final macroparticle centroids
    to a unit (1 rad at design energy) kick of every corrector, both planes.

    Tracks a difference bunch (no misalignments, no initial offset) from each
    corrector to the end, with the macroparticle energies the full bunch had
    there (quad_energy_snap is taken just after the quadrupole, where the
    energy is the same as at its kick). resp_x/y[b, q] [m/rad];
    final_x/y[q, m, 0:2] (u, u') per rad.
    """
    n_quads = quad_action.size
    n_macro = mslice.size
    zq = np.zeros(n_quads)
    zs = np.zeros(struct_factor.size)
    zb = np.zeros(n_bpms)
    dummy_sig = np.zeros((n_macro, 3))
    bx = np.zeros(n_bpms)
    by = np.zeros(n_bpms)
    bt = np.zeros(n_bpms)
    be = np.zeros(n_bpms)
    snap = np.zeros((1, 1))
    cx = np.zeros(n_quads)
    cy = np.zeros(n_quads)
    for q in range(n_quads):
        energy = quad_energy_snap[q].copy()
        x = np.zeros(n_macro)
        xp = np.zeros(n_macro)
        y = np.zeros(n_macro)
        yp = np.zeros(n_macro)
        w = macro_weight.copy()
        cx[:] = 0.0
        cy[:] = 0.0
        cx[q] = quad_energy_design[q]
        cy[q] = quad_energy_design[q]
        for b in range(n_bpms):
            bx[b] = 0.0
            by[b] = 0.0
        # no aperture: the response is the derivative; losses are not linear
        track(atype, apre, aidx, final_drift, struct_length, quad_strength, zq, zq, cx, cy,
              struct_factor, zs, zs, rf_gain, beam_loss, wake_c,
              zb, zb, 1e300, mslice, n_slices,
              energy, x, xp, y, yp, dummy_sig, dummy_sig, w,
              quad_action[q], False, False, bx, by, bt, be, be, snap, False)
        for b in range(n_bpms):
            resp_x[b, q] = bx[b]
            resp_y[b, q] = by[b]
        for m in range(n_macro):
            final_x[q, m, 0] = x[m]
            final_x[q, m, 1] = xp[m]
            final_y[q, m, 0] = y[m]
            final_y[q, m, 1] = yp[m]
