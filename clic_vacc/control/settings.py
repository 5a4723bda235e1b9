"""Machine settings and their limits: the one home of every validation rule.

The machine (`Machine` setters), the ROS adapter (linac_sim checks requests
on arrival) and the in-process control path all call these pure functions,
so a limit is written once. Each returns the validated value or raises
`SettingError` with a message that names the setting and shows the
offending value exactly (repr, never rounded), and changes nothing.

Units: corrector kicks [rad, referred to the design energy], bunch
population [particles per bunch], energy offset [1, relative], quadrupole
chain scaling [1], gradient_scaling_end [m].
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..engine.condition import ENERGY_OFFSET_MODES

MAX_ENERGY_OFFSET = 0.1  # |delta| [1]
QUAD_SCALING_RANGE = (0.5, 1.5)  # per chain [1]
MAX_POPULATION_FACTOR = 2.0  # bunch population up to 2x nominal


class SettingError(ValueError):
    """A requested setting is invalid; the machine state is unchanged."""


@dataclass(frozen=True)
class Limits:
    """What a machine accepts (published with the layout)."""

    n_correctors: int
    corrector_limit: float  # |theta| [rad]
    nominal_population: float  # [particles per bunch]
    max_energy_offset: float = MAX_ENERGY_OFFSET
    quad_scaling: tuple[float, float] = QUAD_SCALING_RANGE
    max_population_factor: float = MAX_POPULATION_FACTOR

    @property
    def max_population(self) -> float:
        return self.max_population_factor * self.nominal_population

    @classmethod
    def from_config(cls, cfg, n_correctors: int) -> "Limits":
        return cls(int(n_correctors), float(cfg.corrector_limit), float(cfg.bunch_population))


def _fmt(v) -> str:
    return repr(float(v))


def check_kicks(limits: Limits, plane: str, values, current: np.ndarray | None = None,
                indices=None) -> np.ndarray:
    """The full new kick array [rad] of one plane.

    Without `indices`, `values` is the whole array (n_correctors values);
    with `indices`, `values[i]` replaces `current[indices[i]]`.
    """
    what = f"corrector {plane}"
    try:
        v = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise SettingError(f"{what}: not an array of numbers ({exc})") from None
    n = limits.n_correctors
    if indices is None:
        if v.shape != (n,):
            raise SettingError(f"{what}: expected {n} values, got {v.size}")
        target = v.copy()
    else:
        try:
            idx = np.asarray(indices, dtype=np.int64)
        except (TypeError, ValueError) as exc:
            raise SettingError(f"{what}: indices are not integers ({exc})") from None
        if v.shape != idx.shape or v.ndim != 1:
            raise SettingError(f"{what}: {v.size} values for {idx.size} indices")
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise SettingError(f"{what}: index out of range 0..{n - 1}")
        if current is None or np.shape(current) != (n,):
            raise SettingError(f"{what}: a partial update needs the current {n} values")
        target = np.array(current, dtype=float)
        target[idx] = v
    if np.abs(target).max(initial=0.0) <= limits.corrector_limit:  # one pass (NaN fails it): the usual case
        return target
    bad = np.flatnonzero(~np.isfinite(target))
    if bad.size:
        raise SettingError(f"{what}: NaN or inf at index {int(bad[0])}")
    i = int(np.flatnonzero(np.abs(target) > limits.corrector_limit)[0])
    raise SettingError(f"{what}: {_fmt(target[i])} rad at index {i} beyond the limit of "
                       f"{_fmt(limits.corrector_limit)} rad")


def check_population(limits: Limits, population) -> float:
    """Bunch population [particles per bunch], 0 < N <= 2x nominal."""
    try:
        p = float(population)
    except (TypeError, ValueError):
        raise SettingError(f"bunch population: not a number: {population!r}") from None
    if not math.isfinite(p) or p <= 0 or p > limits.max_population:
        raise SettingError(f"bunch population must be in (0, {_fmt(limits.max_population)}] particles, "
                           f"got {_fmt(p) if math.isfinite(p) else p}")
    return p


def check_energy_offset(limits: Limits, delta, mode: str = "injection", gradient_scaling_end=0.0):
    """(delta [1], mode, gradient_scaling_end [m]) with |delta| <= max_energy_offset.

    mode 'injection': the beam enters with E0 (1 + delta) (the offset fades
    as 1/E along the linac); 'gradient': gradients upstream of
    gradient_scaling_end are scaled by (1 + delta) (the offset grows there);
    'constant': the beam enters with E0 (1 + delta) and the RF is scaled so
    that every structure gives (1 + delta) times its energy gain, so the
    relative momentum offset of the bunch is delta all along the linac.
    """
    try:
        d = float(delta)
    except (TypeError, ValueError):
        raise SettingError(f"energy offset: not a number: {delta!r}") from None
    if not math.isfinite(d):
        raise SettingError(f"energy offset: NaN or inf ({d})")
    if abs(d) > limits.max_energy_offset:
        raise SettingError(f"energy offset {_fmt(d)} beyond |delta| <= {_fmt(limits.max_energy_offset)}")
    if mode not in ENERGY_OFFSET_MODES:
        raise SettingError(f"energy offset mode must be one of {ENERGY_OFFSET_MODES}, got {mode!r}")
    try:
        end = float(gradient_scaling_end)
    except (TypeError, ValueError):
        raise SettingError(f"gradient_scaling_end: not a number: {gradient_scaling_end!r}") from None
    if not (end >= 0) or math.isnan(end):
        raise SettingError(f"gradient_scaling_end must be >= 0 m, got {end}")
    return d, mode, end


def check_quad_scaling(limits: Limits, scale_f, scale_d) -> tuple[float, float]:
    """(scale_f, scale_d) [1], each within limits.quad_scaling."""
    try:
        vals = (float(scale_f), float(scale_d))
    except (TypeError, ValueError):
        raise SettingError(f"quadrupole chain scaling: not numbers: {(scale_f, scale_d)!r}") from None
    lo, hi = limits.quad_scaling
    if not all(math.isfinite(v) for v in vals):
        raise SettingError(f"quadrupole chain scaling: NaN or inf in {vals}")
    if not all(lo <= v <= hi for v in vals):
        raise SettingError(f"quadrupole chain scaling must be within [{lo}, {hi}], got "
                           f"[{_fmt(vals[0])}, {_fmt(vals[1])}]")
    return vals
