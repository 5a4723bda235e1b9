"""Ground motion: the ATL law on quadrupoles, structures and BPMs, in machine time.

The ATL law (Shiltsev, PRL 104, 238501 (2010), arXiv:1202.0027): two points
L apart move relative to each other, after a time T, by

    <dy^2> = A T L                                        [m^2]

with a site constant A [m^2/(s m)] (1 um^2/(s m) = 1e-12 m^2/(s m)). The
motion is a random walk in time and in space: over a time step dt the
displacement increment of the ground is a Brownian motion along s with
variance A dt per metre, i.e. the cumulative sum along s of independent
Gaussian steps of variance A dt ds. Increments of disjoint time steps are
independent, so the law holds for any T and L, both planes independently.
The line start (s = 0, where the beam enters) is the reference: it does not
move, so an element at s has moved by A T s in variance from its start
position (the incoming beam's own motion is the incoming jitter, a separate
error).

Speed without approximation. Quadrupoles and BPMs (the `fast` elements:
what a pulse's readings need exactly every pulse) are advanced at every call;
structures (many, and through the wakes only weakly coupled to the orbit)
are filled in only when asked (`structure_offsets`), exactly in distribution:
given the ground's increment at the fast elements since the last fill, the
increment at a structure between two of them is a Brownian bridge in s
(variance A tau (s - a)(b - s)/(b - a) around the linear interpolation),
beyond the last one a free Brownian continuation. So the joint law of all
offsets at the times they are read is the ATL law; only the random numbers
differ from advancing every structure every pulse. The bridges draw from
their own random stream, so the quadrupoles' and BPMs' motion is the same
whenever and however often the structures are filled: two runs of one
machine seed see the same fast motion pulse by pulse (the structures differ
between them only by the bridges' own draws if they fill at other times).

Optionally a fast vibration: an uncorrelated, non-cumulative Gaussian offset
of every quadrupole, drawn anew at every `advance` (white pulse-to-pulse
jitter, as a quadrupole stabilisation budget quotes it). It does not build
up and is not part of the ground's position.

Units: offsets in metres, times in seconds, A in m^2/(s m). No ROS here.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from . import kernels
from .config import MachineConfig
from .misalignment import Misalignment
from .lattice import Lattice

PULSE_RATE = 50.0  # [Hz] CLIC main linac repetition rate: pulse n happens at n / 50 s


@dataclass(frozen=True)
class GroundMotionParams:
    """atl_coefficient A [m^2/(s m)]; vibration_rms [m] per quadrupole and plane, per pulse."""

    atl_coefficient: float = 0.0
    vibration_rms: float = 0.0

    def __post_init__(self):
        for name in ("atl_coefficient", "vibration_rms"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"ground motion {name}: must be finite and >= 0, got {v!r}")

    @classmethod
    def from_config(cls, cfg: MachineConfig) -> "GroundMotionParams":
        return cls(float(cfg.ground_motion_atl), float(cfg.quadrupole_vibration_rms))

    @property
    def moving(self) -> bool:
        return self.atl_coefficient > 0.0 or self.vibration_rms > 0.0


class GroundMotion:
    """ATL ground motion (and optional quadrupole vibration) of one machine, from a seed.

    `advance(dt)` moves the ground by a time step dt [s] and returns the
    offset increments [m] of quadrupoles and BPMs (x, y) since the last call;
    `structure_offsets()` fills in the structures (exact Brownian bridge, see
    the module docstring); `offsets(static)` adds everything to a static
    misalignment. `state()` / `from_state()` save and restore it exactly.
    """

    def __init__(self, params: GroundMotionParams, quad_s, struct_s, bpm_s, seed: int):
        self.params = params
        self.seed = int(seed)
        self._rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x6A7D]))
        # the structures' bridges draw from their own stream: how often a consumer fills the
        # structures (a model's refresh schedule, a tracked pulse) must not change the motion of
        # the quadrupoles and BPMs, so every strategy of a machine sees the same fast motion
        self._bridge_rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0xB41D]))
        self.quad_s = np.asarray(quad_s, dtype=float)
        self.struct_s = np.asarray(struct_s, dtype=float)
        self.bpm_s = np.asarray(bpm_s, dtype=float)
        for name in ("quad_s", "struct_s", "bpm_s"):
            a = getattr(self, name)
            if a.ndim != 1 or not np.all(np.isfinite(a)) or np.any(a < 0):
                raise ValueError(f"ground motion {name}: positions must be finite and >= 0 m")
        # fast elements (quadrupoles then BPMs) sorted along s once
        fast_s = np.concatenate([self.quad_s, self.bpm_s])
        self._order = np.argsort(fast_s, kind="stable")
        self._fast_s = fast_s[self._order]
        self._fast_sqrt_ds = np.sqrt(np.diff(self._fast_s, prepend=0.0))  # [m^0.5]
        nf, ns = fast_s.size, self.struct_s.size
        # every structure's bracketing fast elements (in sorted order): a = left, b = right
        right = np.searchsorted(self._fast_s, self.struct_s, side="left")
        self._left = right - 1  # -1: the line start (s = 0, fixed)
        self._merged = np.concatenate([self._fast_s, self.struct_s])  # every element, for the bridges
        self._merged_order = np.argsort(self._merged, kind="stable")
        self._right = right  # nf: beyond the last fast element (free continuation)
        # the bridges' geometry (positions only): interpolation weight of the right-hand fast
        # element, whether a structure has one, and the merged elements' steps along s
        sa = np.where(self._left >= 0, self._fast_s[np.maximum(self._left, 0)], 0.0)
        sb = np.where(right < nf, self._fast_s[np.minimum(right, nf - 1)], np.inf)
        inner = np.isfinite(sb)
        w = np.where(inner, (self.struct_s - sa) / np.where(inner, sb - sa, 1.0), 0.0)
        self._bridge_w = np.where(inner & (sb > sa), w, 0.0)
        self._bridge_inner = inner
        self._merged_ds = np.diff(self._merged[self._merged_order], prepend=0.0)
        self.time = 0.0  # machine time [s]
        self.fast = np.zeros((2, nf))  # ground position of the fast elements, sorted order [m]
        self.structures = np.zeros((2, ns))  # ground position of the structures at `_struct_time` [m]
        self._fast_at_fill = np.zeros((2, nf))  # fast positions when the structures were last filled
        self._struct_time = 0.0
        self._vibration = np.zeros((2, self.quad_s.size))  # the current vibration offset of each quad [m]
        self.fills = 0  # structure fills so far (a consumer's cache key: the structures change only then)

    @classmethod
    def for_lattice(cls, params: GroundMotionParams, lattice: Lattice, seed: int) -> "GroundMotion":
        return cls(params, lattice.quad_s, lattice.struct_s, lattice.bpm_s, seed)

    @classmethod
    def of_machine(cls, cfg: MachineConfig, lattice: Lattice, seed: int) -> "GroundMotion | None":
        """The ground motion of a machine file (ground_motion_atl, quadrupole_vibration_rms)
        from `seed`, or None if its elements do not move (as in A, B, C)."""
        params = GroundMotionParams.from_config(cfg)
        return cls.for_lattice(params, lattice, seed) if params.moving else None

    # ---------------------------------------------------------------- motion
    def advance(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Move the ground by dt [s]; -> (d quad x, d quad y, d bpm x, d bpm y) [m]:
        the change of each quadrupole's and BPM's offset since the previous call
        (ATL increment plus the change of the quadrupole vibration)."""
        dt = float(dt)
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"ground motion: dt must be finite and >= 0 s, got {dt!r}")
        nq = self.quad_s.size
        inc = np.zeros((2, self._fast_s.size))
        a = self.params.atl_coefficient
        if a > 0.0 and dt > 0.0:  # both planes in one draw: a Brownian along s each
            inc = np.cumsum(self._rng.standard_normal((2, self._fast_s.size)) * (math.sqrt(a * dt) * self._fast_sqrt_ds),
                            axis=1)
            self.fast += inc
        self.time += dt
        unsorted = np.empty_like(inc)
        unsorted[:, self._order] = inc
        dq, db = unsorted[:, :nq], unsorted[:, nq:]
        if self.params.vibration_rms > 0.0:
            new = self._rng.normal(0.0, self.params.vibration_rms, (2, nq))
            dq = dq + (new - self._vibration)
            self._vibration = new
        return dq[0], dq[1], db[0], db[1]

    def advance_pulses(self, n: int = 1, rate: float = PULSE_RATE):
        """advance(n / rate): n pulses of machine time at `rate` [Hz]."""
        return self.advance(int(n) / float(rate))

    def structure_offsets(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground position (x, y) [m] of every structure at the current time (exact law)."""
        tau = self.time - self._struct_time
        a = self.params.atl_coefficient
        if tau > 0.0 and a > 0.0 and self.struct_s.size:
            # a fresh Brownian W along all elements; W(s) - W(a) - w (W(b) - W(a)) is a
            # Brownian bridge on [a, b] independent of W(a), W(b): added to the interpolation
            # of the fast elements' increments it is the exact conditional law, structures
            # within one interval correlated as they must be (kernels.brownian_bridge_fill)
            for p in range(2):
                z = self._bridge_rng.standard_normal(self._merged.size)
                kernels.brownian_bridge_fill(z, self._merged_ds, a * tau, self._merged_order, self._left, self._right,
                                             self._bridge_inner, self._bridge_w, self.fast[p] - self._fast_at_fill[p],
                                             self.structures[p])
            self._fast_at_fill = self.fast.copy()
        self._struct_time = self.time
        self.fills += 1
        return self.structures[0].copy(), self.structures[1].copy()

    def fast_offsets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Current (quad x, quad y, bpm x, bpm y) offsets from the ground and vibration [m]."""
        nq = self.quad_s.size
        u = np.empty_like(self.fast)
        u[:, self._order] = self.fast
        q = u[:, :nq] + self._vibration
        return q[0], q[1], u[0, nq:].copy(), u[1, nq:].copy()

    def offsets(self, static: Misalignment) -> Misalignment:
        """static + the ground's offsets now, every element (fills the structures)."""
        qx, qy, bx, by = self.fast_offsets()
        sx, sy = self.structure_offsets()
        return Misalignment(static.quad_dx + qx, static.quad_dy + qy, static.struct_dx + sx,
                            static.struct_dy + sy, static.bpm_dx + bx, static.bpm_dy + by)

    # ----------------------------------------------------------------- state
    def state(self) -> dict:
        """Everything needed to continue bit for bit (JSON-serialisable)."""
        return {"seed": self.seed, "time": self.time, "struct_time": self._struct_time,
                "params": {"atl_coefficient": self.params.atl_coefficient,
                           "vibration_rms": self.params.vibration_rms},
                "rng": self._rng.bit_generator.state, "bridge_rng": self._bridge_rng.bit_generator.state,
                "fast": self.fast.tolist(), "fast_at_fill": self._fast_at_fill.tolist(),
                "structures": self.structures.tolist(), "vibration": self._vibration.tolist(),
                "fills": self.fills}

    @classmethod
    def from_state(cls, state: dict, quad_s, struct_s, bpm_s) -> "GroundMotion":
        gm = cls(GroundMotionParams(**state["params"]), quad_s, struct_s, bpm_s, state["seed"])
        for key, attr in (("fast", "fast"), ("fast_at_fill", "_fast_at_fill"), ("structures", "structures"),
                          ("vibration", "_vibration")):
            arr = np.asarray(state[key], dtype=float)
            if arr.shape != getattr(gm, attr).shape:
                raise ValueError(f"ground motion state {key}: expected shape {getattr(gm, attr).shape}, "
                                 f"got {arr.shape}")
            setattr(gm, attr, arr)
        gm.time, gm._struct_time = float(state["time"]), float(state["struct_time"])
        gm.fills = int(state.get("fills", 0))  # a consumer's cache key continues with the state (0 in older files)
        gm._rng.bit_generator.state = state["rng"]
        if "bridge_rng" not in state:
            raise ValueError("ground motion state: no 'bridge_rng' (saved before the structures had their own "
                             "random stream); it cannot be continued bit for bit")
        gm._bridge_rng.bit_generator.state = state["bridge_rng"]
        return gm

    def save(self, path: str) -> None:
        with open(path, "w", encoding="utf-8") as fh:
            json.dump(self.state(), fh)

    @classmethod
    def load(cls, path: str, lattice: Lattice) -> "GroundMotion":
        with open(path, "r", encoding="utf-8") as fh:
            return cls.from_state(json.load(fh), lattice.quad_s, lattice.struct_s, lattice.bpm_s)


__all__ = ["GroundMotion", "GroundMotionParams", "PULSE_RATE"]
