"""Short-range wakefields of a disk-loaded structure (Bane's fits, SI units).

Transverse, per metre of structure and per metre of offset [V/(C m^2)]:
    W_T(s) = 4 Z0 c s0 / (pi a^4) * [1 - (1 + sqrt(s/s0)) exp(-sqrt(s/s0))]
    s0 = 0.169 a^1.79 g^0.38 L^-1.17
Longitudinal, per metre of structure [V/(C m)]:
    W_L(s) = Z0 c / (pi a^2) exp(-sqrt(s/s1))
    s1 = 0.41 a^1.8 g^1.6 L^-2.4
with a the iris radius, g the gap, L the cell period, s >= 0 the distance
behind the driving charge.

The fits are quoted as valid for about a/L 0.34-0.69 and g/L 0.54-0.83 and
short distances; the default 30 GHz cell (a/L = 0.60, g/L = 0.80) is inside,
but a bunch cut at +-3 sigma_z = 1 mm spans s/s0 up to about 5, which is an
extrapolation of the fit's distance range (see docs/validation.md).
"""
from __future__ import annotations

import numpy as np

from .constants import C_LIGHT, ELEMENTARY_CHARGE, Z0


def bane_s0(a: float, g: float, L: float) -> float:
    return 0.169 * a ** 1.79 * g ** 0.38 * L ** -1.17


def bane_s1(a: float, g: float, L: float) -> float:
    return 0.41 * a ** 1.8 * g ** 1.6 * L ** -2.4


def transverse_wake(s: np.ndarray, a: float, g: float, L: float) -> np.ndarray:
    """W_T(s) [V/(C m^2)], zero for s <= 0 (causality)."""
    s = np.asarray(s, dtype=float)
    s0 = bane_s0(a, g, L)
    r = np.sqrt(np.clip(s, 0.0, None) / s0)
    w = 4.0 * Z0 * C_LIGHT * s0 / (np.pi * a ** 4) * (1.0 - (1.0 + r) * np.exp(-r))
    return np.where(s > 0.0, w, 0.0)


def longitudinal_wake(s: np.ndarray, a: float, g: float, L: float) -> np.ndarray:
    """W_L(s) [V/(C m)] for s >= 0, zero ahead of the charge (s < 0)."""
    s = np.asarray(s, dtype=float)
    s1 = bane_s1(a, g, L)
    w = Z0 * C_LIGHT / (np.pi * a ** 2) * np.exp(-np.sqrt(np.clip(s, 0.0, None) / s1))
    return np.where(s >= 0.0, w, 0.0)


def transverse_wake_matrix(z: np.ndarray, slice_population: np.ndarray, a: float, g: float,
                           L: float) -> np.ndarray:
    """Lower-triangular slice matrix T[i, j] = e q_j W_T(z_j - z_i) [V/m^2].

    Multiplying by the slice offsets relative to the structure [m] and by the
    structure length [m] gives the transverse kick voltage [V] on slice i;
    dividing by the slice energy [eV] gives the kick [rad]. Slices are
    ordered head first, so only j < i contribute.
    """
    dz = z[None, :] - z[:, None]  # z_j - z_i > 0 when j is ahead of i
    q = ELEMENTARY_CHARGE * np.asarray(slice_population, dtype=float)
    return transverse_wake(dz, a, g, L) * q[None, :]


def longitudinal_loss(z: np.ndarray, slice_population: np.ndarray, a: float, g: float,
                      L: float) -> np.ndarray:
    """Energy loss per metre of structure of each slice [eV/m].

    Sum of the wakes of the slices ahead plus half the slice's own term
    (the fundamental theorem of beam loading).
    """
    dz = z[None, :] - z[:, None]
    q = ELEMENTARY_CHARGE * np.asarray(slice_population, dtype=float)
    ahead = np.where(dz > 0.0, longitudinal_wake(dz, a, g, L), 0.0)
    self_term = 0.5 * longitudinal_wake(np.zeros(1), a, g, L)[0]
    return ahead @ q + self_term * q
