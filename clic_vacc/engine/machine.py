"""The virtual machine: lattice + misalignments + bunch, driven like a real linac.

A control program sets corrector kicks, bunch population, energy offset and
quadrupole chain scaling, then calls `pulse()`, which returns noisy BPM
readings and, kept apart, the simulation truth (true centroids,
transmission, final emittance, optionally the emittance along s).

`Machine` is a facade over the engine: its settings are a
`machine_settings.MachineSettings` (the condition and the kicks, validated
by `control.settings`, and their revision); it holds the BPM noise and
composes each pulse from the parts that own the physics:
`test_pattern.TestPulses` (which pulses run at a test beam; the beam
account), `imperfections.OperationalErrors` (jitter, BPM drift and gain,
corrector calibration), `pulse.NoiseFreePulses` (the pulse paths, static or
moving with `ground_motion.GroundMotion`: from the exact linear model where
it provably loses nothing, else tracked), `tracking.Tracker` (kernel
inputs, the bunch, a track, the beam-loading RF scale) and
`linear_model.ConditionCache`, the one owner of everything cached per
condition and per pulse. test/test_machine.py checks linear pulses against
tracking.
"""
from __future__ import annotations

import math

import numpy as np

from . import kernels
from ..control.settings import Limits, SettingError
from .condition import Condition
from .config import MachineConfig, load_machine_config
from .constants import F_CHAIN
from .imperfections import OperationalErrors
from .lattice import design_line
from .ground_motion import PULSE_RATE, GroundMotion
from .linear_model import ConditionCache
from .machine_settings import MachineSettings
from .misalignment import Misalignment
from .optics import DesignOptics, design_optics
from .pulse import (NoiseFreePulses, Pulse, bpm_readings, final_emittance, final_truth_emittance, read_range,
                    resolve_pending, track)
from .test_pattern import BeamAccount, TestPattern, TestPulses
from .tracking import Tracker

MIN_TRANSMISSION = 0.5  # a BPM reading with less surviving charge is reported invalid
MAX_CACHED_CONDITIONS = 8
MAX_RESUMED_CONDITIONS = 4  # conditions whose last tracked bunch is kept for a resumed track


class Machine(MachineSettings):
    """The virtual CLIC main linac.

    Parameters
    ----------
    cfg: a MachineConfig or a machine name ('A', 'B', 'C') / YAML path.
    seed: misalignment seed (ignored if `misalignment` is given); None = perfectly aligned.
    misalignment: a Misalignment or a path to one (.npz / .json).
    noise_seed: seed of the BPM noise stream (default: derived from `seed`).
    bpm_resolution: overrides the config's BPM resolution [m].
    background_builds: build linear models of new conditions on a worker
        thread and track pulses in full until they are ready (a pulse loop
        then never waits for a model build); default: build on first use.
    ground_seed: seed of the ground motion (machine file ground_motion_atl,
        quadrupole_vibration_rms; default: derived from `seed`). Machine time:
        pulse n happens at n / 50 s. Without motion (A, B, C) nothing changes.
    moving_base: how a moving machine's linear pulses follow the offsets:
        'bounded' (default: the structure response, refreshed and rebased on
        moving_base.refresh_schedule, within its stated error bound) or
        'exact' (the base re-tracked before every pulse: exact to rounding,
        one track per pulse; the cheap choice for a short linac).
    longitudinal_jitter: how pulses with bunch-population or energy jitter
        are made: 'tracked' (default: each at its own condition, exact) or
        'derivative' (the linear model plus derivative terms refreshed on a
        measured-staleness schedule, jitter_model.py: for long operation runs).

    """

    def __init__(self, cfg: MachineConfig | str = "A", seed: int | None = 0,
                 misalignment: Misalignment | str | None = None,
                 noise_seed: int | None = None, bpm_resolution: float | None = None,
                 background_builds: bool = False, ground_seed: int | None = None,
                 moving_base: str = "bounded", longitudinal_jitter: str = "tracked"):
        self.cfg = load_machine_config(cfg) if isinstance(cfg, str) else cfg
        self.bunch, self.lattice = design_line(self.cfg)
        lat = self.lattice
        self.misalignment = misalignment = Misalignment.of(misalignment, self.cfg, lat, seed)
        self.seed = seed
        self.bpm_resolution = self.cfg.bpm_resolution if bpm_resolution is None else float(bpm_resolution)
        if not (math.isfinite(self.bpm_resolution) and self.bpm_resolution >= 0):
            raise SettingError("bpm_resolution must be finite and >= 0")
        ns = 0 if seed is None else int(seed)
        self._noise = np.random.default_rng(np.random.SeedSequence(
            [ns if noise_seed is None else int(noise_seed), 0xB9B]))
        # operational errors (imperfections.py): each on its own stream; all zero in A, B, C
        self.errors = OperationalErrors(self.cfg, lat, seed)
        self.tracker = Tracker(self.cfg, lat, self.bunch, self.errors.gradient_errors)
        # the one owner of everything cached per condition and per pulse
        self.conditions = ConditionCache(self.tracker, misalignment, MAX_CACHED_CONDITIONS,
                                         background=background_builds, max_resumed=MAX_RESUMED_CONDITIONS)
        # the set condition and kicks, their validation and revision (machine_settings.py)
        super().__init__(Limits.from_config(self.cfg, lat.n_quads),
                         Condition(self.cfg.bunch_population, transverse_wake=self.cfg.transverse_wake,
                                   longitudinal_wake=self.cfg.longitudinal_wake),
                         self.tracker.rf_scale, self.cfg.bunch_population)
        self._pulse_id = 0
        self._deferred: list = []  # (Pulse, noise-free result or PendingLinear, BPM drift): pulse(defer=True)
        # called with every pulse once its readings and truth are made, in pulse order (deferred
        # or not): an observer of a run (studies, benches) that reads each pulse's truth
        self.watchers: list = []
        self._design: DesignOptics | None = None
        self.tests = TestPulses(self.cfg.bunch_population, self.tracker.rf_scale)  # test pattern, beam account
        # the pulse paths, static or moving (ground motion, ground_motion.py), without the BPM noise
        ground = GroundMotion.of_machine(self.cfg, lat, ns if ground_seed is None else int(ground_seed))
        self.noise_free = NoiseFreePulses(self.tracker, self.conditions, misalignment, ground, moving_base,
                                          longitudinal_jitter)

    # ------------------------------------------------------------ machine time
    @property
    def time(self) -> float:
        """Machine time [s]: pulse n happened at n / 50 s."""
        return self._pulse_id / PULSE_RATE

    def current_misalignment(self) -> Misalignment:
        """The offsets of the elements now: static + ground motion (the static ones if nothing moves)."""
        return self.noise_free.offsets()

    @property
    def ground(self) -> GroundMotion | None:
        """The ground motion (None: the elements do not move)."""
        return self.noise_free.ground

    @property
    def moving_base(self) -> str:
        return self.noise_free.moving_base

    # ------------------------------------------------------------------ layout
    @property
    def n_bpms(self) -> int:
        return self.lattice.n_bpms

    @property
    def n_correctors(self) -> int:
        return self.lattice.n_quads

    def bpm_names(self) -> list[str]:
        return [f"BPM{i:04d}" for i in range(self.n_bpms)]

    def corrector_names(self) -> list[str]:
        return [f"{'QF' if c == F_CHAIN else 'QD'}{i:04d}" for i, c in enumerate(self.lattice.quad_chain)]

    # ------------------------------------------------------ settings (MachineSettings) and tests
    def set_test_pattern(self, pattern: TestPattern) -> None:
        """Interleave test pulses (engine/test_pattern.py; validated by control.requests):
        the pattern's pulses run at its test beams, the others at the set condition.
        Not a settings revision: the nominal pulses' settings are unchanged."""
        self.tests.set_pattern(pattern)

    @property
    def test_pattern(self) -> TestPattern:
        return self.tests.pattern

    @property
    def beam_account(self) -> BeamAccount:
        return self.tests.account

    # ------------------------------------------------------------------- pulse
    def pulse(self, profile: bool = False, force_tracking: bool = False,
              upto_bpm: int | None = None, defer: bool = False) -> Pulse:
        """One machine pulse: noisy BPM readings + simulation truth.

        profile=True also returns the emittance at every BPM (full tracking).
        upto_bpm: read only BPMs 0..upto_bpm (a control system reading a BPM
        subset); the others read NaN and the final-emittance truth is NaN.
        defer=True: the pulse happens now (machine time, settings, offsets,
        jitter, drift, test pattern and beam account are this pulse's), but
        its readings and truth (bpm_x, bpm_y, valid, truth: None until then)
        are made by `flush()`, which a block of deferred pulses calls once: a
        moving machine's linear pulses then share their matrix products
        (pulse.resolve_pending), with the bits each would have alone, and the
        BPM noise is drawn in pulse order as without deferral. A pulse without
        defer flushes first. To see every pulse's readings or truth, whoever
        asks for it, add a callable to `watchers` (not a wrapper of `pulse`:
        a deferred pulse has no readings yet when it returns).
        """
        if not defer:
            self.flush()
        c, test_beam = self.tests.condition(self._pulse_id + 1, self._condition)
        nb = self.lattice.n_bpms
        upto_bpm, n_read = read_range(upto_bpm, nb)
        beam = self.errors.next_pulse(c)  # this pulse's jitter (None: the beam as set) and the BPM drift
        # Settings unchanged since the last pulse (same revision): the physics is deterministic,
        # only the BPM noise is drawn anew (ConditionCache.repeat); forced tracking or a jittered beam never repeats.
        key = None if force_tracking or beam is not None else (self._revision, upto_bpm, bool(profile))
        if self.test_pattern.active:  # pulses alternate conditions under one revision
            key = None if key is None else key + (c,)
        kx, ky = self.errors.applied_kicks(self._kx, self._ky)
        result = self.noise_free.next(c, kx, ky, upto_bpm, n_read, profile, force_tracking, beam,
                                      key, self._pulse_id + 1, self.bpm_resolution, defer)
        self._pulse_id += 1
        self.tests.count(c, test_beam)
        if defer:
            p = Pulse(self._pulse_id, None, None, None, c, None, isinstance(result, tuple) and result[4])
            self._deferred.append((p, result, self.errors.drift_now()))
            return p
        return self._read(Pulse(self._pulse_id, None, None, None, c, None), result, None)

    def _read(self, p: Pulse, result, drift) -> Pulse:
        """Fill p's readings and truth from its noise-free result: BPM offset drift and scale
        errors (unchanged without them), BPM noise, validity."""
        bx, by, trans, truth, tracked = result
        bx, by = self.errors.read(bx, by, drift)
        rx, ry, valid = bpm_readings(bx, by, trans >= MIN_TRANSMISSION, self.lattice.n_bpms, self.bpm_resolution,
                                     self._noise)
        p.bpm_x, p.bpm_y, p.valid, p.truth, p.tracked = rx, ry, valid, truth, tracked
        for watch in self.watchers:
            watch(p)
        return p

    def flush(self) -> None:
        """Make the readings and truth of the deferred pulses (pulse(defer=True)), in pulse order.
        If it raises (a watcher's error), the pulses not read yet stay deferred for the next flush:
        none is lost, none made twice."""
        if not self._deferred:
            return
        items, self._deferred = self._deferred, []
        try:
            pending = [r for _, r, _ in items if not isinstance(r, tuple)]
            done = iter(resolve_pending(pending) if pending else ())
            items = [(p, r if isinstance(r, tuple) else next(done), d) for p, r, d in items]
        except BaseException:  # nothing read: the block stays deferred, whole and in order
            self._deferred = items + self._deferred
            raise
        for k, (p, result, drift) in enumerate(items):
            try:
                self._read(p, result, drift)
            except BaseException:  # (a watcher's error) the pulses not read yet stay deferred, resolved
                self._deferred = items[k + (p.truth is not None):] + self._deferred
                raise

    def track_truth(self) -> tuple[kernels.BpmOut, kernels.BeamState]:
        """Full tracking with the applied settings (truth only, no noise): BPM
        centroids (minus BPM offsets) and emittances, and the final bunch."""
        kx, ky = self.errors.applied_kicks(self._kx, self._ky)
        out, fin, _ = track(self.tracker, self.conditions, self.current_misalignment(), self.condition, kx, ky,
                            want_profile=True)
        return out, fin

    def final_truth_emittance(self, resume=None) -> tuple[float, float, object]:
        """(gamma eps_x, gamma eps_y [m rad], resume) at the line end for the applied
        settings, noise-free, from a track resumed from `resume` (pulse.final_truth_emittance)."""
        kx, ky = self.errors.applied_kicks(self._kx, self._ky)
        return final_truth_emittance(self.tracker, self.conditions, self.current_misalignment(), self.condition,
                                     kx, ky, resume, moving=self.ground is not None)

    def emittance_profile(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s at BPMs [m], gamma eps_x, gamma eps_y [m rad]) for the applied settings."""
        out, _ = self.track_truth()
        return self.lattice.bpm_s.copy(), out.emittance_x, out.emittance_y

    def initial_emittance(self) -> tuple[float, float]:
        _, e0 = self.conditions.longitudinal(self.condition)
        b = self.tracker.initial_beam(e0)
        z = np.zeros((e0.size, 2))
        return final_emittance(b.weight, e0, z, z, b.sigx, b.sigy)

    # ------------------------------------------------------------ design model
    def design_optics(self) -> DesignOptics:
        if self._design is None:
            self._design = design_optics(self.lattice, self.cfg)
        return self._design
