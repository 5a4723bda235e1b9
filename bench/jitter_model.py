"""Benchmark: the derivative model of population and energy jitter
(engine/jitter_model.py) in the case the operation study runs: machine A,
DW-corrected, the operational profile (every error, ground motion on), the
interleaved DW feedback stepping the kicks. Every `--check`-th pulse is also
tracked exactly (its own condition, the offsets of the moment, its incoming
beam) and compared. Prints the model's error against those tracks (centroids
against the BPM resolution, relative final emittance) and the ms per pulse of
the run with the checks' own cost taken out. Last line: `jitter_model_error_bpm: X`, the
largest centroid error in BPM resolutions.
Usage: python bench/jitter_model.py [--machine A] [--final-energy eV] [--pulses 3000] [--check 50]
       [--site noisy] [--every 10]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from clic_vacc.control.in_process import InProcessMachine  # noqa: E402
from clic_vacc.correction.feedback import FeedbackSettings, run_feedback  # noqa: E402
from clic_vacc.correction.loop import run_correction  # noqa: E402
from clic_vacc.correction.settings import CorrectionSettings  # noqa: E402
from clic_vacc.engine.config import load_machine_config  # noqa: E402
from clic_vacc.engine.machine import Machine  # noqa: E402
from clic_vacc.engine.profiles import load_profile  # noqa: E402
from clic_vacc.engine.pulse import noise_free_pulse  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--machine", default="A")
    ap.add_argument("--final-energy", type=float, default=None, help="cut the linac at this energy [eV]")
    ap.add_argument("--pulses", type=int, default=3000, help="feedback pulses after the start-up")
    ap.add_argument("--check", type=int, default=50, help="track every N-th pulse exactly")
    ap.add_argument("--site", default=None)
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--set", default="{}", help="JSON machine overrides after the profile, e.g. "
                                                "'{\"quadrupole_vibration_rms\": 0}'")
    args = ap.parse_args()
    cut = {} if args.final_energy is None else {"final_energy": args.final_energy}
    static = Machine(load_machine_config(args.machine, **cut), seed=args.seed)
    dw = run_correction(InProcessMachine(static), CorrectionSettings(method="DW"))
    import json

    prof = dict(load_profile("operational", args.site), **json.loads(args.set))
    m = Machine(load_machine_config(args.machine, **dict(prof, **cut)), seed=args.seed, longitudinal_jitter="derivative")
    iface = InProcessMachine(m)
    iface.set_correctors(dw.kicks_x, dw.kicks_y)
    err_c, err_e = [], []
    counts = dict(checked=0, tracked=0, check_s=0.0)  # the checks' own cost is taken out of the wall time
    inner = m.pulse

    def pulse(**kw):
        p = inner(**kw)
        if p.pulse_id % args.check == 0:
            m.flush()  # this pulse's readings and truth now (a deferred block's come at its end)
        if p.pulse_id % args.check == 0 and kw.get("upto_bpm") is None and np.isfinite(p.truth.emittance_y):
            t = time.perf_counter()
            kx, ky = m.errors.applied_kicks(m._kx, m._ky)
            (_, _, _, truth, _), _ = noise_free_pulse(m.tracker, m.conditions, m.current_misalignment(), p.condition,
                                                      kx, ky, None, m.n_bpms, False, True, m.errors.last_beam)
            if not p.tracked:
                err_c.append(max(float(np.max(np.abs(truth.centroid_y - p.truth.centroid_y))),
                                 float(np.max(np.abs(truth.centroid_x - p.truth.centroid_x)))))
                err_e.append(abs(truth.emittance_y / p.truth.emittance_y - 1.0))
            counts["checked"] += 1
            counts["tracked"] += bool(p.tracked)
            counts["check_s"] += time.perf_counter() - t
        return p
    m.pulse = pulse
    t0 = time.perf_counter()
    run_feedback(iface, CorrectionSettings(method="DW"),
                 FeedbackSettings(every=args.every, averages=2, gain=0.5, max_pulses=args.pulses))
    wall = time.perf_counter() - t0 - counts["check_s"]
    checked, tracked = counts["checked"], counts["tracked"]
    st = m.noise_free.jitters.stats()
    n = iface.pulses_used()
    print(f"machine {args.machine}{' cut at %.3g eV' % args.final_energy if cut else ''}, seed {args.seed}, "
          f"operational profile{' (' + args.site + ')' if args.site else ''} {args.set}, DW feedback 1/{args.every}")
    print(f"{n} pulses (start-up responses included) in {wall:.1f} s without the checks = {1e3 * wall / n:.3f} ms per pulse")
    print(f"jitter model: {st['refreshes']} refreshes, intervals now {st['every']} pulses, "
          f"worst measured staleness {st['worst_staleness']:.3e} m")
    print(f"checked {checked} pulses against exact tracks ({tracked} of them were tracked anyway: "
          f"the errors below are of the other {checked - tracked})")
    if not err_c:
        print("no checked pulse came from the model (all tracked: kicks never steady long enough); run more pulses")
        print("jitter_model_error_bpm: nan")
        return
    ce, ee = np.array(err_c), np.array(err_e)
    print(f"centroid error: max {ce.max():.3e} m, median {np.median(ce):.3e} m (BPM resolution {m.bpm_resolution:.1e} m)")
    print(f"final emittance error: max {ee.max():.2e}, median {np.median(ee):.2e} (relative)")
    print(f"jitter_model_error_bpm: {ce.max() / m.bpm_resolution:.3f}")


if __name__ == "__main__":
    main()
