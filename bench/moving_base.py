"""Benchmark: ground motion and the moving linear base on a machine (default A).

Prints the lattice counts, the time of one base track, of building the
structure response (nodes at every `--every`-th quadrupole), the error
scales h_coherent and h_residual (moving_base.structure_error_scale), the
refresh/rebase schedule (M, K) for a quiet (1e-18) and a noisy (1e-16)
site at 10 % of a 100 nm resolution, 5 sigma, and the per-pulse costs of
GroundMotion.advance, GroundMotion.offsets, MovingBase.refresh_structures
and MovingBase.readings. The last line is `moving_pulse_ms: X`: advance +
readings + 1/M of a refresh on the quiet site (the per-pulse cost of the
moving machine over a static linear pulse's readings).
Usage: python bench/moving_base.py [--machine A] [--final-energy eV] [--every 1]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from clic_vacc.engine.config import load_machine_config  # noqa: E402
from clic_vacc.engine.ground_motion import GroundMotion, GroundMotionParams  # noqa: E402
from clic_vacc.engine.machine import Machine  # noqa: E402
from clic_vacc.engine.moving_base import (MovingBase, StructureResponse, block_pulses, refresh_schedule,  # noqa: E402
                                   structure_error_scale)


def median_ms(fn, n):
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--machine", default="A")
    ap.add_argument("--final-energy", type=float, default=None)
    ap.add_argument("--every", type=int, default=1)
    args = ap.parse_args()
    over = {} if args.final_energy is None else {"final_energy": args.final_energy}
    m = Machine(load_machine_config(args.machine, **over), seed=1, bpm_resolution=0.0)
    lat, mis = m.lattice, m.misalignment
    lon, e0 = m.conditions.longitudinal(m.condition)
    lm = m.conditions.linear(m.condition)
    print(f"quadrupoles {lat.n_quads} structures {lat.n_structures} bpms {lat.n_bpms}")
    zero = np.zeros(lat.n_quads)
    track_ms = median_ms(lambda: m.tracker.track(lon, e0, zero, zero, mis, aperture=1e300, track_sigma=False), 5)
    print(f"base_track_ms: {track_ms:.2f}")
    t0 = time.perf_counter()
    sr = StructureResponse(m.tracker, lon, e0, mis, args.every)
    print(f"structure_response_s: {time.perf_counter() - t0:.1f} ({sr.node_s.size} nodes, {sr.tracks} tracks)")
    h0 = structure_error_scale(m.tracker, lon, e0, mis, 16, 0)
    hr = structure_error_scale(m.tracker, lon, e0, mis, 16, 0, structures=sr)
    print(f"h_coherent {h0:.3g} h_residual {hr:.3g} [m per sqrt(m^2/m)]")
    for name, a in (("quiet", 1e-18), ("noisy", 1e-16)):
        mm, kk = refresh_schedule(a, h0, hr, 1e-7)
        print(f"{name} A={a:g}: plain rebase every {block_pulses(a, h0, 1e-7)}; refresh every {mm}, rebase every {kk}")
    gm = GroundMotion.for_lattice(GroundMotionParams(1e-18, 1.5e-9), lat, 1)
    mb = MovingBase(m.tracker, lon, e0, lm, mis, structures=sr)
    adv = median_ms(lambda: gm.advance_pulses(1), 500)
    now = gm.offsets(mis)
    off = median_ms(lambda: gm.offsets(mis), 50)
    # a refresh with its products (made lazily, on the first reading after it, or batched over a deferred block)
    ref = median_ms(lambda: (mb.refresh_structures(now), mb._struct_corr.arrays()), 50)
    kx = np.zeros(lat.n_quads)
    rd = median_ms(lambda: mb.readings(kx, kx, now), 200)
    print(f"advance_ms {adv:.3f} offsets_ms {off:.3f} refresh_ms {ref:.3f} readings_ms {rd:.3f}")
    quiet_m = refresh_schedule(1e-18, h0, hr, 1e-7)[0]
    print(f"moving_pulse_ms: {adv + rd + ref / quiet_m:.3f}")


if __name__ == "__main__":
    main()
