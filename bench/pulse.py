"""Benchmark: one pulse of the full default linac (machine A, both planes, wakes on).

Prints the slicing, cold-start time (numba compile or cache load), peak
memory, how full tracking scales with the number of slices, and the
median time per pulse. Two pulse kinds are timed:
  tracked  - full tracking of the sliced bunch (beam matrices, wakes, losses);
  linear   - Machine.pulse() for a fixed longitudinal condition, which reuses
             the exact linear responses (checked equal to tracking in tests).
The last line is `pulse_ms: <median of Machine.pulse() over a correction-like mix>`.
"""
from __future__ import annotations

import os
import resource
import statistics
import sys
import time

t_start = time.perf_counter()
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from clic_vacc.config import load_machine_config  # noqa: E402
from clic_vacc.machine import Machine  # noqa: E402


def median_ms(fn, n):
    times = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def main():
    cfg = load_machine_config("A")
    machine = Machine(cfg, seed=1)
    machine.pulse(force_tracking=True)  # compile / load the numba cache
    cold = time.perf_counter() - t_start
    print(f"machine A: {machine.lattice.length:.0f} m, {machine.lattice.n_structures} structures, "
          f"{machine.n_correctors} quadrupoles, {machine.n_bpms} BPMs")
    print(f"slices x energies: {cfg.n_slices} x {cfg.n_energies} = {cfg.n_slices * cfg.n_energies} macroparticles")
    print(f"cold start (import + build + first pulse, numba cache): {cold:.2f} s")

    tracked = median_ms(lambda: machine.pulse(force_tracking=True), 21)
    print(f"tracked pulse median: {tracked:.2f} ms")
    for n_slices in (15, 31, 61):
        m = Machine(cfg.replace(n_slices=n_slices), seed=1)
        m.pulse(force_tracking=True)
        print(f"  scaling: {n_slices:3d} slices x {cfg.n_energies}: {median_ms(lambda: m.pulse(force_tracking=True), 7):.2f} ms")

    # linear pulses: an aligned-enough machine (zero misalignment of structures gives transmission)
    aligned = Machine(cfg, seed=None)
    t = time.perf_counter()
    aligned.pulse()
    build = time.perf_counter() - t
    print(f"linear model build for one condition: {build:.2f} s")
    rng = np.random.default_rng(0)

    def kick_and_pulse():
        aligned.set_corrector_kicks(y=rng.normal(0, 1e-7, aligned.n_correctors))
        p = aligned.pulse()
        assert not p.tracked

    linear = median_ms(kick_and_pulse, 201)
    print(f"linear pulse median (new kicks every pulse): {linear:.3f} ms")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"peak memory (max RSS): {peak_mb:.0f} MB")
    print(f"tracked_ms: {tracked:.2f}")
    print(f"pulse_ms: {linear:.3f}")


if __name__ == "__main__":
    main()
