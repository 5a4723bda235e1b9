"""`InProcessMachine`: the machine interface over an in-process `Machine`."""
from __future__ import annotations

import numpy as np

from ..engine.machine import Machine
from .design_model import DesignModel
from .interface import Acquisition, MachineInterface, MachineState
from .machine_control import MachineControl, machine_layout
from .requests import ENERGY_MODE, ENERGY_OFFSET, POPULATION, QUAD_SCALING, TEST_PATTERN


class InProcessMachine(MachineInterface):
    """MachineInterface over an in-process `Machine`.

    Requests go through `clic_vacc.control.machine_control.MachineControl`, the control
    system `linac_sim` runs too: validated on arrival, applied `latency`
    pulses after the next one. A set call pulses the machine until its
    request is applied (those `latency` settling pulses run under the old
    state, as on the ROS machine), so pulse accounting matches operation.
    """

    def __init__(self, machine: Machine, latency: int = 0):
        self.machine = machine
        self.latency = int(latency)
        self.control = MachineControl(machine, self.latency)
        self.layout = machine_layout(machine)
        self.model = DesignModel(machine.cfg, machine.lattice)
        self._pulses = 0

    def _settle(self, effective: int):
        """Pulse until the requests effective at `effective` are applied."""
        c = self.control
        while c.frozen + 1 < effective:
            c.pulse()
            self._pulses += 1
        c.apply_due()

    def set_correctors(self, x=None, y=None) -> None:
        c = self.control
        effective = c.next_effective()
        values = {p: c.validate(p, v) for p, v in (("x", x), ("y", y)) if v is not None}
        for plane, v in values.items():  # both valid: both queued, for the same pulse
            c.submit(plane, v)
        self._settle(effective)

    def correctors(self):
        return self.machine.corrector_kicks()

    def set_condition(self, bunch_population=None, energy_offset=None, quad_scaling=None,
                      energy_offset_mode=None) -> None:
        c = self.control
        effective = c.next_effective()
        requests = [(POPULATION, bunch_population)]
        if energy_offset is not None:  # the mode first: the offset applies in it (default injection)
            requests += [(ENERGY_MODE, energy_offset_mode or "injection"), (ENERGY_OFFSET, energy_offset)]
        requests = [(k, v) for k, v in requests + [(QUAD_SCALING, quad_scaling)] if v is not None]
        for kind, v in requests:
            c.validate(kind, v)  # all or nothing
        for kind, v in requests:
            c.submit(kind, v)
        self._settle(effective)

    def state(self) -> MachineState:
        return self.control.state()

    def acquire(self, n_pulses: int, upto_bpm: int | None = None) -> Acquisition:
        if n_pulses < 1:
            raise ValueError("n_pulses must be >= 1")
        want = self.state()
        kept = []
        while len(kept) < n_pulses:  # deferred: the block's products batched (Machine.flush)
            p, st, _ = self.control.pulse(upto_bpm=upto_bpm, defer=True)
            self._pulses += 1
            if st == want:  # else a test pulse of a pattern: not under the state set (RosMachine discards it too)
                kept.append(p)
        self.machine.flush()
        return self._average(kept, want)

    def pulses_used(self) -> int:
        return self._pulses

    def set_test_pattern(self, pattern) -> None:
        c = self.control
        effective = c.next_effective()
        c.submit(TEST_PATTERN, pattern)
        self._settle(effective)

    def acquire_by_state(self, n_pulses: int) -> dict[MachineState, Acquisition]:
        if n_pulses < 1:
            raise ValueError("n_pulses must be >= 1")
        groups: dict[MachineState, list] = {}
        for _ in range(n_pulses):  # deferred: the block's products batched (Machine.flush)
            p, st, _ = self.control.pulse(defer=True)
            groups.setdefault(st, []).append(p)
        self._pulses += n_pulses
        self.machine.flush()
        return {st: self._average(ps, st) for st, ps in groups.items()}

    def _average(self, pulses, state: MachineState) -> Acquisition:
        """The read pulses averaged (valid where every one is valid)."""
        valid = np.ones(self.layout.n_bpms, dtype=bool)
        for p in pulses:
            valid &= p.valid
        return Acquisition.average([p.bpm_x for p in pulses], [p.bpm_y for p in pulses], valid, state,
                                   [p.pulse_id for p in pulses])

    def beam_account(self) -> dict:
        return self.machine.beam_account.as_dict()
