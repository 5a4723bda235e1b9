"""The exact linear model of a longitudinal condition, and the one cache of
everything kept per condition.

For a fixed condition (population, energy offset, chain scaling) energies
do not depend on the transverse motion and the transverse motion is linear
in offsets and kicks, so a pulse is base + R theta: the bunch tracked once
with zero kicks (without aperture: the loss-free solution) and every
corrector's unit kick tracked as a difference bunch from the corrector on
(`kernels.corrector_responses`). Only the base depends on the
misalignments: the responses, final beam matrices, energies and weights
are those of the design under the condition, built once and shared by
every machine of the design, in memory and on disk (model_cache.py); a
machine adds its base, one track. Beam loss is not linear, so a pulse is
taken from the model only where it provably loses nothing:

    max offset from a structure axis <= M_ref + sum_q A_q max(|dtheta_x,q|, |dtheta_y,q|)

M_ref is the largest offset of any macroparticle from any structure's axis
(up to the BPMs read) in a loss-free reference state (the model's own base,
or the last tracked pulse that lost nothing), A_q the largest offset per rad
of corrector q over the whole line (from the response tracking), dtheta the
kick difference from the reference. Below the iris radius nothing can be
lost, so the pulse equals tracking; otherwise the machine tracks it. This is
exact (linearity), not a heuristic threshold.

`ConditionCache` keeps, per condition, the kernel inputs, the final beam
matrices and the linear model, under one rule: the least recently used
condition beyond `max_conditions` is dropped with everything it holds.
It is thread-safe, and can build linear models on a worker thread so a
pulse loop never waits for one (the kernels release the GIL): until a
model is ready, `linear(c, wait=False)` returns None and the caller tracks.
"""
from __future__ import annotations

import contextlib
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from . import kernels, model_cache
from .misalignment import Misalignment
from .condition import Condition
from .tracking import Tracker


@dataclass
class LinearModel:
    base_x: np.ndarray  # BPM centroids with zero kicks [m] (BPM offsets subtracted)
    base_y: np.ndarray
    resp_x: np.ndarray  # (n_bpm, n_quad) [m/rad]; a transposed view: resp_x.T is C-contiguous (kernels.affine)
    resp_y: np.ndarray
    final_base_x: np.ndarray  # (n_macro, 2) u [m], u' [rad] at the line end
    final_base_y: np.ndarray
    final_resp_x: np.ndarray  # (n_quad, n_macro, 2) per rad
    final_resp_y: np.ndarray
    final_sigx: np.ndarray  # final beam matrices (independent of kicks)
    final_sigy: np.ndarray
    final_energy: np.ndarray
    weight: np.ndarray
    resp_max: np.ndarray  # (n_quad,) largest structure offset per rad, either plane [m/rad]
    base_reach: "Reach"  # the zero-kick base as a loss-free reference
    # the responses above, final beam matrices, energies and weights: read-only and shared
    # by every machine of the design under this condition (model_cache.Responses)
    responses: object = None


@dataclass
class Reach:
    """A loss-free reference state: kicks [rad] and the running maximum of the
    largest offset from any structure axis [m] up to each BPM (index n_bpms:
    the whole line; inf beyond what was tracked)."""

    kicks_x: np.ndarray
    kicks_y: np.ndarray
    cum_max: np.ndarray

    @classmethod
    def from_track(cls, kicks_x, kicks_y, max_offset: np.ndarray, upto_bpm: int | None) -> "Reach":
        cum = np.maximum.accumulate(max_offset)
        if upto_bpm is not None:
            cum[upto_bpm + 1:] = np.inf
        return cls(np.array(kicks_x, dtype=float), np.array(kicks_y, dtype=float), cum)

    def bound(self, kicks_x, kicks_y, resp_max: np.ndarray, upto: int) -> float:
        """Upper bound of the largest structure offset up to segment `upto` with these kicks."""
        d = np.maximum(np.abs(kicks_x - self.kicks_x), np.abs(kicks_y - self.kicks_y))
        return float(self.cum_max[upto] + np.sum(resp_max * d))  # numpy pairwise sum: the same bits everywhere


def build_linear_model(tracker: Tracker, lon: kernels.Longitudinal, e0: np.ndarray,
                       mis: Misalignment) -> LinearModel:
    """The linear model of one machine under one condition: the responses,
    shared by every machine of the design (model_cache.py: in memory, on
    disk), and this machine's zero-kick base (one track without aperture)."""
    shared = model_cache.responses(tracker, lon, e0)
    zero = np.zeros(tracker.lattice.n_quads)
    # the beam matrices are the shared ones: the base needs only the centroids (the same bits)
    out, fin, _ = tracker.track(lon, e0, zero, zero, mis, aperture=1e300, track_sigma=False)
    return LinearModel(out.x, out.y, shared.resp_x, shared.resp_y, np.stack([fin.x, fin.xp], 1),
                       np.stack([fin.y, fin.yp], 1), shared.final_resp_x, shared.final_resp_y,
                       shared.final_sigx, shared.final_sigy, shared.final_energy, shared.weight,
                       shared.resp_max, Reach.from_track(zero, zero, out.max_offset, None), shared)


@dataclass
class _Entry:
    lon: kernels.Longitudinal
    e0: np.ndarray
    final_sigma: tuple | None = None
    linear: LinearModel | None = None
    reach: "Reach | None" = None  # the last tracked pulse that lost nothing
    building: bool = False
    done: threading.Event = field(default_factory=threading.Event)
    moving: object = None  # moving_base.MovingBase of a machine whose offsets move (built on first use)


class ConditionCache:
    """Per-condition kernel inputs, final beam matrices and linear models (LRU),
    and the per-pulse state of the machine's pulse loop: the last pulse's
    noise-free result (for a repeat) and the bunch checkpoints of the last
    full-line track of the newest `max_resumed` conditions (for a resumed track)."""

    def __init__(self, tracker: Tracker, mis: Misalignment, max_conditions: int = 8,
                 background: bool = False, max_resumed: int = 4):
        self.tracker = tracker
        self.mis = mis
        self.max_conditions = int(max_conditions)
        self.background = bool(background)
        self._entries: OrderedDict[Condition, _Entry] = OrderedDict()
        self._lock = threading.Lock()
        self._wanted: list[Condition] = []  # background build requests, newest last
        self._worker: threading.Thread | None = None
        self._wake = threading.Condition(self._lock)
        self._closed = False
        self.builds = 0  # linear models made ready (responses built, read from disk or shared; for tests, benchmarks)
        # per pulse, for the machine's pulse loop (one thread)
        self.max_resumed = int(max_resumed)
        self._repeat = None  # (key, noise-free result, final) of the last pulse
        self._resume: OrderedDict[Condition, object] = OrderedDict()  # tracking.Resume per condition

    # -------------------------------------------------------------- entries
    def _entry(self, c: Condition) -> _Entry:
        with self._lock:
            e = self._entries.get(c)
            if e is not None:
                self._entries.move_to_end(c)
                return e
        lon, e0 = self.tracker.longitudinal(c)  # outside the lock: a few ms
        with self._lock:
            e = self._entries.get(c)
            if e is None:
                e = _Entry(lon, e0)
                self._entries[c] = e
                self._evict_locked()
            return e

    def _evict_locked(self):
        while len(self._entries) > self.max_conditions:
            for key, old in self._entries.items():
                if not old.building:  # never drop a model while a thread builds it
                    del self._entries[key]
                    break
            else:
                return

    def longitudinal(self, c: Condition) -> tuple[kernels.Longitudinal, np.ndarray]:
        e = self._entry(c)
        return e.lon, e.e0

    def final_sigma(self, c: Condition) -> tuple[np.ndarray, np.ndarray]:
        """Final beam matrices of every macroparticle (they depend only on the condition)."""
        e = self._entry(c)
        if e.linear is not None:
            return e.linear.final_sigx, e.linear.final_sigy
        if e.final_sigma is None:
            zero = np.zeros(self.tracker.lattice.n_quads)
            _, fin, _ = self.tracker.track(e.lon, e.e0, zero, zero, self.mis, aperture=1e300)
            e.final_sigma = (fin.sigx, fin.sigy)
        return e.final_sigma

    def loss_free_bound(self, c: Condition, kicks_x, kicks_y, upto: int) -> float:
        """The smallest upper bound, over the loss-free references of c, of the largest
        structure offset up to segment `upto` (inf without a linear model)."""
        e = self._entry(c)
        if e.linear is None:
            return np.inf
        refs = [e.linear.base_reach] + ([e.reach] if e.reach is not None else [])
        return min(r.bound(kicks_x, kicks_y, e.linear.resp_max, upto) for r in refs)

    def base_bound(self, c: Condition, kicks_x, kicks_y, upto: int) -> float:
        """The bound against the model's own zero-kick base only (a moving machine:
        its tracked pulses had other offsets, so only the base is a reference)."""
        e = self._entry(c)
        if e.linear is None:
            return np.inf
        return e.linear.base_reach.bound(kicks_x, kicks_y, e.linear.resp_max, upto)

    def moving(self, c: Condition, make) -> object:
        """The moving base of c (a moving machine), `make(lon, e0, linear_model)` on first use;
        dropped with c's entry. None while c's linear model is not built (background mode)."""
        lm = self.linear(c, wait=False)
        if lm is None:
            return None
        e = self._entry(c)
        if e.moving is None:
            e.moving = make(e.lon, e.e0, lm)
        return e.moving

    def tracked_reach(self, c: Condition) -> "Reach | None":
        """The Reach kept by `remember` for c (the last tracked pulse that lost nothing), or None."""
        return self._entry(c).reach

    def remember(self, c: Condition, reach: "Reach") -> None:
        """A tracked pulse of c that lost nothing: a reference for the bound."""
        self._entry(c).reach = reach

    def ready(self, c: Condition) -> bool:
        """Whether the linear model of c is built (no build is requested)."""
        with self._lock:
            e = self._entries.get(c)
        return e is not None and e.linear is not None

    def linear(self, c: Condition, wait: bool = True) -> LinearModel | None:
        """The linear model of c; with wait=False (background mode) None until it is built."""
        e = self._entry(c)
        if e.linear is not None:
            return e.linear
        if not wait and self.background:
            self._request(c)
            return None
        with self._lock:
            mine = not e.building
            if mine:
                e.building = True
        if mine:
            self._build(c, e)
        else:
            e.done.wait()
        return e.linear

    def _build(self, c: Condition, e: _Entry) -> None:
        try:
            e.linear = build_linear_model(self.tracker, e.lon, e.e0, self.mis)
            self.builds += 1
        finally:
            with self._lock:
                e.building = False
                e.done.set()
                self._evict_locked()

    # ---------------------------------------------------- background builds
    def _request(self, c: Condition) -> None:
        with self._lock:
            if c in self._wanted:
                self._wanted.remove(c)
            self._wanted.append(c)
            # bounded: only the newest requests are worth building
            del self._wanted[:-self.max_conditions]
            if self._worker is None or not self._worker.is_alive():
                self._worker = threading.Thread(target=self._work, name="linear-model-builder", daemon=True)
                self._worker.start()
            self._wake.notify()

    def _work(self) -> None:
        # the pulse loop first: builds take the CPU that is left (Linux: a thread's nice)
        with contextlib.suppress(AttributeError, OSError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
        while True:
            with self._lock:
                while not self._wanted and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                c = self._wanted.pop()  # newest first: the condition the machine is in now
                e = self._entries.get(c)
                if e is None or e.linear is not None or e.building:
                    continue
                e.building = True
            self._build(c, e)

    def pending(self) -> int:
        with self._lock:
            return len(self._wanted) + sum(1 for e in self._entries.values() if e.building)

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop the background builder after its current build (waited for,
        at most timeout_s [s]: a cold numba cache makes a build long)."""
        with self._lock:
            self._closed = True
            self._wake.notify_all()
        if self._worker is not None:
            self._worker.join(timeout=timeout_s)

    def clear(self) -> None:
        with self._lock:
            for key in [k for k, e in self._entries.items() if not e.building]:
                del self._entries[key]

    # ----------------------------------------------------- per-pulse state
    def repeat(self, c: Condition, key):
        """The noise-free result kept by `keep_pulse` under `key` (the same
        settings revision, BPM range and profile), or None: a result tracked
        only because c's linear model was not built is reused until it is."""
        rep = self._repeat
        if key is not None and rep is not None and rep[0] == key and (rep[2] or not self.ready(c)):
            return rep[1]
        return None

    def keep_pulse(self, key, result, final: bool) -> None:
        """Keep the last pulse's noise-free result (key None: nothing to repeat)."""
        self._repeat = (key, result, final) if key is not None else None

    def take_resume(self, c: Condition):
        """The checkpoints of c's last full-line track (tracking.Resume), removed; or None."""
        return self._resume.pop(c, None)

    def keep_resume(self, c: Condition, resume) -> None:
        """Keep c's newest checkpoints; a correction alternates a few conditions."""
        self._resume[c] = resume
        while len(self._resume) > self.max_resumed:
            self._resume.popitem(last=False)

    def resume(self, c: Condition):
        """c's kept checkpoints (tracking.Resume) or None, left in place."""
        return self._resume.get(c)
