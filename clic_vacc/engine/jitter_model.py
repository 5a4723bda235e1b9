"""A pulse with bunch-population or energy jitter from the linear model plus
its derivatives in the two jittered parameters (Machine's
`longitudinal_jitter="derivative"`), instead of a full track per pulse.

Why. A pulse whose population or incoming energy differs from the set one
has its own longitudinal condition, so the exact linear model of the set
condition does not hold for it, and every such pulse is tracked (16 ms on
full machine A, against ~4 ms for a linear pulse of a moving machine). In
an operation study every pulse jitters, so the study costs 4x more.

The model. With delta_p = N / N_set - 1 and delta_e = E0 / E0_set - 1, every
output y of a pulse (BPM centroids, the final macroparticles' (u, u'), their
energies and beam matrices) is smooth in (delta_p, delta_e), and

    y(delta) = y_lin + sum_i P_i(delta_i) + delta_p Q(delta_e)

with y_lin the linear model's exact pulse at the set condition (current
kicks and offsets), P_i the polynomial through the tracked changes
y(t_ij) - y(0) at Chebyshev nodes t_ij on [-4 sigma_i, 4 sigma_i]
(NODES: 8 each; both move the chromatic phase, through the energy and the
beam loading, so neither is near quadratic on the full linac), and Q the
cross term, linear in delta_p: the energy curve of the change per unit
delta_p at the outermost population node p*; all with the kicks and offsets
of the moment the model was refreshed (25 tracks with both jitters on). The offset
bunch's response (incoming jitter, exact and linear in the offset) gets the
same interpolation in each delta_i, from incoming responses at every node,
built once per condition (they depend on nothing else). Left out: the
interpolation error, the cross terms beyond first order in delta_p, and the change of the node values
since the last refresh as the offsets move (staleness; changed kicks are
tracked until they are steady, then refreshed, see `due`).

Staleness is measured, not assumed: each refresh compares the new node
values with those in use; the largest change of a reading at any node (a
jitter of up to 4 sigma) is the error the stale model made there. The
refresh interval halves while that exceeds FRACTION x BPM resolution and
doubles while it is below a quarter of it (between MIN_EVERY and MAX_EVERY
pulses). `worst_staleness` keeps the largest one seen. test/test_jitter_model.py
checks pulses against exact tracking on the short linac; bench/jitter_model.py
does so on the full linac in the operation study's case.

Loss. The model is used only where the set condition's linear pulse is
(its loss-free bound, widened by the largest change of the bunch's offset in
any structure over the node tracks), and only for |delta_i| <= 4 sigma_i;
otherwise the pulse is tracked at its own condition.
"""
from __future__ import annotations

import dataclasses
from collections import OrderedDict

import numpy as np

from .condition import Condition
from .linear_model import Reach
from .misalignment import Misalignment

LONGITUDINAL_JITTER_MODES = ("tracked", "derivative")
MIN_EVERY, MAX_EVERY, FIRST_EVERY = 25, 6400, 200  # refresh interval bounds [pulses]
FRACTION = 0.1  # staleness budget: this fraction of the BPM resolution
RANGE = 4.0  # the model covers |delta_i| <= RANGE sigma_i; beyond, the pulse is tracked
NODES = {"population": 8, "energy": 8}  # Chebyshev nodes per parameter (both move the chromatic phase)
MAX_CONDITIONS = 8


class _Outputs:
    """The outputs of one track that the model interpolates (arrays, copied)."""

    def __init__(self, out, fin):
        self.bx, self.by = out.x.copy(), out.y.copy()
        self.ux = np.stack([fin.x, fin.xp], 1)
        self.uy = np.stack([fin.y, fin.yp], 1)
        self.energy = fin.energy.copy()
        self.sigx, self.sigy = fin.sigx.copy(), fin.sigy.copy()
        self.max_offset_per_bpm = out.max_offset.copy()
        self.max_offset = float(np.max(out.max_offset))
        self.lossless = bool(np.all(fin.weight > 0.0))

    FIELDS = ("bx", "by", "ux", "uy", "energy", "sigx", "sigy")

    def minus(self, other: "_Outputs") -> dict:
        return {f: getattr(self, f) - getattr(other, f) for f in self.FIELDS}


class _Curve:
    """Every output's change from the set condition, y(delta) - y(0), along one jittered parameter,
    by polynomial interpolation through Chebyshev nodes on [-RANGE sigma, RANGE sigma] (barycentric
    form). Chebyshev nodes because the energy dependence is far from quadratic on the full
    linac: the betatron phase moves by ~0.4 rad per 1e-3 of energy (measured: a quadratic
    through +-2 sigma missed by up to 11 BPM resolutions at 3 sigma, bench/jitter_model.py)."""

    def __init__(self, sigma: float, n: int):
        self.sigma, self.n = sigma, int(n)
        j = np.arange(self.n)
        self.nodes = RANGE * sigma * np.cos(np.pi * (j + 0.5) / self.n)
        self.weights = (-1.0) ** j * np.sin(np.pi * (j + 0.5) / self.n)  # first-kind barycentric weights
        self.values = None  # list over nodes of dict field -> y(node) - y(0)
        self.reach = 0.0  # largest |max offset(node) - max offset(0)| [m]

    def set(self, tracked: list, zero: _Outputs) -> float:
        """New node values from tracks at the nodes; -> the largest change of a reading at a node
        from the values in use (the staleness of those) [m], 0 the first time."""
        values = [t.minus(zero) for t in tracked]
        stale = 0.0
        if self.values is not None:
            stale = float(max(max(np.max(np.abs(v["bx"] - o["bx"])), np.max(np.abs(v["by"] - o["by"])))
                              for v, o in zip(values, self.values)))
        self.values = values
        self.reach = max(abs(t.max_offset - zero.max_offset) for t in tracked)
        return stale

    def coefficients(self, delta: float) -> np.ndarray:
        """Lagrange coefficients of the nodes at delta (barycentric, exact at a node)."""
        d = delta - self.nodes
        hit = np.flatnonzero(d == 0.0)
        if hit.size:
            c = np.zeros(self.n)
            c[hit[0]] = 1.0
            return c
        w = self.weights / d
        return w / w.sum()

    def change(self, field: str, delta: float, n: int | None = None, coefficients=None):
        c = self.coefficients(delta) if coefficients is None else coefficients
        return _combine(c, self.values, field, n)


def _combine(coefficients, nodes, field: str, n: int | None = None):
    """sum_j coefficients_j nodes_j[field] (its first n entries), in node order."""
    out = None
    for cj, v in zip(coefficients, nodes):
        a = v[field] if n is None else v[field][:n]
        out = cj * a if out is None else out + cj * a
    return out


class ConditionJitter:
    """The jitter model of one set condition: a _Curve per jittered parameter and their cross term."""

    def __init__(self, sigma_population: float, sigma_energy: float):
        self.params = {}
        if sigma_population > 0:
            self.params["population"] = _Curve(sigma_population, NODES["population"])
        if sigma_energy > 0:
            self.params["energy"] = _Curve(sigma_energy, NODES["energy"])
        self.every = FIRST_EVERY
        self.refreshed_at = None  # pulse index of the last refresh
        self.refreshes = 0
        self.worst_staleness = 0.0  # [m]
        self.mixed = None  # the population-energy cross term's coefficient of every output (both jitters on)
        self.last_staleness = 0.0
        self.kicks_changed = False
        self.usable = False

    def tracks_per_refresh(self) -> int:
        n = 1 + sum(c.n for c in self.params.values())
        return n + (self.params["energy"].n if len(self.params) == 2 else 0)

    def due(self, pulse_index: int, kx=None, ky=None) -> bool:
        """Whether to refresh before this pulse. Kicks as at the last refresh: when its interval
        has passed. Kicks changed (every node value moves at once, not a slow drift): once they
        have stayed as they are for as many of this condition's pulses as a refresh has tracks;
        until then `kicks_changed` is true and the pulse is tracked, so kicks that keep changing
        (a response measurement, a fast feedback's test beams) cost at most twice what tracking
        every pulse costs, and steady kicks are refreshed once. If the kicks before lasted no more
        than twice that, the wait is twice as long (a fast feedback: its pulses are tracked, as
        cheap as the model would be)."""
        self.kicks_changed = False
        same = kx is None or self.refreshed_at is None or (
            np.array_equal(kx, self._kicks[0]) and np.array_equal(ky, self._kicks[1]))
        if same:
            return self.refreshed_at is None or int(pulse_index) - self.refreshed_at >= self.every
        pending = getattr(self, "_pending", None)
        if pending is None or not (np.array_equal(kx, pending[0]) and np.array_equal(ky, pending[1])):
            if pending is not None:
                self._last_span = self._stable  # how long the previous kicks lasted (this condition's pulses)
            self._pending, self._stable = (np.array(kx, dtype=float), np.array(ky, dtype=float)), 0
        self._stable += 1
        n = self.tracks_per_refresh()
        last = getattr(self, "_last_span", None)
        # refresh once steady, unless the kicks last changed sooner than a refresh pays back
        if self._stable > n and (last is None or last > 2 * n or self._stable > 2 * n):
            return True
        self.kicks_changed = True
        return False

    def _perturbed(self, tracker, c: Condition, name: str, delta: float):
        """Kernel inputs and initial energies at `delta` of parameter `name` (as PulseBeam makes them)."""
        if name == "population":
            lon, _ = tracker.longitudinal(dataclasses.replace(c, population=c.population * (1.0 + delta)))
            return lon, tracker.longitudinal(c)[1]
        lon, e0 = tracker.longitudinal(c)
        return lon, e0 * (1.0 + delta)

    def refresh(self, tracker, c: Condition, kx, ky, mis: Misalignment, pulse_index: int, resolution: float) -> bool:
        """Track the set condition, every node of each parameter and the energy nodes again at the
        outermost population node (the cross term), with these kicks and offsets (no aperture;
        1 + 8 + 8 + 8 tracks with both jitters on);
        -> False if any of those tracks lost charge (the model is then unused)."""
        lon0, e0 = tracker.longitudinal(c)

        def run(lon, e):
            out, fin, _ = tracker.track(lon, e, kx, ky, mis, aperture=1e300, track_sigma=True)
            return _Outputs(out, fin)

        zero = run(lon0, e0)
        self.reference = zero  # the set condition's pulse with these kicks: a loss-free reference if lossless
        ok = zero.lossless
        stale = 0.0
        node_tracks = {}
        for name, curve in self.params.items():
            tracks = [run(*self._perturbed(tracker, c, name, float(t))) for t in curve.nodes]
            ok = ok and all(t.lossless for t in tracks)
            stale = max(stale, curve.set(tracks, zero))
            node_tracks[name] = tracks
        self.mixed = None
        if len(node_tracks) == 2:  # the cross term: the energy curve again at p*, the outermost population node
            cp, ce = self.params["population"], self.params["energy"]
            ip = int(np.argmax(cp.nodes))
            self._p_star = float(cp.nodes[ip])
            lon_p, _ = self._perturbed(tracker, c, "population", self._p_star)
            a = node_tracks["population"][ip]
            self.mixed = []
            for t, b in zip(ce.nodes, node_tracks["energy"]):
                both = run(lon_p, e0 * (1.0 + float(t)))
                ok = ok and both.lossless
                self.mixed.append({f: (getattr(both, f) - getattr(a, f) - getattr(b, f) + getattr(zero, f)) / self._p_star
                                   for f in _Outputs.FIELDS})
        first = self.refreshed_at is None
        self.refreshed_at = int(pulse_index)
        self._kicks = (np.array(kx, dtype=float), np.array(ky, dtype=float))
        self.refreshes += 1
        if not first:
            self.last_staleness = stale
            self.worst_staleness = max(self.worst_staleness, stale)
            budget = FRACTION * resolution
            if stale > budget:
                self.every = max(MIN_EVERY, self.every // 2)
            elif stale < 0.25 * budget:
                self.every = min(MAX_EVERY, self.every * 2)
        self.usable = ok
        return ok

    def incoming_terms(self, tracker, c: Condition, beam, deltas: dict, n_read: int, final: bool):
        """The offset bunch's response change at this pulse's delta (the cross term of the incoming
        offset with the population and energy jitter), interpolated through incoming responses at
        every node and, for the population-energy cross term, at the energy nodes at p*
        (imperfections.build_incoming_response: offset independent, built once per condition,
        4 tracks a point: 96 with both jitters on). -> (d bx, d by, d ux, d uy); d ux, d uy None unless `final`."""
        from .imperfections import build_incoming_response

        fields = ("bpm_x", "bpm_y", "final_x", "final_y")
        if getattr(self, "_incoming", None) is None:
            sizes = beam.errors.beam_sizes
            zero = beam.errors.incoming_response(c, _TrackerCache(tracker))
            self._incoming, at_nodes, self._incoming_cross = {}, {}, None
            for name, curve in self.params.items():
                at = [build_incoming_response(tracker, *self._perturbed(tracker, c, name, float(t)), sizes)
                      for t in curve.nodes]
                self._incoming[name] = [{f: getattr(r, f) - getattr(zero, f) for f in fields} for r in at]
                at_nodes[name] = at
            if len(self.params) == 2:  # the cross term, as for the pulse (refresh): energy nodes at p*
                cp, ce = self.params["population"], self.params["energy"]
                ip = int(np.argmax(cp.nodes))
                p_star = float(cp.nodes[ip])
                lon_p, _ = self._perturbed(tracker, c, "population", p_star)
                e0 = tracker.longitudinal(c)[1]
                a = at_nodes["population"][ip]
                self._incoming_cross = []
                for t, b in zip(ce.nodes, at_nodes["energy"]):
                    both = build_incoming_response(tracker, lon_p, e0 * (1.0 + float(t)), sizes)
                    self._incoming_cross.append({f: (getattr(both, f) - getattr(a, f) - getattr(b, f)
                                                     + getattr(zero, f)) / p_star for f in fields})
        o = beam.offset
        dbx, dby = np.zeros(n_read), np.zeros(n_read)
        dux = duy = None
        terms = [(self.params[name].coefficients(v), self._incoming[name]) for name, v in deltas.items() if v != 0.0]
        if self._incoming_cross is not None and deltas["population"] != 0.0:
            terms.append((self.params["energy"].coefficients(deltas["energy"]) * deltas["population"],
                          self._incoming_cross))
        for coef, nodes in terms:
            t = {f: _combine(coef, nodes, f) for f in fields}
            dbx += t["bpm_x"][:n_read] @ o[:2]
            dby += t["bpm_y"][:n_read] @ o[2:]
            if final:
                ax, ay = np.tensordot(o[:2], t["final_x"], 1), np.tensordot(o[2:], t["final_y"], 1)
                dux = ax if dux is None else dux + ax
                duy = ay if duy is None else duy + ay
        return dbx, dby, dux, duy

    def deltas(self, beam, c: Condition) -> dict:
        """This pulse's delta of each parameter (the jitter the beam carries)."""
        out = {}
        if "population" in self.params:
            pop = beam.condition.population if beam.condition is not None else c.population
            out["population"] = pop / c.population - 1.0 if c.population > 0 else 0.0
        if "energy" in self.params:
            out["energy"] = beam.energy_factor - 1.0
        return out

    def covers(self, deltas: dict) -> bool:
        """Whether this pulse can be taken from the model (refreshed for these kicks, lossless, in range)."""
        if self.kicks_changed or not self.usable:
            return False
        return all(abs(v) <= RANGE * self.params[k].sigma for k, v in deltas.items())

    def reach(self, deltas: dict) -> float:
        """Bound on the extra structure offset of this pulse [m]: the largest change over the nodes
        (each parameter's nodes span its whole covered range)."""
        return float(sum(self.params[k].reach for k, v in deltas.items() if v != 0.0))

    def apply(self, deltas: dict, bx, by, ux, uy, energy, sigx, sigy, n_read: int):
        """The jittered pulse's outputs from the set condition's (arrays not changed in place)."""
        if self.mixed is not None and deltas["population"] != 0.0:
            # the cross term: linear in delta_p, the energy curve of d y / d delta_p at p*
            ce, vp = self.params["energy"], deltas["population"]
            coef = ce.coefficients(deltas["energy"]) * vp

            def cross(field, n=None):
                return _combine(coef, self.mixed, field, n)
            bx, by = bx + cross("bx", n_read), by + cross("by", n_read)
            if ux is not None:
                ux, uy = ux + cross("ux"), uy + cross("uy")
                energy = energy + cross("energy")
                sigx, sigy = sigx + cross("sigx"), sigy + cross("sigy")
        for k, v in deltas.items():
            if v == 0.0:
                continue
            p = self.params[k]
            coef = p.coefficients(v)
            bx = bx + p.change("bx", v, n_read, coef)
            by = by + p.change("by", v, n_read, coef)
            if ux is not None:
                ux = ux + p.change("ux", v, coefficients=coef)
                uy = uy + p.change("uy", v, coefficients=coef)
                energy = energy + p.change("energy", v, coefficients=coef)
                sigx = sigx + p.change("sigx", v, coefficients=coef)
                sigy = sigy + p.change("sigy", v, coefficients=coef)
        return bx, by, ux, uy, energy, sigx, sigy


class _TrackerCache:
    """The one thing OperationalErrors.incoming_response asks of a ConditionCache."""

    def __init__(self, tracker):
        self.tracker = tracker

    def longitudinal(self, c: Condition):
        return self.tracker.longitudinal(c)


class JitterModels:
    """One ConditionJitter per set condition (least recently used dropped)."""

    def __init__(self, sigma_population: float, sigma_energy: float):
        self.sigma_population, self.sigma_energy = float(sigma_population), float(sigma_energy)
        self._models: OrderedDict[Condition, ConditionJitter] = OrderedDict()

    def get(self, c: Condition) -> ConditionJitter:
        m = self._models.get(c)
        if m is None:
            m = self._models[c] = ConditionJitter(self.sigma_population, self.sigma_energy)
            while len(self._models) > MAX_CONDITIONS:
                self._models.popitem(last=False)
        else:
            self._models.move_to_end(c)
        return m

    def prepare(self, tracker, c: Condition, beam, kx, ky, offsets, pulse_index: int, resolution: float):
        """Everything a jittered pulse of set condition c needs before it is made: c's model,
        refreshed if due (`offsets()`: the offsets of now, asked for only then). -> (the model if
        it covers this pulse, else None: track it; (offsets, Reach) of a refresh that lost
        nothing, else None: the refresh's own track of c with these kicks, a loss-free reference
        for c's linear pulses)."""
        jitter = self.get(c)
        fresh = None
        if jitter.due(pulse_index, kx, ky):
            mis = offsets()
            if jitter.refresh(tracker, c, kx, ky, mis, pulse_index, resolution):
                fresh = (mis, Reach.from_track(kx, ky, jitter.reference.max_offset_per_bpm, None))
        return (jitter if jitter.covers(jitter.deltas(beam, c)) else None), fresh

    def stats(self) -> dict:
        """Refreshes, current intervals and the worst staleness seen [m], over the kept conditions."""
        ms = list(self._models.values())
        return dict(refreshes=sum(m.refreshes for m in ms), every=[m.every for m in ms],
                    worst_staleness=max((m.worst_staleness for m in ms), default=0.0))


__all__ = ["ConditionJitter", "JitterModels", "LONGITUDINAL_JITTER_MODES"]
