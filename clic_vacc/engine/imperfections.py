"""Operational errors of a machine in operation (issue 13 item 4; values and
sources: machines/profiles/operational.yaml, docs/operation.md).

Every error is a machine-file parameter, zero in the static machines A, B,
C; a zero error draws nothing and changes nothing, so those machines stay
bit-identical. Each error draws from its own random stream, seeded from the
machine seed and a tag of its own, so turning one on never changes the
draws of another.

Static per machine (drawn once):
  * BPM scale (gain) error g_j per BPM and plane, rms `bpm_scale_error_rms`:
    reading = (1 + g_j) (centroid - offset - drift) + noise.
  * corrector (mover) calibration error c_i per corrector and plane, rms
    `corrector_calibration_error_rms`: applied kick = (1 + c_i) x set kick;
    the readback shows the set kick, as a real machine's would.

  * quadrupole gradient error per quadrupole, relative, rms
    `quadrupole_gradient_error_rms`: strength k (1 + e_q) in the tracking
    (`tracking.Tracker`). It changes the optics, so the linear-model
    responses are this machine's own (model_cache.py keys on the kernel
    inputs by value: a machine with gradient errors builds, and stores, its
    own; about 3 s per condition on machine A). A corrector that is a
    quadrupole mover keeps its design kick per metre (the calibration error
    is its scale error); the correction's model knows only the design.

Per pulse (pulse n of the machine happens at n / PULSE_RATE s):
  * BPM offset drift: a random walk of every BPM's offset, both planes,
    `bpm_offset_drift` D [m/s^0.5]: a Gaussian step of rms D sqrt(1/50 s)
    per pulse, so the drift after n pulses has rms D sqrt(n / 50 s).
  * incoming beam jitter: the whole bunch enters offset by (x, x', y, y'),
    Gaussian, independent, rms `incoming_jitter_position` beam sizes
    sqrt(eps beta) and `incoming_jitter_angle` angular beam sizes
    sqrt(eps (1 + alpha^2) / beta) (design Twiss and geometric emittance at
    the injection energy). The transverse motion is linear in the initial
    centroid, so such a pulse stays a linear-model pulse: the response of
    the BPMs and the final macroparticles to each of the four offsets is
    tracked once per condition in the aligned machine (`IncomingResponse`)
    and added; the loss-free bound grows by the offsets' largest structure
    excursions. A pulse that is tracked starts with the offset bunch.
  * bunch-population jitter (relative, rms `bunch_population_jitter`) and
    energy jitter (relative offset of the incoming beam's energy, rms
    `energy_jitter`): they change the longitudinal condition, so a
    jittered pulse is not linear in them. Such a pulse is tracked, exactly,
    at its own condition (bench/imperfections.py, machine A: 16 ms with the
    box quiet, 118 ms at a load of 19, against 1-5 ms for a linear pulse):
    exact at every jitter level and no model to validate;
    the RF stays as set (the beam-loading compensation does not know the
    pulse's charge in advance). Its conditions are not cached.
"""
from __future__ import annotations

import dataclasses
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from .condition import Condition
from .config import MachineConfig
from .constants import ELECTRON_REST_ENERGY
from .ground_motion import PULSE_RATE
from .lattice import Lattice
from .misalignment import Misalignment

# the random stream of each error: SeedSequence([machine seed, tag])
STREAM_TAGS = {"bpm_scale": 0x6A1E, "corrector_calibration": 0xCA1B, "incoming_jitter": 0x1C0B,
               "bunch_population_jitter": 0xB0B1, "energy_jitter": 0xE0E1, "bpm_offset_drift": 0xD21F,
               "quadrupole_gradient": 0x96AD}
MAX_CONDITIONS = 8  # incoming-jitter responses kept (least recently used dropped)


def _stream(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), STREAM_TAGS[name]]))


@dataclass
class IncomingResponse:
    """Response to an initial centroid offset of the whole bunch, one condition.

    Columns 0, 1: per m of x (y) and per rad of x' (y')."""

    bpm_x: np.ndarray  # (n_bpm, 2) [m/m, m/rad]
    bpm_y: np.ndarray
    final_x: np.ndarray  # (2, n_macro, 2): (u, u') at the line end per unit offset
    final_y: np.ndarray
    reach: np.ndarray  # (4,) largest structure offset per unit x, x', y, y' over the line

    def bound(self, offset: np.ndarray) -> float:
        """Largest structure excursion [m] the offset (x, x', y, y') adds."""
        return float(np.abs(offset) @ self.reach)


@dataclass
class PulseBeam:
    """The incoming beam of one pulse, where it differs from the set one."""

    offset: np.ndarray | None  # (x [m], x' [rad], y [m], y' [rad]) of the whole bunch, or None
    condition: Condition | None  # the pulse's own condition (population jitter), or None
    energy_factor: float  # 1 + energy jitter [1]
    errors: "OperationalErrors"

    @property
    def longitudinal_changed(self) -> bool:
        return self.condition is not None or self.energy_factor != 1.0

    def longitudinal(self, tracker, c: Condition):
        """Kernel inputs and initial energies of this pulse (not cached)."""
        lon, e0 = tracker.longitudinal(self.condition if self.condition is not None else c)
        return lon, e0 * self.energy_factor

    def response(self, c: Condition, cache) -> IncomingResponse:
        return self.errors.incoming_response(c, cache)


class OperationalErrors:
    """The operational errors of one machine: static draws and per-pulse streams."""

    def __init__(self, cfg: MachineConfig, lattice: Lattice, seed: int | None):
        self.cfg = cfg
        self.lattice = lattice
        s = 0 if seed is None else int(seed)
        nb, nq = lattice.n_bpms, lattice.n_quads
        self.bpm_gain_x = self.bpm_gain_y = None
        if cfg.bpm_scale_error_rms > 0:
            rng = _stream(s, "bpm_scale")
            self.bpm_gain_x = rng.normal(0.0, cfg.bpm_scale_error_rms, nb)
            self.bpm_gain_y = rng.normal(0.0, cfg.bpm_scale_error_rms, nb)
        self.calibration_x = self.calibration_y = None
        if cfg.corrector_calibration_error_rms > 0:
            rng = _stream(s, "corrector_calibration")
            self.calibration_x = rng.normal(0.0, cfg.corrector_calibration_error_rms, nq)
            self.calibration_y = rng.normal(0.0, cfg.corrector_calibration_error_rms, nq)
        self.gradient_errors = None
        if cfg.quadrupole_gradient_error_rms > 0:
            self.gradient_errors = _stream(s, "quadrupole_gradient").normal(0.0, cfg.quadrupole_gradient_error_rms, nq)
        self.incoming_jitter = cfg.incoming_jitter_position > 0 or cfg.incoming_jitter_angle > 0
        self.drift = cfg.bpm_offset_drift > 0
        self._jitter_rng = _stream(s, "incoming_jitter")
        self._population_rng = _stream(s, "bunch_population_jitter")
        self._energy_rng = _stream(s, "energy_jitter")
        self._drift_rng = _stream(s, "bpm_offset_drift")
        self.drift_x = np.zeros(nb)  # BPM offset drift [m] since pulse 0
        self.drift_y = np.zeros(nb)
        self.pulses = 0
        self.last_beam: PulseBeam | None = None  # the newest pulse's beam (for logs and tests)
        self.beam_sizes = injection_beam_sizes(cfg, lattice)
        self._incoming: OrderedDict[Condition, IncomingResponse] = OrderedDict()

    @property
    def per_pulse_beam(self) -> bool:
        """Whether pulses differ in their incoming beam (jitter of any kind)."""
        c = self.cfg
        return self.incoming_jitter or c.bunch_population_jitter > 0 or c.energy_jitter > 0

    # ----------------------------------------------------------- correctors
    def applied_kicks(self, kx: np.ndarray, ky: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The kicks the correctors apply [rad] for set kicks kx, ky (the same arrays without error)."""
        if self.calibration_x is None:
            return kx, ky
        return kx * (1.0 + self.calibration_x), ky * (1.0 + self.calibration_y)

    # ---------------------------------------------------------------- pulse
    def next_pulse(self, c: Condition) -> PulseBeam | None:
        """Advance machine time by one pulse: the drift's step and this pulse's beam (None: as set)."""
        self.pulses += 1
        cfg = self.cfg
        if self.drift:
            step = cfg.bpm_offset_drift * np.sqrt(1.0 / PULSE_RATE)
            nb = self.lattice.n_bpms
            self.drift_x += self._drift_rng.normal(0.0, step, nb)
            self.drift_y += self._drift_rng.normal(0.0, step, nb)
        if not self.per_pulse_beam:
            self.last_beam = None
            return None
        offset = None
        if self.incoming_jitter:
            r = self._jitter_rng.normal(0.0, 1.0, 4)  # x, x', y, y': always four, so the levels are independent
            level = np.array([cfg.incoming_jitter_position, cfg.incoming_jitter_angle] * 2)
            offset = r * level * self.beam_sizes
        cond = None
        if cfg.bunch_population_jitter > 0:
            f = 1.0 + self._population_rng.normal(0.0, cfg.bunch_population_jitter)
            cond = dataclasses.replace(c, population=c.population * max(f, 0.0))
        factor = 1.0
        if cfg.energy_jitter > 0:
            factor = 1.0 + float(self._energy_rng.normal(0.0, cfg.energy_jitter))
        self.last_beam = PulseBeam(offset, cond, factor, self)
        return self.last_beam

    def drift_now(self):
        """The BPM offset drift of this moment (x, y) [m], a copy (None without drift): for a
        pulse read later (Machine.pulse(defer=True))."""
        return (self.drift_x.copy(), self.drift_y.copy()) if self.drift else None

    def read(self, bx: np.ndarray, by: np.ndarray, drift=None) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free BPM readings [m] from centroid - offset: drift subtracted (`drift`: a
        `drift_now` of the pulse's moment; default now), gain applied."""
        n = bx.size
        if self.drift:
            dx, dy = (self.drift_x, self.drift_y) if drift is None else drift
            bx = bx - dx[:n]
            by = by - dy[:n]
        if self.bpm_gain_x is not None:
            bx = (1.0 + self.bpm_gain_x[:n]) * bx
            by = (1.0 + self.bpm_gain_y[:n]) * by
        return bx, by

    # ------------------------------------------------- incoming responses
    def incoming_response(self, c: Condition, cache) -> IncomingResponse:
        """The response to an initial offset under condition c (tracked once, kept LRU)."""
        r = self._incoming.get(c)
        if r is not None:
            self._incoming.move_to_end(c)
            return r
        r = build_incoming_response(cache.tracker, *cache.longitudinal(c), self.beam_sizes)
        self._incoming[c] = r
        while len(self._incoming) > MAX_CONDITIONS:
            self._incoming.popitem(last=False)
        return r


def injection_beam_sizes(cfg: MachineConfig, lattice: Lattice) -> np.ndarray:
    """(sigma_x [m], sigma_x' [rad], sigma_y, sigma_y') of the design beam at injection."""
    gamma = cfg.injection_energy / ELECTRON_REST_ENERGY
    out = []
    for plane, emit in ((0, cfg.emittance_x), (1, cfg.emittance_y)):
        beta, alpha = lattice.initial_twiss[plane]
        geo = emit / gamma
        out += [np.sqrt(geo * beta), np.sqrt(geo * (1.0 + alpha ** 2) / beta)]
    return np.array(out)


def build_incoming_response(tracker, lon, e0: np.ndarray, sizes: np.ndarray) -> IncomingResponse:
    """Track the aligned machine, zero kicks, without aperture, from a one-beam-size
    offset of the bunch in each of x, x', y, y' (four tracks, so each column's
    reach is its own plane's): by linearity the responses per unit offset."""
    lat = tracker.lattice
    zero_mis = Misalignment.zero(lat)
    zero = np.zeros(lat.n_quads)
    bpm, fin_u, reach = [], [], np.zeros(4)
    for k in range(4):
        initial = np.zeros(4)
        initial[k] = sizes[k]
        out, fin, _ = tracker.track(lon, e0, zero, zero, zero_mis, aperture=1e300, track_sigma=False, initial=initial)
        bpm.append((out.x if k < 2 else out.y) / sizes[k])
        u = np.stack([fin.x, fin.xp], 1) if k < 2 else np.stack([fin.y, fin.yp], 1)
        fin_u.append(u / sizes[k])
        reach[k] = float(np.max(out.max_offset)) / sizes[k]  # the other plane stays at zero
    return IncomingResponse(np.stack(bpm[:2], 1), np.stack(bpm[2:], 1), np.stack(fin_u[:2]), np.stack(fin_u[2:]),
                            reach)


__all__ = ["IncomingResponse", "OperationalErrors", "PulseBeam", "STREAM_TAGS", "build_incoming_response",
           "injection_beam_sizes"]
