"""Pilot of the operation study (issue 14 item 4), NOT the study: a few machines, a few
minutes of machine time, strategies none / interleaved DW feedback at test fractions.

Each machine is DW-corrected on the static machine (the procedure), then runs with
ground motion (the operational profile's site, ground motion only: the other
operational errors are not in the machine yet) for `--seconds` of machine time under
each strategy from the same start. Prints, per machine and strategy, gamma eps_y
(truth, nominal pulses) at the start, averaged over the run and at the end, and the
fraction of beam spent on tests; last line `pilot_done: <wall s>`.
Usage: python bench/online_pilot.py [--final-energy 20e9] [--seconds 300] [--seeds 1 2] [--site noisy]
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
from clic_vacc.engine.test_pattern import is_nominal  # noqa: E402

APPLIED = ("ground_motion_atl", "quadrupole_vibration_rms")
STRATEGIES = (("none", None), ("feedback 1/10", 10), ("feedback 1/100", 100))


def run(cfg_static, cfg_moving, seed: int, seconds: float, every: int | None, kicks):
    m = Machine(cfg_moving, seed=seed)
    iface = InProcessMachine(m)
    iface.set_correctors(*kicks)
    eps = []

    def watch(p):  # every pulse once read (the in-process interface defers its blocks' readings)
        if is_nominal(p.condition, m.cfg.bunch_population) and np.isfinite(p.truth.emittance_y):
            eps.append(p.truth.emittance_y)
    m.watchers.append(watch)
    n = int(seconds * 50)
    if every is None:
        for _ in range(n):
            m.pulse()
        frac = 0.0
    else:
        res = run_feedback(iface, CorrectionSettings(method="DW"),
                           FeedbackSettings(every=every, averages=2 if every <= 10 else 1, gain=0.5, max_pulses=n))
        frac = res.beam["test_fraction"]
    return eps[0], float(np.mean(eps)), eps[-1], frac


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--machine", default="A")
    ap.add_argument("--final-energy", type=float, default=20e9)
    ap.add_argument("--seconds", type=float, default=300.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--site", default="noisy")
    args = ap.parse_args()
    t0 = time.perf_counter()
    prof = {k: v for k, v in load_profile("operational", args.site).items() if k in APPLIED}
    cut = {"final_energy": args.final_energy}
    cfg_static = load_machine_config(args.machine, **cut)
    cfg_moving = load_machine_config(args.machine, **cut, **prof)
    print(f"pilot: machine {args.machine} cut at {args.final_energy:.3g} eV, site {args.site} {prof}, "
          f"{args.seconds:g} s of machine time, seeds {args.seeds}")
    print("seed | strategy | eps_y start | eps_y mean | eps_y end | beam on tests")
    for seed in args.seeds:
        static = Machine(cfg_static, seed=seed)
        r = run_correction(InProcessMachine(static), CorrectionSettings(method="DW"))
        static_eps = static.pulse().truth.emittance_y
        print(f"{seed} | static, after DW | {static_eps:.4e} | | |")
        for name, every in STRATEGIES:
            e0, em, e1, frac = run(cfg_static, cfg_moving, seed, args.seconds, every, (r.kicks_x, r.kicks_y))
            print(f"{seed} | {name} | {e0:.4e} | {em:.4e} | {e1:.4e} | {frac:.4f}", flush=True)
    print(f"pilot_done: {time.perf_counter() - t0:.1f}")


if __name__ == "__main__":
    main()
