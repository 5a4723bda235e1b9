"""The machine interface a correction program is written against: the contract only.

A control program sees only what a control room sees: the layout (names,
s, design energies, the design optics model), BPM readings averaged over
pulses, and readbacks of what it set. This module holds the types and the
abstract `MachineInterface`; `control.in_process.InProcessMachine`
implements it over `Machine` (studies, tests), the ROS adapter in
`clic_vacc_nodes` over topics. The correction loop (`correction.loop`)
runs unchanged on either.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..engine.condition import NOMINAL, Condition

if TYPE_CHECKING:
    from .design_model import DesignModel


@dataclass(frozen=True)
class MachineState:
    """The state a reading was taken under (guarantee 1 of the contract): the
    published fields of its `condition.Condition` and the corrector revision."""

    bunch_population: float  # particles per bunch
    energy_offset: float  # relative [1]
    quad_scale_f: float
    quad_scale_d: float
    corrector_revision: int
    energy_offset_mode: str = "injection"  # condition.ENERGY_OFFSET_MODES
    rf_scale: float = 1.0  # RF amplitude (beam-loading compensation readback) [1]

    @classmethod
    def of(cls, c: Condition, corrector_revision: int) -> "MachineState":
        """The tags of pulses under condition c and this corrector revision."""
        return cls(c.population, c.energy_offset, c.scale_f, c.scale_d, corrector_revision, c.energy_offset_mode,
                   c.rf_scale)


@dataclass
class Layout:
    """Published layout: what the control room knows about the machine."""

    bpm_names: list[str]
    bpm_s: np.ndarray  # [m]
    bpm_energy: np.ndarray  # design energy [eV]
    corrector_names: list[str]
    corrector_s: np.ndarray
    corrector_energy: np.ndarray
    corrector_chain: np.ndarray  # 0 = F, 1 = D
    corrector_limit: float  # [rad]
    nominal_population: float
    bpm_resolution: float  # nominal, as specified [m]

    @property
    def n_bpms(self) -> int:
        return len(self.bpm_names)

    @property
    def n_correctors(self) -> int:
        return len(self.corrector_names)


@dataclass
class Acquisition:
    """BPM readings averaged over pulses taken under one machine state."""

    x: np.ndarray  # mean reading [m], NaN where invalid
    y: np.ndarray
    x_std: np.ndarray
    y_std: np.ndarray
    valid: np.ndarray  # valid in every pulse used
    n_pulses: int
    state: MachineState
    pulse_ids: list[int] = field(default_factory=list)

    @classmethod
    def average(cls, xs, ys, valid, state: MachineState, ids) -> "Acquisition":
        """Mean and spread of per-pulse readings; a BPM invalid in any pulse is invalid."""
        x = np.asarray(xs, dtype=float)
        y = np.asarray(ys, dtype=float)
        with np.errstate(invalid="ignore"):
            xm = np.where(valid, x.mean(axis=0), np.nan)
            ym = np.where(valid, y.mean(axis=0), np.nan)
            xsd = x.std(axis=0) if len(x) > 1 else np.zeros(x.shape[1])
            ysd = y.std(axis=0) if len(y) > 1 else np.zeros(y.shape[1])
        return cls(xm, ym, xsd, ysd, np.asarray(valid, dtype=bool), len(xs), state, list(ids))


class MachineInterface(abc.ABC):
    """Set settings, wait until applied, acquire N pulses."""

    layout: Layout
    model: DesignModel

    @abc.abstractmethod
    def set_correctors(self, x: np.ndarray | None = None, y: np.ndarray | None = None) -> None:
        """Set absolute corrector kicks [rad] (full arrays); returns once applied."""

    @abc.abstractmethod
    def correctors(self) -> tuple[np.ndarray, np.ndarray]:
        """Readback of the applied corrector kicks (x, y) [rad]."""

    @abc.abstractmethod
    def set_condition(self, bunch_population: float | None = None, energy_offset: float | None = None,
                      quad_scaling: tuple[float, float] | None = None,
                      energy_offset_mode: str | None = None) -> None:
        """Set the beam/optics condition; returns once applied.

        energy_offset_mode (with energy_offset): 'injection' (default; the
        offset fades as 1/E), 'constant' (the relative momentum offset is the
        same all along the linac), 'gradient' (see settings.check_energy_offset)."""

    @abc.abstractmethod
    def acquire(self, n_pulses: int, upto_bpm: int | None = None) -> Acquisition:
        """Average n_pulses readings taken under the current (applied) state.

        upto_bpm: the program needs only BPMs 0..upto_bpm (others may read
        NaN); a machine may ignore it and read all.
        """

    def set_nominal_condition(self) -> None:
        """Return to the nominal condition (engine.condition.NOMINAL) at the
        nominal bunch population; returns once applied."""
        self.set_condition(bunch_population=self.layout.nominal_population, energy_offset=NOMINAL["energy_offset"],
                           quad_scaling=(NOMINAL["scale_f"], NOMINAL["scale_d"]),
                           energy_offset_mode=NOMINAL["energy_offset_mode"])

    def pulses_used(self) -> int:
        """Pulses consumed so far (including settling); for accounting."""
        return 0

    def pulses_elapsed(self) -> int:
        """Machine pulses since the interface began, read or not: machine time (pulse n at
        n / 50 s) by pulse ids. Default pulses_used(): a machine that pulses only when asked
        (InProcessMachine counts every pulse it makes); RosMachine counts the ids that went by."""
        return self.pulses_used()

    # ------------------------------------------------- operation (test pulses)
    def set_test_pattern(self, pattern) -> None:
        """Interleave test pulses with the luminosity beam (engine.test_pattern.TestPattern,
        or its JSON dict; TestPattern() switches it off); returns once applied."""
        raise NotImplementedError(f"{type(self).__name__} has no test-pulse pattern")

    def acquire_by_state(self, n_pulses: int) -> dict[MachineState, Acquisition]:
        """The next n_pulses pulses, whatever their state, averaged per state tag (a
        feedback reading the interleaved test pulses of a pattern)."""
        raise NotImplementedError(f"{type(self).__name__} cannot acquire interleaved pulses")

    def beam_account(self) -> dict:
        """Pulses delivered (nominal) and spent on tests, and the test fraction."""
        return {}
