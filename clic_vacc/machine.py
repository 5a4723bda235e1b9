"""The virtual machine: lattice + misalignments + bunch, driven like a real linac.

A control program sets corrector kicks, bunch population, energy offset and
quadrupole chain scaling, then calls `pulse()`, which returns noisy BPM
readings and, kept apart, the simulation truth (true centroids,
transmission, final emittance, optionally the emittance along s).

Speed: for a fixed longitudinal condition (population, energy offset,
chain scaling) the transverse motion is exactly linear in the corrector
kicks, so the machine tracks the bunch once with the kicks at zero, computes
every corrector's response by tracking (`kernels.corrector_responses`) and
then evaluates pulses as base + R theta. A pulse whose centroids exceed
`linear_guard` is tracked in full instead, so beam loss (not linear) is
never hidden. `tests/test_machine.py` checks linear pulses against tracking.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from . import kernels
from .beam import ELECTRON_REST_ENERGY, correlated_energy_spread, make_bunch
from .config import MachineConfig, load_machine_config
from .errors import Misalignment
from .lattice import F_CHAIN, QUADRUPOLE, Lattice, build_lattice, slice_energy_gain
from .wakes import transverse_wake_matrix

MIN_TRANSMISSION = 0.5  # a BPM reading with less surviving charge is reported invalid
ENERGY_OFFSET_MODES = ("injection", "gradient")
MAX_CACHED_CONDITIONS = 8


class SettingError(ValueError):
    """A requested setting is invalid; the machine state is unchanged."""


@dataclass(frozen=True)
class Condition:
    """Longitudinal condition: everything the linear responses depend on."""

    population: float
    energy_offset: float
    energy_offset_mode: str
    gradient_scaling_end: float
    scale_f: float
    scale_d: float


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


@dataclass
class Pulse:
    pulse_id: int
    bpm_x: np.ndarray  # readings [m]: centroid - BPM offset + noise; NaN if invalid
    bpm_y: np.ndarray
    valid: np.ndarray  # bool per BPM
    condition: Condition
    truth: Truth
    tracked: bool = False  # True if fully tracked, False if from the exact linear model


@dataclass
class _LinearModel:
    base_x: np.ndarray
    base_y: np.ndarray
    resp_x: np.ndarray  # (n_bpm, n_quad)
    resp_y: np.ndarray
    final_base_x: np.ndarray  # (n_macro, 2) u, u'
    final_base_y: np.ndarray
    final_resp_x: np.ndarray  # (n_quad, n_macro, 2)
    final_resp_y: np.ndarray
    final_sigx: np.ndarray
    final_sigy: np.ndarray
    final_energy: np.ndarray
    weight: np.ndarray


@dataclass
class DesignOptics:
    """What the control room knows: design s, energy, Twiss, and model responses."""

    bpm_s: np.ndarray
    bpm_energy: np.ndarray
    quad_s: np.ndarray
    quad_energy: np.ndarray
    quad_chain: np.ndarray
    beta_x: np.ndarray  # at BPMs [m]
    beta_y: np.ndarray
    phase_x: np.ndarray  # at BPMs [rad], from the line entrance
    phase_y: np.ndarray
    quad_beta_x: np.ndarray
    quad_beta_y: np.ndarray


@dataclass
class _Settings:
    corrector_x: np.ndarray
    corrector_y: np.ndarray
    population: float
    energy_offset: float = 0.0
    energy_offset_mode: str = "injection"
    gradient_scaling_end: float = 0.0
    scale_f: float = 1.0
    scale_d: float = 1.0
    revision: int = 0


class Machine:
    """The virtual CLIC main linac.

    Parameters
    ----------
    cfg: a MachineConfig or a machine name ('A', 'B', 'C') / YAML path.
    seed: misalignment seed (ignored if `misalignment` is given); None = perfectly aligned.
    misalignment: a Misalignment or a path to one (.npz / .json).
    noise_seed: seed of the BPM noise stream (default: derived from `seed`).
    bpm_resolution: overrides the config's BPM resolution [m].
    """

    def __init__(self, cfg: MachineConfig | str = "A", seed: int | None = 0,
                 misalignment: Misalignment | str | None = None,
                 noise_seed: int | None = None, bpm_resolution: float | None = None):
        self.cfg = load_machine_config(cfg) if isinstance(cfg, str) else cfg
        self.bunch = make_bunch(self.cfg.bunch_length, self.cfg.cut_tail, self.cfg.cut_head,
                                self.cfg.n_slices, self.cfg.n_energies, self.cfg.energy_spread)
        self.lattice: Lattice = build_lattice(self.cfg, self.bunch)
        lat = self.lattice
        if isinstance(misalignment, str):
            misalignment = Misalignment.load(misalignment, lat)
        if misalignment is None:
            misalignment = Misalignment.random(self.cfg, lat, seed) if seed is not None else Misalignment.zero(lat)
        misalignment.check(lat)
        self.misalignment = misalignment
        self.seed = seed
        self.bpm_resolution = self.cfg.bpm_resolution if bpm_resolution is None else float(bpm_resolution)
        if not (math.isfinite(self.bpm_resolution) and self.bpm_resolution >= 0):
            raise SettingError("bpm_resolution must be finite and >= 0")
        ns = 0 if seed is None else int(seed)
        self._noise = np.random.Generator(np.random.PCG64(np.random.SeedSequence(
            [ns if noise_seed is None else int(noise_seed), 0xB9B])))
        self._settings = _Settings(np.zeros(lat.n_quads), np.zeros(lat.n_quads), self.cfg.bunch_population)
        self._cache: OrderedDict[Condition, _LinearModel] = OrderedDict()
        self._sigma_cache: dict[Condition, tuple[np.ndarray, np.ndarray]] = {}
        self._pulse_id = 0
        self._mslice = self.bunch.macro_slice().astype(np.int64)
        self._mweight = self.bunch.macro_weight()
        self._design: DesignOptics | None = None
        self._longitudinal_cache: dict[Condition, tuple] = {}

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

    # ---------------------------------------------------------------- settings
    @property
    def settings_revision(self) -> int:
        return self._settings.revision

    @property
    def condition(self) -> Condition:
        s = self._settings
        return Condition(s.population, s.energy_offset, s.energy_offset_mode,
                         s.gradient_scaling_end, s.scale_f, s.scale_d)

    def corrector_kicks(self) -> tuple[np.ndarray, np.ndarray]:
        """Applied corrector kicks (x, y) [rad, referred to the design energy]."""
        return self._settings.corrector_x.copy(), self._settings.corrector_y.copy()

    def set_corrector_kicks(self, x=None, y=None, indices=None) -> int:
        """Set corrector kicks [rad]; `indices` selects a subset (x/y then match it).

        Rejects NaN/inf, wrong lengths and values beyond corrector_limit
        without changing anything. Returns the new setpoint revision.
        """
        s = self._settings
        new = {}
        for plane, values, current in (("x", x, s.corrector_x), ("y", y, s.corrector_y)):
            if values is None:
                continue
            v = np.asarray(values, dtype=float)
            if indices is None:
                if v.shape != current.shape:
                    raise SettingError(f"corrector {plane}: expected {current.size} values, got {v.size}")
                target = v.copy()
            else:
                idx = np.asarray(indices, dtype=np.int64)
                if v.shape != idx.shape:
                    raise SettingError(f"corrector {plane}: {v.size} values for {idx.size} indices")
                if idx.size and (idx.min() < 0 or idx.max() >= current.size):
                    raise SettingError(f"corrector {plane}: index out of range 0..{current.size - 1}")
                target = current.copy()
                target[idx] = v
            if not np.all(np.isfinite(target)):
                raise SettingError(f"corrector {plane}: NaN or inf")
            if np.any(np.abs(target) > self.cfg.corrector_limit):
                raise SettingError(f"corrector {plane}: beyond the limit of {self.cfg.corrector_limit} rad")
            new[plane] = target
        if "x" in new:
            s.corrector_x = new["x"]
        if "y" in new:
            s.corrector_y = new["y"]
        if new:
            s.revision += 1
        return s.revision

    def set_bunch_population(self, population: float) -> int:
        """Bunch population [particles per bunch], 0 < N <= 2x nominal."""
        p = float(population)
        if not math.isfinite(p) or p <= 0 or p > 2.0 * self.cfg.bunch_population:
            raise SettingError(f"bunch population must be in (0, {2 * self.cfg.bunch_population:g}], got {population}")
        self._settings.population = p
        self._settings.revision += 1
        return self._settings.revision

    def set_energy_offset(self, delta: float, mode: str = "injection",
                          gradient_scaling_end: float | None = None) -> int:
        """Relative energy offset delta [1], |delta| <= 0.1.

        mode 'injection': the beam enters with E0 (1 + delta) (fades as 1/E);
        mode 'gradient': gradients upstream of `gradient_scaling_end` [m] are
        scaled by (1 + delta), so the offset grows along that part.
        """
        d = float(delta)
        if not math.isfinite(d) or abs(d) > 0.1:
            raise SettingError(f"energy offset must be finite with |delta| <= 0.1, got {delta}")
        if mode not in ENERGY_OFFSET_MODES:
            raise SettingError(f"energy offset mode must be one of {ENERGY_OFFSET_MODES}, got {mode!r}")
        end = self._settings.gradient_scaling_end if gradient_scaling_end is None else float(gradient_scaling_end)
        if not math.isfinite(end) or end < 0:
            raise SettingError("gradient_scaling_end must be finite and >= 0 m")
        s = self._settings
        s.energy_offset, s.energy_offset_mode, s.gradient_scaling_end = d, mode, end
        s.revision += 1
        return s.revision

    def set_quad_scaling(self, f: float = 1.0, d: float = 1.0) -> int:
        """Scale the F and D quadrupole chains (DFS: same way, WFS: opposite)."""
        vals = (float(f), float(d))
        if not all(math.isfinite(v) and 0.5 <= v <= 1.5 for v in vals):
            raise SettingError(f"quadrupole chain scaling must be within [0.5, 1.5], got {vals}")
        self._settings.scale_f, self._settings.scale_d = vals
        self._settings.revision += 1
        return self._settings.revision

    def reset_condition(self) -> int:
        """Nominal population, no energy offset, no chain scaling."""
        s = self._settings
        s.population, s.energy_offset, s.scale_f, s.scale_d = self.cfg.bunch_population, 0.0, 1.0, 1.0
        s.revision += 1
        return s.revision

    # --------------------------------------------------------------- internals
    def _longitudinal(self, c: Condition):
        """Kernel inputs fixed by the longitudinal condition (cached: every tracked pulse needs them)."""
        if c not in self._longitudinal_cache:
            if len(self._longitudinal_cache) >= 4 * MAX_CACHED_CONDITIONS:
                self._longitudinal_cache.clear()
            self._longitudinal_cache[c] = self._compute_longitudinal(c)
        return self._longitudinal_cache[c]

    def _compute_longitudinal(self, c: Condition):
        cfg, lat, b = self.cfg, self.lattice, self.bunch
        rf = slice_energy_gain(cfg.replace(longitudinal_wake=False), b, c.population,
                               cfg.gradient, cfg.structure_length)
        loss = rf - slice_energy_gain(cfg, b, c.population, cfg.gradient, cfg.structure_length)
        factor = np.ones(lat.n_structures)
        e0 = cfg.injection_energy * (1.0 + b.macro_energy_offset())
        if c.energy_offset_mode == "injection":
            e0 = e0 * (1.0 + c.energy_offset)
        else:
            factor[lat.struct_s < c.gradient_scaling_end] = 1.0 + c.energy_offset
        if cfg.transverse_wake:
            # per unit charge fraction, so the kernel can sum weight-scaled offsets
            wake = transverse_wake_matrix(b.z, c.population * b.slice_weight,
                                          cfg.iris_radius, cfg.cell_gap, cfg.cell_period) / b.slice_weight[None, :]
        else:
            wake = np.zeros((b.n_slices, b.n_slices))
        chain = np.where(lat.quad_chain == F_CHAIN, c.scale_f, c.scale_d)
        strength = lat.quad_k1l * lat.quad_energy * chain
        return rf, loss, factor, e0, wake, strength

    def _initial_state(self, e0):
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
        return sig[0], sig[1]

    def _track(self, c: Condition, cx, cy, misalignment: Misalignment, want_profile=False,
               want_snap=False, upto_bpm: int | None = None, aperture: float | None = None,
               track_sigma: bool = True):
        lat = self.lattice
        rf, loss, factor, e0, wake, strength = self._longitudinal(c)
        n = e0.size
        energy = e0.copy()
        x, xp, y, yp = (np.zeros(n) for _ in range(4))
        sigx, sigy = self._initial_state(e0)
        weight = self._mweight.copy()
        nb = lat.n_bpms
        out = {k: np.zeros(nb) for k in ("bx", "by", "bt", "ex", "ey")}
        snap = np.zeros((lat.n_quads, n)) if want_snap else np.zeros((1, 1))
        design_e = lat.quad_energy
        m = misalignment
        cl = lat.compiled()
        # a partial pulse stops at the last BPM read (views, no copies); it reports no
        # final emittance, so it skips the beam matrices (centroids do not depend on them)
        stop = cl.action_type.size if upto_bpm is None else int(cl.bpm_action[upto_bpm]) + 1
        final_drift = cl.final_drift if upto_bpm is None else 0.0
        kernels.track(cl.action_type[:stop], cl.action_pre[:stop], cl.action_index[:stop], final_drift,
                      lat.struct_length,
                      strength, m.quad_dx, m.quad_dy, cx * design_e, cy * design_e,
                      factor, m.struct_dx, m.struct_dy, rf, loss, wake,
                      m.bpm_dx, m.bpm_dy, self.cfg.iris_radius if aperture is None else aperture,
                      self._mslice, self.bunch.n_slices,
                      energy, x, xp, y, yp, sigx, sigy, weight,
                      0, track_sigma or want_profile, want_profile,
                      out["bx"], out["by"], out["bt"], out["ex"], out["ey"], snap, want_snap)
        final = dict(energy=energy, x=x, xp=xp, y=y, yp=yp, sigx=sigx, sigy=sigy, weight=weight)
        return out, final, snap

    def _linear_model(self, c: Condition) -> _LinearModel:
        if c in self._cache:
            self._cache.move_to_end(c)
            return self._cache[c]
        lat = self.lattice
        zero = np.zeros(lat.n_quads)
        # the linear model is the loss-free solution (exact where nothing is lost), so
        # its base is tracked without aperture; pulses that could lose beam are tracked
        out, fin, snap = self._track(c, zero, zero, self.misalignment, want_snap=True, aperture=1e300)
        rf, loss, factor, _e0, wake, strength = self._longitudinal(c)
        nb, nq, n = lat.n_bpms, lat.n_quads, self._mweight.size
        rx, ry = np.zeros((nb, nq)), np.zeros((nb, nq))
        fx, fy = np.zeros((nq, n, 2)), np.zeros((nq, n, 2))
        cl = lat.compiled()
        kernels.corrector_responses(cl.action_type, cl.action_pre, cl.action_index, cl.final_drift,
                                    lat.struct_length, cl.quad_action, strength, lat.quad_energy,
                                    factor, rf, loss, wake, self._mslice, self._mweight,
                                    self.bunch.n_slices, snap, nb, rx, ry, fx, fy)
        model = _LinearModel(out["bx"], out["by"], rx, ry,
                             np.stack([fin["x"], fin["xp"]], 1), np.stack([fin["y"], fin["yp"]], 1),
                             fx, fy, fin["sigx"], fin["sigy"], fin["energy"], fin["weight"])
        self._cache[c] = model
        while len(self._cache) > MAX_CACHED_CONDITIONS:
            self._cache.popitem(last=False)
        return model

    def _final_sigma(self, c: Condition):
        """Final beam matrices of every macroparticle for condition c (cached)."""
        if c in self._cache:
            return self._cache[c].final_sigx, self._cache[c].final_sigy
        if c not in self._sigma_cache:
            zero = np.zeros(self.lattice.n_quads)
            _, fin, _ = self._track(c, zero, zero, self.misalignment, aperture=1e300)
            self._sigma_cache[c] = (fin["sigx"], fin["sigy"])
            while len(self._sigma_cache) > 4 * MAX_CACHED_CONDITIONS:
                self._sigma_cache.pop(next(iter(self._sigma_cache)))
        return self._sigma_cache[c]

    def _final_emittance(self, weight, energy, ux, uy, sigx, sigy):
        ex = kernels.projected_emittance(weight, energy, ux[:, 0].copy(), ux[:, 1].copy(), sigx)
        ey = kernels.projected_emittance(weight, energy, uy[:, 0].copy(), uy[:, 1].copy(), sigy)
        return ex, ey

    # ------------------------------------------------------------------- pulse
    def pulse(self, profile: bool = False, force_tracking: bool = False,
              upto_bpm: int | None = None) -> Pulse:
        """One machine pulse: noisy BPM readings + simulation truth.

        profile=True also returns the emittance at every BPM (full tracking).
        upto_bpm: read only BPMs 0..upto_bpm (a control system reading a BPM
        subset); the others read NaN and the final-emittance truth is NaN.
        """
        c = self.condition
        s = self._settings
        lat, m = self.lattice, self.misalignment
        nb = lat.n_bpms
        if upto_bpm is not None:
            upto_bpm = int(upto_bpm)
            if not 0 <= upto_bpm < nb:
                raise SettingError(f"upto_bpm must be in 0..{nb - 1}")
            if upto_bpm == nb - 1:
                upto_bpm = None
        n_read = nb if upto_bpm is None else upto_bpm + 1
        tracked = profile or force_tracking or not self.cfg.linear_cache
        truth = None
        if not tracked:
            lm = self._linear_model(c)
            bx = lm.base_x[:n_read] + lm.resp_x[:n_read] @ s.corrector_x
            by = lm.base_y[:n_read] + lm.resp_y[:n_read] @ s.corrector_y
            # the linear model is exact while nothing is lost; large centroids hint at
            # losses (not linear), so such pulses are tracked instead
            if np.all(np.isfinite(bx)) and np.all(np.isfinite(by)) and \
                    max(np.max(np.abs(bx + m.bpm_dx[:n_read])), np.max(np.abs(by + m.bpm_dy[:n_read]))) \
                    < self.cfg.linear_guard:
                if upto_bpm is None:
                    ux = lm.final_base_x + np.tensordot(s.corrector_x, lm.final_resp_x, axes=(0, 0))
                    uy = lm.final_base_y + np.tensordot(s.corrector_y, lm.final_resp_y, axes=(0, 0))
                    ex, ey = self._final_emittance(lm.weight, lm.final_energy, ux, uy,
                                                   lm.final_sigx, lm.final_sigy)
                else:
                    ex = ey = float("nan")
                trans = np.ones(n_read)
                truth = Truth(bx + m.bpm_dx[:n_read], by + m.bpm_dy[:n_read], trans, ex, ey,
                              energy_spread_correlated=correlated_energy_spread(
                                  lm.final_energy, lm.weight, self.bunch.n_energies))
            else:
                tracked = True
        if tracked:
            # beam matrices depend only on the longitudinal condition (not on offsets,
            # kicks or losses): track them only for profiles, else take the cached ones
            out, fin, _ = self._track(c, s.corrector_x, s.corrector_y, m, want_profile=profile,
                                      upto_bpm=upto_bpm, track_sigma=profile)
            bx, by, trans = out["bx"][:n_read], out["by"][:n_read], out["bt"][:n_read]
            if upto_bpm is None:
                ux = np.stack([fin["x"], fin["xp"]], 1)
                uy = np.stack([fin["y"], fin["yp"]], 1)
                sigx, sigy = (fin["sigx"], fin["sigy"]) if profile else self._final_sigma(c)
                ex, ey = self._final_emittance(fin["weight"], fin["energy"], ux, uy, sigx, sigy)
                spread = correlated_energy_spread(fin["energy"], fin["weight"], self.bunch.n_energies)
            else:
                ex = ey = spread = float("nan")
            truth = Truth(bx + m.bpm_dx[:n_read], by + m.bpm_dy[:n_read], trans, ex, ey,
                          out["ex"][:n_read].copy() if profile else None,
                          out["ey"][:n_read].copy() if profile else None, spread)
        valid = trans >= MIN_TRANSMISSION
        rx = np.full(nb, np.nan)
        ry = np.full(nb, np.nan)
        noise = self.bpm_resolution
        if noise > 0:
            bx = bx + self._noise.normal(0.0, noise, n_read)
            by = by + self._noise.normal(0.0, noise, n_read)
        rx[:n_read] = np.where(valid, bx, np.nan)
        ry[:n_read] = np.where(valid, by, np.nan)
        valid_all = np.zeros(nb, dtype=bool)
        valid_all[:n_read] = valid
        self._pulse_id += 1
        return Pulse(self._pulse_id, rx, ry, valid_all, c, truth, tracked)

    def track_truth(self) -> tuple[dict, dict]:
        """Full tracking with the applied settings (truth only, no noise): (bpm, final) dicts."""
        s = self._settings
        out, fin, _ = self._track(self.condition, s.corrector_x, s.corrector_y, self.misalignment,
                                  want_profile=True)
        return out, fin

    def emittance_profile(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s at BPMs [m], gamma eps_x, gamma eps_y [m rad]) for the applied settings."""
        out, _ = self.track_truth()
        return self.lattice.bpm_s.copy(), out["ex"], out["ey"]

    def initial_emittance(self) -> tuple[float, float]:
        c = self.condition
        e0 = self._longitudinal(c)[3]
        sigx, sigy = self._initial_state(e0)
        z = np.zeros((e0.size, 2))
        return self._final_emittance(self._mweight, e0, z, z, sigx, sigy)

    # ------------------------------------------------------------ design model
    def design_optics(self) -> DesignOptics:
        if self._design is None:
            self._design = design_optics(self.lattice, self.cfg)
        return self._design



def _design_single_particle(lat: Lattice, cfg: MachineConfig, energy_offset, scale_f, scale_d,
                            mode, gradient_end):
    """Kernel inputs for one on-axis particle at the design energy (no wakes)."""
    factor = np.ones(lat.n_structures)
    e0 = np.array([cfg.injection_energy])
    if mode == "injection":
        e0 = e0 * (1.0 + energy_offset)
    else:
        factor[lat.struct_s < gradient_end] = 1.0 + energy_offset
    rf = np.array([lat.design_gain])
    loss = np.zeros(1)
    chain = np.where(lat.quad_chain == F_CHAIN, scale_f, scale_d)
    strength = lat.quad_k1l * lat.quad_energy * chain
    return factor, e0, rf, loss, strength


def design_response(lat: Lattice, cfg: MachineConfig, energy_offset=0.0, scale_f=1.0, scale_d=1.0,
                    mode="injection", gradient_end=0.0):
    factor, e0, rf, loss, strength = _design_single_particle(lat, cfg, energy_offset, scale_f, scale_d,
                                                             mode, gradient_end)
    quad_elem = np.flatnonzero(lat.element_type == QUADRUPOLE).astype(np.int64)
    cl = lat.compiled()
    # energy of the design particle at each quadrupole
    n_struct_before = np.searchsorted(np.flatnonzero(lat.element_type == 1), quad_elem)
    cum = np.concatenate([[0.0], np.cumsum(factor * rf[0])])
    snap = (e0[0] + cum[n_struct_before]).reshape(-1, 1)
    nb, nq = lat.n_bpms, lat.n_quads
    rx, ry = np.zeros((nb, nq)), np.zeros((nb, nq))
    fx, fy = np.zeros((nq, 1, 2)), np.zeros((nq, 1, 2))
    kernels.corrector_responses(cl.action_type, cl.action_pre, cl.action_index, cl.final_drift,
                                lat.struct_length, cl.quad_action, strength, lat.quad_energy, factor,
                                rf, loss, np.zeros((1, 1)), np.zeros(1, dtype=np.int64), np.ones(1), 1,
                                snap, nb, rx, ry, fx, fy)
    return rx, ry


def design_optics(lat: Lattice, cfg: MachineConfig) -> DesignOptics:
    """Twiss and phase of the design particle along the line (numpy, 2x2 matrices)."""
    et, el, ei = lat.element_type, lat.element_length, lat.element_index
    energy = cfg.injection_energy
    mats = [np.eye(2), np.eye(2)]
    out = {k: [] for k in ("bx", "by", "px", "py", "qbx", "qby")}
    twiss0 = lat.initial_twiss
    prev_phase = [0.0, 0.0]
    turns = [0.0, 0.0]

    def beta_phase(plane):
        b0, a0 = twiss0[plane]
        mm = mats[plane]
        # scale out adiabatic damping so the map is symplectic (det = 1)
        mm = mm / math.sqrt(abs(np.linalg.det(mm)))
        g0 = (1 + a0 ** 2) / b0
        beta = mm[0, 0] ** 2 * b0 - 2 * mm[0, 0] * mm[0, 1] * a0 + mm[0, 1] ** 2 * g0
        ph = math.atan2(mm[0, 1], mm[0, 0] * b0 - mm[0, 1] * a0)
        if ph < prev_phase[plane] - 1e-12:
            turns[plane] += 2.0 * math.pi
        prev_phase[plane] = ph
        return beta, ph + turns[plane]

    for e in range(et.size):
        t = et[e]
        if t == 0 and el[e] != 0.0:
            d = np.array([[1.0, el[e]], [0.0, 1.0]])
            mats = [d @ mm for mm in mats]
        elif t == 1:
            h = 0.5 * el[e]
            e_new = energy + lat.design_gain
            step = np.array([[1.0, h], [0.0, 1.0]]) @ np.diag([1.0, energy / e_new]) @ np.array([[1.0, h], [0.0, 1.0]])
            mats = [step @ mm for mm in mats]
            energy = e_new
        elif t == 2:
            q = ei[e]
            k = lat.quad_k1l[q] * lat.quad_energy[q] / energy
            mats = [np.array([[1.0, 0.0], [-k, 1.0]]) @ mats[0], np.array([[1.0, 0.0], [k, 1.0]]) @ mats[1]]
            bx, _ = beta_phase(0)
            by, _ = beta_phase(1)
            out["qbx"].append(bx)
            out["qby"].append(by)
        elif t == 3:
            bx, px = beta_phase(0)
            by, py = beta_phase(1)
            out["bx"].append(bx)
            out["by"].append(by)
            out["px"].append(px)
            out["py"].append(py)
    return DesignOptics(lat.bpm_s.copy(), lat.bpm_energy.copy(), lat.quad_s.copy(), lat.quad_energy.copy(),
                        lat.quad_chain.copy(), *(np.array(out[k]) for k in ("bx", "by", "px", "py", "qbx", "qby")))
