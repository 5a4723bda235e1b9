"""Benchmark: machine A in operation for a span of machine time, in-process.

The operational profile (machines/profiles/operational.yaml: quiet-site ATL
ground motion 1e-18 m^2/(s m), 1.5 nm quadrupole vibration, incoming,
population and energy jitter, BPM gain errors and offset drift, corrector
calibration and gradient errors; `--site noisy` for the noisy site;
`--ground-only` for the ground motion alone, as this bench ran before the
errors existed) and the interleaved DW feedback (a test pulse every `--every`
pulses, N/10 at p0 +- delta, gain `--gain`; responses measured once at start-up,
inside machine time) beside the whole-line golden-orbit feedback (`--line-every`
pulses a step, 0: the window steps alone; its golden orbit is 100 nominal
pulses at start), as the strategy DW-golden:k runs it.
`--no-longitudinal-jitter` sets the population and energy jitter to 0 (the
reduced operation study of docs/operation.md: then no pulse needs tracking).
Pulses with population or energy jitter are tracked one by one
(`--longitudinal-jitter tracked`, default: exact) or taken from the derivative
model (`derivative`, engine/jitter_model.py; its error on full A is measured
by bench/jitter_model.py).

The start is the machine DW-corrected by the procedure on its static twin (the
same machine, seed and static errors, ground motion, vibration and BPM drift
off, as the operation study's static phase; reported, not timed). Prints the
start-up (model builds, structure responses, response measurement) and the pulse loop separately, the machine time run, the test
fraction and the truth emittance at the start and at the end; the last line is
`online_hour_s: X`, the wall time of one hour of machine time (180,000 pulses):
measured when `--seconds 3600`, else extrapolated from the loop's rate (said so
on the line before).
Usage: python bench/online.py [--machine A] [--final-energy eV] [--seconds 3600] [--every 10] [--gain 0.1]
                              [--line-every 10] [--site noisy] [--ground-only] [--no-longitudinal-jitter]
                              [--longitudinal-jitter tracked|derivative]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from clic_vacc.control.in_process import InProcessMachine  # noqa: E402
from clic_vacc.correction.feedback import FeedbackSettings, run_feedback  # noqa: E402
from clic_vacc.correction.loop import run_correction  # noqa: E402
from clic_vacc.correction.settings import CorrectionSettings  # noqa: E402
from clic_vacc.engine.config import load_machine_config  # noqa: E402
from clic_vacc.engine.ground_motion import PULSE_RATE  # noqa: E402
from clic_vacc.engine.machine import Machine  # noqa: E402
from clic_vacc.engine.profiles import load_profile  # noqa: E402
from clic_vacc.correction.strategies import LINE_GAIN  # noqa: E402
from clic_vacc.studies.operation import GOLDEN_PULSES, MOVING_PARAMETERS  # noqa: E402

GROUND = ("ground_motion_atl", "quadrupole_vibration_rms")  # --ground-only


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--machine", default="A")
    ap.add_argument("--final-energy", type=float, default=None, help="cut the linac at this energy [eV]")
    ap.add_argument("--seconds", type=float, default=3600.0, help="machine time to run [s]")
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--gain", type=float, default=0.1, help="the DW window steps' gain (DW-golden's in the study)")
    ap.add_argument("--line-every", type=int, default=10, help="pulses per whole-line orbit step (0: none)")
    ap.add_argument("--no-longitudinal-jitter", action="store_true", help="population and energy jitter 0")
    ap.add_argument("--site", default=None, help="profile variant (noisy)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--ground-only", action="store_true", help="ground motion and vibration only, no other error")
    ap.add_argument("--longitudinal-jitter", default="tracked", choices=("tracked", "derivative"))
    args = ap.parse_args()
    prof = load_profile("operational", args.site)
    if args.ground_only:
        prof = {k: v for k, v in prof.items() if k in GROUND}
    if args.no_longitudinal_jitter:
        prof = dict(prof, bunch_population_jitter=0.0, energy_jitter=0.0)
    over = dict(prof, **({} if args.final_energy is None else {"final_energy": args.final_energy}))
    s = CorrectionSettings(method="DW")
    # the start: the machine DW-corrected as a dedicated procedure on the static machine (not timed)
    t_dw = time.perf_counter()
    # the static twin: the same machine and static errors (gains, calibration, gradients), nothing moving
    twin = dict(over, **{k: 0.0 for k in MOVING_PARAMETERS})
    static = Machine(load_machine_config(args.machine, **twin), seed=args.seed,
                     longitudinal_jitter=args.longitudinal_jitter)
    dw = run_correction(InProcessMachine(static), s)
    print(f"DW procedure on the static machine (not timed below): {time.perf_counter() - t_dw:.1f} s, "
          f"gamma eps_y {static.pulse().truth.emittance_y:.4e} m")
    t0 = time.perf_counter()
    m = Machine(load_machine_config(args.machine, **over), seed=args.seed, longitudinal_jitter=args.longitudinal_jitter)
    iface = InProcessMachine(m)
    iface.set_correctors(dw.kicks_x, dw.kicks_y)
    print(f"machine {args.machine}: {m.n_correctors} correctors, {m.n_bpms} BPMs; profile {prof}; "
          f"population/energy-jitter pulses: {args.longitudinal_jitter}")
    e_start = m.pulse().truth.emittance_y
    n = int(round(args.seconds * PULSE_RATE))
    marks = {}

    def progress(entry):
        if "loop" not in marks:
            marks["loop"] = (time.perf_counter(), iface.pulses_used())

    line = {}
    if args.line_every > 0:  # the golden orbit: the corrected machine's orbit at start (inside machine time)
        g = iface.acquire(GOLDEN_PULSES)
        line = dict(line_every=args.line_every, line_gain=LINE_GAIN, golden=(g.x, g.y))
    print(f"DW feedback: every {args.every}, gain {args.gain}, 2 averages; line feedback: "
          f"{f'every {args.line_every} pulses, gain {LINE_GAIN}' if line else 'none'}")
    # the loop starts at the first kick change of the feedback (a line step, or without it a window step)
    res = run_feedback(iface, s, FeedbackSettings(every=args.every, averages=2, gain=args.gain, max_pulses=n, **line),
                       progress=progress, applied=progress)
    t_end = time.perf_counter()
    e_end = m.pulse().truth.emittance_y
    t_loop0, p_loop0 = marks.get("loop", (t0, 0))
    loop_pulses = iface.pulses_used() - p_loop0
    loop_s = t_end - t_loop0
    print(f"start-up (builds, structure responses, {res.response_pulses} response pulses): {t_loop0 - t0:.1f} s")
    print(f"feedback loop: {loop_pulses} pulses in {loop_s:.1f} s = {1e3 * loop_s / max(loop_pulses, 1):.3f} ms per pulse; "
          f"{len(res.steps)} window steps, {res.line_steps} line steps")
    print(f"machine time {m.time:.1f} s; beam {res.beam}")
    print(f"gamma eps_y (truth, one pulse each): start {e_start:.4e} m, end {e_end:.4e} m")
    if m.noise_free.jitters is not None:
        print(f"jitter model: {m.noise_free.jitters.stats()}")
    hour = 3600.0 * PULSE_RATE
    if n >= hour:
        value = t_end - t0
        print("one hour measured (start-up included)")
    else:
        value = (t_loop0 - t0) + loop_s * hour / max(loop_pulses, 1)
        print(f"extrapolated: start-up + the loop's rate over {int(hour)} pulses (ran {loop_pulses})")
    print(f"online_hour_s: {value:.1f}")


if __name__ == "__main__":
    main()
