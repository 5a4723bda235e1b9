"""The exact linear model of a machine whose offsets move (ground motion).

A pulse of a fixed longitudinal condition is base + R theta (linear_model.py),
the base tracked once with the offsets of that moment. R does not depend on
any offset (the transverse motion is linear, and energies do not depend on
it), so as the offsets move only the base changes, and by element type:

* quadrupole offset d: the kernel's kick k1l E_d / E (y - d) makes d act like
  a corrector kick theta = -/+ quad_strength d / (E_design kick_scale)
  (x: +, y: -; `equivalent_kicks`), so the base moves by R theta_eq: exact
  (to rounding), every pulse, at no extra cost (the kicks handed to the
  affine product are kicks + theta_eq);
* BPM offset d: the reading is centroid - d: exact, every pulse;
* structure offset d: acts only through the transverse wake (a structure has
  no focusing here), a slice-dependent kick without a corrector equivalent.
  Two tools: `rebase` re-tracks the zero-kick base with the offsets of the
  moment (one full track); `StructureResponse` tracks, once per condition,
  the response to piecewise-linear structure displacements with nodes at the
  quadrupoles (2 tracks per node) and `refresh_structures` applies it to the
  structures' motion since the rebase (least-squares node values; exact for a
  displacement linear between nodes). What is left out is (a) the motion
  since the last refresh and (b) the short-wavelength remainder the hat
  basis cannot represent.

The error bound (what the tests check). A left-out reading error at BPM j is
linear in the structures' ATL increments since the rebase (or refresh); with
ATL those are a Brownian motion along s of variance A tau per metre, so the
error is Gaussian with rms sqrt(A tau) h_j, h_j a constant of the machine
and condition: `structure_error_scale` measures h = max_j h_j by tracking
random unit ATL patterns, without the response (h_coherent) or after its
correction (h_residual). Renewed every K pulses before the pulse is read, a
reading is at most K - 1 pulses (tau = (K - 1) / f_rep) stale, and requiring
z h sqrt(A (K - 1) / f_rep) <= fraction * sigma_BPM gives

    K = 1 + floor(f_rep (fraction sigma_BPM / (z h))^2 / A)      (`block_pulses`)

(z = 5 standard deviations covers the maximum over ~2000 BPMs and a block's
pulses and the sampling error of h). With a StructureResponse,
`refresh_schedule` splits the budget: refresh every M pulses (h_coherent),
rebase every K (h_residual). The bound is statistical, not a worst case:
the same kind of statement the ATL law itself makes. Measured (machine A
cut at 20 GeV, seed 1, nominal condition): h_coherent 4.1, h_residual 0.011
m per sqrt(m^2/m) (nodes at every quadrupole); for 10 % of 100 nm at 5
sigma a quiet site (A = 1e-18 m^2/(s m)) needs a rebase every 12 pulses
without the response; with it a refresh every 3 and a rebase every 4e5
pulses. Full machine A: h_coherent 4.7, h_residual 0.012 (docs/operation.md).

The loss-free test of linear_model.py stays valid if the machine hands it
kicks + theta_eq (quadrupole motion is then counted exactly) and adds
`structure_shift()` (the largest structure motion since the rebase, which
moves the structure axis under the bunch) plus the error bound above (the
bunch's own wake-induced motion) to the reach.
"""
from __future__ import annotations

import math

import numpy as np

from . import kernels
from .misalignment import Misalignment
from .ground_motion import PULSE_RATE
from .linear_model import LinearModel, Reach
from .tracking import Tracker


def equivalent_kicks(quad_energy: np.ndarray, lon: kernels.Longitudinal, dq_x, dq_y) -> tuple[np.ndarray, np.ndarray]:
    """Corrector kicks [rad at the design energy] with the effect of quadrupole offset
    changes dq_x, dq_y [m] under condition `lon` (exact: same 1/E form in the kernel)."""
    scale = lon.quad_strength / (quad_energy * lon.kick_scale)
    return scale * np.asarray(dq_x, dtype=float), -scale * np.asarray(dq_y, dtype=float)


class StructureResponse:
    """Exact response of the BPM readings and the final bunch to structure motion on a
    hat basis: piecewise-linear displacement patterns with nodes at every `every`-th
    quadrupole (and the last structure), one track per node and plane (linear, no
    aperture). A structure displacement d is represented by its values at the nodes
    (interpolated); the response of that representation is exact, only the remainder
    d - (its hat interpolation), the short-wavelength part, is left out. Under ATL the
    remainder is a Brownian bridge between nodes: small and uncorrelated from one node
    interval to the next, so its effect on the orbit is far smaller than the coherent
    long-wavelength motion's (`structure_error_scale` with this response measures it)."""

    UNIT = 1e-6  # [m] amplitude of the tracked patterns (linear: divided out)

    def __init__(self, tracker: Tracker, lon: kernels.Longitudinal, e0: np.ndarray, mis: Misalignment,
                 every: int = 1, tracked: dict | None = None):
        """tracked: the tracked responses of an earlier build of this design and condition
        (`arrays()`: from the disk cache, shared_structures) instead of tracking them here."""
        lat = tracker.lattice
        self.every = int(every)
        if self.every < 1:
            raise ValueError("StructureResponse: every must be >= 1")
        nodes = lat.quad_s[::self.every]
        if lat.n_structures and lat.struct_s.max() > nodes[-1]:
            nodes = np.append(nodes, lat.struct_s.max())
        self.node_s = nodes
        n, nb, nm = nodes.size, lat.n_bpms, tracker.n_macro
        if tracked is not None:
            self.resp_t = [tracked["resp_t_x"], tracked["resp_t_y"]]
            self.final = [tracked["final_x"], tracked["final_y"]]
            if self.resp_t[0].shape != (n, nb) or self.final[0].shape != (n, nm, 2):
                raise ValueError("StructureResponse: tracked responses of another shape")
            self.tracks = 0
        else:
            zero = np.zeros(lat.n_quads)
            base, fin0, _ = tracker.track(lon, e0, zero, zero, mis, aperture=1e300, track_sigma=False)
            self.resp_t = [np.zeros((n, nb)), np.zeros((n, nb))]  # node-major: kernels.affine
            self.final = [np.zeros((n, nm, 2)), np.zeros((n, nm, 2))]
            f0 = (np.stack([fin0.x, fin0.xp], 1), np.stack([fin0.y, fin0.yp], 1))
            for j in range(n):
                hat = np.interp(lat.struct_s, nodes, np.eye(1, n, j)[0]) * self.UNIT
                for p, field in ((0, "struct_dx"), (1, "struct_dy")):
                    moved = Misalignment(*mis._replace(**{field: getattr(mis, field) + hat}))
                    out, fin, _ = tracker.track(lon, e0, zero, zero, moved, aperture=1e300, track_sigma=False)
                    self.resp_t[p][j] = ((out.x - base.x) if p == 0 else (out.y - base.y)) / self.UNIT
                    u = np.stack([fin.x, fin.xp], 1) if p == 0 else np.stack([fin.y, fin.yp], 1)
                    self.final[p][j] = (u - f0[p]) / self.UNIT
            self.tracks = 2 * n
        # per node the largest reading response [m/m]: sum_j |c_j| col_max[j] bounds a correction's
        # largest reading without making it (StructureCorrection.size_bound)
        self.col_max = [np.max(np.abs(r), axis=1, initial=0.0) for r in self.resp_t]
        # least-squares node values: every structure weighs on the two nodes around it
        # (hat weights 1 - w, w; beyond the end nodes the hat is constant, weight 1)
        s = lat.struct_s
        j = np.clip(np.searchsorted(nodes, s, side="right") - 1, 0, max(n - 2, 0))
        if n > 1:
            w = np.clip((s - nodes[j]) / (nodes[j + 1] - nodes[j]), 0.0, 1.0)
        else:
            w = np.zeros(s.size)
        self._node_a, self._node_b, self._w = j, np.minimum(j + 1, n - 1), w
        band = np.zeros((2, n))  # upper form for solveh_banded: band[0, 1:] off-diagonal, band[1] diagonal
        np.add.at(band[1], j, (1.0 - w) ** 2)
        np.add.at(band[1], self._node_b, w ** 2)
        if n > 1:
            np.add.at(band[0], j + 1, (1.0 - w) * w)
        band[1][band[1] == 0.0] = 1.0  # a node no structure sees keeps the value 0
        self._band = band
        self._rhs_index = np.concatenate([self._node_a, self._node_b])  # the normal equations' right side

    def arrays(self) -> dict[str, np.ndarray]:
        """The tracked responses (what `tracked` takes back)."""
        return dict(resp_t_x=self.resp_t[0], resp_t_y=self.resp_t[1], final_x=self.final[0], final_y=self.final[1])

    def coefficients(self, d_struct) -> np.ndarray:
        """Node values [m] of a structure displacement d [m]: its least-squares fit by the
        hat basis (exact when d is piecewise linear between the nodes)."""
        from scipy.linalg import solveh_banded

        d = np.asarray(d_struct, dtype=float)
        # each node's sum over its structures, left weights then right, in structure order
        rhs = np.bincount(self._rhs_index, np.concatenate([(1.0 - self._w) * d, self._w * d]),
                          minlength=self.node_s.size)
        return solveh_banded(self._band, rhs)

    def add_readings(self, plane: int, d_struct, n: int, out: np.ndarray) -> None:
        """out[:n] += the readings' response to structure displacement d [m] (plane 0 x, 1 y)."""
        c = self.coefficients(d_struct)
        add = np.empty(n)
        kernels.affine(np.zeros(self.resp_t[plane].shape[1]), self.resp_t[plane], c, n, add)
        out += add

    def add_final(self, plane: int, d_struct, u: np.ndarray) -> None:
        """u += the final (u, u') response to structure displacement d [m]."""
        c = self.coefficients(d_struct)
        add = np.empty_like(u)
        kernels.affine_final(np.zeros_like(u), self.final[plane], c, add)
        u += add


class StructureCorrection:
    """One refresh's structure correction: the node values (x, y) [m] of the structures'
    motion since the rebase, and its response (readings x, y [m], final (u, u') x, y)
    made on first use (`arrays`) or batched with other refreshes' (`resolve_corrections`):
    a block of deferred pulses (Machine.pulse(defer=True)) makes its refreshes' products
    together, each with the bits of its own product. `size()` [m] bounds the largest reading
    correction for the loss-free test: from the node values alone (sum_j |c_j| max_i |S_ji|,
    either plane; on full A about 80 times the exact value) while that bound is at most
    EXACT_ABOVE, so the test does not wait for the products; above it the exact largest
    value (the products made now), so the bound's looseness moves the test by 10 um at most."""

    EXACT_ABOVE = 1e-5  # [m]: 0.4 % of the 2.6 mm iris of machine A

    __slots__ = ("sr", "coeffs", "size_bound", "_arrays")

    def __init__(self, sr: StructureResponse, cx: np.ndarray, cy: np.ndarray):
        self.sr, self.coeffs = sr, (cx, cy)
        self.size_bound = float(max(np.dot(np.abs(cx), sr.col_max[0]), np.dot(np.abs(cy), sr.col_max[1])))
        self._arrays = None

    def size(self) -> float:
        """A bound [m] on the largest reading correction (see the class)."""
        if self.size_bound <= self.EXACT_ABOVE:
            return self.size_bound
        a = self.arrays()
        return float(max(np.max(np.abs(a[0]), initial=0.0), np.max(np.abs(a[1]), initial=0.0)))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(readings x, readings y, final x, final y) of the correction."""
        if self._arrays is None:
            resolve_corrections([self])
        return self._arrays


def resolve_corrections(corrections) -> None:
    """Make the products of the StructureCorrections not made yet, batched per response
    (kernels.affine_many / affine_final_many: each with the bits of its own product)."""
    groups: dict = {}
    seen: set = set()  # a correction shared by several pulses of the block is made once
    for c in corrections:
        if c is not None and c._arrays is None and id(c) not in seen:
            seen.add(id(c))
            groups.setdefault(id(c.sr), []).append(c)
    for members in groups.values():
        sr, b = members[0].sr, len(members)
        nb, fin_shape = sr.resp_t[0].shape[1], sr.final[0].shape[1:]
        out = []
        for p in range(2):
            kicks = np.stack([c.coeffs[p] for c in members])
            readings, final = np.empty((b, nb)), np.empty((b,) + fin_shape)
            kernels.affine_many(np.zeros((b, nb)), sr.resp_t[p], kicks, nb, readings)
            kernels.affine_final_many(np.zeros((b,) + fin_shape), sr.final[p], kicks, final)
            out.append((readings, final))
        for r, c in enumerate(members):
            c._arrays = (out[0][0][r], out[1][0][r], out[0][1][r], out[1][1][r])


class MovingBase:
    """The base of one condition's linear model, moved with the offsets.

    Integration (Machine): keep one per cached condition, next to its
    LinearModel; on every pulse call `readings(kx, ky, mis, n)` (and
    `final_coordinates` for the truth) instead of the affine products on
    lm.base_*; call `rebase(mis)` when `due(pulse_index)` says the block is
    over (or whenever the machine is idle); `mis` is the machine's current
    misalignment (static + GroundMotion.offsets)."""

    def __init__(self, tracker: Tracker, lon: kernels.Longitudinal, e0: np.ndarray, lm: LinearModel,
                 reference: Misalignment, structures: StructureResponse | None = None):
        self.tracker, self.lon, self.e0, self.lm = tracker, lon, e0, lm
        self.structures = structures  # None: structure motion only through rebases
        self.quad_energy = tracker.lattice.quad_energy
        self.reference = reference  # the offsets the base was tracked with
        self.base_x, self.base_y = lm.base_x, lm.base_y
        self.final_base_x, self.final_base_y = lm.final_base_x, lm.final_base_y
        self.reach = lm.base_reach  # the base as a loss-free reference (linear_model.Reach)
        self.rebases = 0
        self.rebased_at = 0  # pulse index of the last rebase
        self.refreshes = 0
        self.refreshed_at = 0  # pulse index of the last structure-correction refresh
        self._struct_corr = None  # StructureCorrection of the last refresh, or None

    def rebase(self, mis: Misalignment, pulse_index: int = 0) -> None:
        """Re-track the zero-kick base with the offsets `mis` (one track, no aperture)."""
        zero = np.zeros(self.tracker.lattice.n_quads)
        out, fin, _ = self.tracker.track(self.lon, self.e0, zero, zero, mis, aperture=1e300, track_sigma=False)
        self.base_x, self.base_y = out.x.copy(), out.y.copy()
        self.final_base_x, self.final_base_y = np.stack([fin.x, fin.xp], 1), np.stack([fin.y, fin.yp], 1)
        self.reach = Reach.from_track(zero, zero, out.max_offset, None)
        self.reference = Misalignment(*(a.copy() for a in mis))
        self.rebases += 1
        self.rebased_at = int(pulse_index)
        self._struct_corr = None  # the structures' motion since the rebase is zero
        self.refreshed_at = int(pulse_index)

    def due(self, pulse_index: int, block: int) -> bool:
        """Whether a block of `block` pulses has passed since the last rebase."""
        return int(pulse_index) - self.rebased_at >= int(block)

    def refresh_due(self, pulse_index: int, every: int) -> bool:
        """Whether `every` pulses have passed since the last refresh (or rebase)."""
        return int(pulse_index) - self.refreshed_at >= int(every)

    def total_kicks(self, kicks_x, kicks_y, mis: Misalignment) -> tuple[np.ndarray, np.ndarray]:
        """Corrector kicks plus the quadrupoles' motion since the rebase as kicks [rad]."""
        ref = self.reference
        tx, ty = equivalent_kicks(self.quad_energy, self.lon, mis.quad_dx - ref.quad_dx, mis.quad_dy - ref.quad_dy)
        return np.asarray(kicks_x, dtype=float) + tx, np.asarray(kicks_y, dtype=float) + ty

    def readings(self, kicks_x, kicks_y, mis: Misalignment, n_read: int | None = None, total=None):
        """Noise-free BPM centroids minus BPM offsets [m], the first n_read BPMs
        (total: total_kicks(kicks_x, kicks_y, mis) if the caller has them)."""
        n = self.base_x.size if n_read is None else int(n_read)
        kx, ky = self.total_kicks(kicks_x, kicks_y, mis) if total is None else total
        bx, by = np.empty(n), np.empty(n)
        kernels.affine(self.base_x, self.lm.resp_x.T, kx, n, bx)
        kernels.affine(self.base_y, self.lm.resp_y.T, ky, n, by)
        return self.finish_readings(bx, by, mis, self.reference, self._struct_corr)

    @staticmethod
    def finish_readings(bx, by, mis: Misalignment, reference: Misalignment, struct_corr):
        """The centroids from the base's affine product (bx, by, in place) minus the BPMs' motion
        since the rebase (`reference`) plus the structure correction of the moment (`struct_corr`,
        a StructureCorrection or None: the base's at the pulse; a deferred pulse keeps its own)."""
        n = bx.size
        bx -= mis.bpm_dx[:n] - reference.bpm_dx[:n]
        by -= mis.bpm_dy[:n] - reference.bpm_dy[:n]
        if struct_corr is not None:
            corr = struct_corr.arrays()
            bx += corr[0][:n]
            by += corr[1][:n]
        return bx, by

    def final_coordinates(self, kicks_x, kicks_y, mis: Misalignment, total=None):
        """Final (u, u') of every macroparticle, x and y, for the emittance truth."""
        kx, ky = self.total_kicks(kicks_x, kicks_y, mis) if total is None else total
        ux, uy = np.empty_like(self.final_base_x), np.empty_like(self.final_base_y)
        kernels.affine_final(self.final_base_x, self.lm.final_resp_x, kx, ux)
        kernels.affine_final(self.final_base_y, self.lm.final_resp_y, ky, uy)
        return self.finish_final(ux, uy, self._struct_corr)

    @staticmethod
    def finish_final(ux, uy, struct_corr):
        """The final bunch from the base's affine product (in place) plus the structure correction."""
        if struct_corr is not None:
            corr = struct_corr.arrays()
            ux += corr[2]
            uy += corr[3]
        return ux, uy

    def refresh_structures(self, mis: Misalignment, pulse_index: int = 0) -> None:
        """Recompute the structure correction (hat-basis response to the structures'
        motion since the rebase, readings and final bunch) for the offsets `mis`;
        used until the next refresh (a no-op without a StructureResponse)."""
        self.refreshed_at = int(pulse_index)
        if self.structures is None:
            return
        ref, sr = self.reference, self.structures
        # the node values now, the products when first read (batched over a deferred block)
        self._struct_corr = StructureCorrection(sr, sr.coefficients(mis.struct_dx - ref.struct_dx),
                                                sr.coefficients(mis.struct_dy - ref.struct_dy))
        self.refreshes += 1

    def correction_size(self) -> float:
        """A bound [m] on the largest structure correction of the readings (the orbit's
        wake-driven motion since the rebase, as far as the refresh knows it;
        StructureCorrection.size): part of the loss-free bound."""
        return 0.0 if self._struct_corr is None else self._struct_corr.size()

    def structure_shift(self, mis: Misalignment) -> float:
        """Largest structure motion [m] since the rebase, either plane."""
        ref = self.reference
        if mis.struct_dx.size == 0:
            return 0.0
        return float(max(np.max(np.abs(mis.struct_dx - ref.struct_dx)), np.max(np.abs(mis.struct_dy - ref.struct_dy))))


def structure_error_scale(tracker: Tracker, lon: kernels.Longitudinal, e0: np.ndarray, mis: Misalignment,
                          n_samples: int = 16, seed: int = 0,
                          structures: StructureResponse | None = None) -> float:
    """h_max: the largest rms BPM reading error [m per sqrt(m^2/m)] per sqrt(A tau) from
    structure ATL motion left out of the base, both planes, by tracking n_samples random
    structure patterns with A tau = 1e-12 m^2/m (linear: scaled back). With `structures`,
    the error left after its hat-basis correction (what a MovingBase with it leaves out)."""
    lat = tracker.lattice
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x57E]))
    zero = np.zeros(lat.n_quads)
    base, _, _ = tracker.track(lon, e0, zero, zero, mis, aperture=1e300, track_sigma=False)
    bx0, by0 = base.x.copy(), base.y.copy()
    unit = 1e-12  # A tau of the patterns [m^2/m]
    order = np.argsort(lat.struct_s, kind="stable")
    ds = np.diff(lat.struct_s[order], prepend=0.0)
    sq = np.zeros(lat.n_bpms)
    for _ in range(int(n_samples)):
        pat = []
        for _p in range(2):
            d = np.empty(lat.n_structures)
            d[order] = np.cumsum(rng.standard_normal(ds.size) * np.sqrt(unit * ds))
            pat.append(d)
        moved = mis._replace(struct_dx=mis.struct_dx + pat[0], struct_dy=mis.struct_dy + pat[1])
        out, _, _ = tracker.track(lon, e0, zero, zero, Misalignment(*moved), aperture=1e300, track_sigma=False)
        ex, ey = out.x - bx0, out.y - by0
        if structures is not None:
            structures.add_readings(0, -pat[0], ex.size, ex)
            structures.add_readings(1, -pat[1], ey.size, ey)
        sq += np.maximum(ex ** 2, ey ** 2)
    return float(np.sqrt(np.max(sq) / n_samples) / math.sqrt(unit))


def block_pulses(atl_coefficient: float, h_max: float, bpm_resolution: float, fraction: float = 0.1,
                 z: float = 5.0, rate: float = PULSE_RATE, max_block: int = 10 ** 9) -> int:
    """K: rebase (or refresh) every K pulses, at the pulse before it is read, so that a
    reading is at most K - 1 pulses stale: z h_max sqrt(A (K - 1) / rate) <= fraction * sigma."""
    if atl_coefficient <= 0.0 or h_max <= 0.0:
        return int(max_block)
    if bpm_resolution <= 0.0:
        return 1
    k = 1.0 + rate * (fraction * bpm_resolution / (z * h_max)) ** 2 / atl_coefficient
    return int(max(1, min(max_block, math.floor(k))))


def block_error_bound(atl_coefficient: float, h_max: float, block: int, z: float = 5.0,
                      rate: float = PULSE_RATE) -> float:
    """z h_max sqrt(A (block - 1) / rate) [m]: the stated bound on a reading's error when
    the base (or correction) is renewed every `block` pulses before the reading."""
    return z * h_max * math.sqrt(max(atl_coefficient, 0.0) * max(int(block) - 1, 0) / rate)


def refresh_schedule(atl_coefficient: float, h_coherent: float, h_residual: float, bpm_resolution: float,
                     fraction: float = 0.1, z: float = 5.0, rate: float = PULSE_RATE) -> tuple[int, int]:
    """(M, K) for a MovingBase with a StructureResponse: refresh the structure correction
    every M pulses and rebase every K (each before the pulse is read), each error term held
    to half the budget: z h_coherent sqrt(A (M - 1) / rate) <= fraction sigma / 2 (the
    motion since the last refresh, uncorrected: h_coherent is structure_error_scale without
    the response) and z h_residual sqrt(A (K - 1) / rate) <= fraction sigma / 2 (what the
    hat basis leaves out)."""
    m = block_pulses(atl_coefficient, h_coherent, bpm_resolution, fraction / 2.0, z, rate)
    k = block_pulses(atl_coefficient, h_residual, bpm_resolution, fraction / 2.0, z, rate)
    return m, max(k, m)


# Structure responses and their error scales depend only on the design and the condition (linear in
# every offset): shared by every machine of a process, keyed by `structure_key` (the linear-model key and more), and
# across processes through the linear-model cache's directory (model_cache.disk_arrays).
_SHARED_STRUCTURES: dict = {}
MAX_SHARED_STRUCTURES = 8
STRUCTURE_FORMAT = 1
_ARRAY_NAMES = ("resp_t_x", "resp_t_y", "final_x", "final_y", "error_scales")


def structure_key(tracker: Tracker, lon: kernels.Longitudinal, e0: np.ndarray) -> str:
    """The disk key of a design's structure responses under one condition: the linear-model
    key (every input of the line and the condition, the engine's code), this module's source
    and the positions the build reads beside the tracks (the hat nodes at the quadrupoles, the
    structures on them and the error scales' Brownian steps along s)."""
    import hashlib
    import os

    from . import model_cache

    with open(os.path.abspath(__file__), "rb") as fh:
        src = hashlib.sha256(fh.read()).hexdigest()
    h = hashlib.sha256(f"structure responses {STRUCTURE_FORMAT}; {model_cache.response_key(tracker, lon, e0)}; "
                       f"moving_base {src}".encode())
    lat = tracker.lattice
    for name, v in (("quad_s", lat.quad_s), ("struct_s", lat.struct_s)):
        a = np.ascontiguousarray(np.asarray(v, dtype=float))
        h.update(f"\0{name} {a.shape}\0".encode() + a.tobytes())
    return "s" + h.hexdigest()


def shared_structures(tracker: Tracker, lon: kernels.Longitudinal, e0: np.ndarray,
                      mis: Misalignment) -> tuple[StructureResponse, float, float]:
    """(StructureResponse, h_coherent, h_residual) of this design and condition: built on
    first use on the aligned machine (2 tracks per quadrupole plus 2 x 16 for the error
    scales; `mis` gives only the shapes), shared in-process, and kept on disk for the next
    process (the same bits as a build; about 22 MB on full A)."""
    from . import model_cache

    key = structure_key(tracker, lon, e0)
    got = _SHARED_STRUCTURES.get(key)
    if got is None:
        built = {}
        # on the aligned machine: the responses are linear in every offset, so any machine's would do,
        # but these are the same bits whichever machine (or task, or process) comes first
        aligned = Misalignment(*(np.zeros_like(a) for a in mis))

        def build():
            sr = built["sr"] = StructureResponse(tracker, lon, e0, aligned)
            h = [structure_error_scale(tracker, lon, e0, aligned),
                 structure_error_scale(tracker, lon, e0, aligned, structures=sr)]
            return dict(sr.arrays(), error_scales=np.array(h, dtype=float))

        lat = tracker.lattice
        arrays = model_cache.disk_arrays(key, _ARRAY_NAMES, build,
                                         meta=dict(kind="structure responses", machine=tracker.cfg.name,
                                                   n_quads=lat.n_quads, n_bpms=lat.n_bpms))
        sr = built.get("sr") or StructureResponse(tracker, lon, e0, aligned, tracked=arrays)
        got = (sr, float(arrays["error_scales"][0]), float(arrays["error_scales"][1]))
        _SHARED_STRUCTURES[key] = got
        while len(_SHARED_STRUCTURES) > MAX_SHARED_STRUCTURES:
            del _SHARED_STRUCTURES[next(iter(_SHARED_STRUCTURES))]
    return got


__all__ = ["shared_structures", "MovingBase", "StructureCorrection", "StructureResponse", "resolve_corrections",
           "block_error_bound", "block_pulses", "equivalent_kicks", "refresh_schedule", "structure_error_scale",
           "structure_key"]
