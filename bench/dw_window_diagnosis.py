"""What each window step of DW-golden / DW-guarded does on a full machine (docs/operation.md, "The DW-golden runaway").

Runs one operation-study task (machine A, the quiet site of profile 'operational' without population and
energy jitter, as the paired hour) from a cached static phase (--static-dir: a directory holding the study's
`<machine>_<key>.npz`; read only, a missing file is computed and written there), with the study task's own
BPM-noise seed (DW-golden:10 at gain 0.1), so DW-golden reproduces the study's samples. Every window step is
recorded: its kick change, split into the part the trajectory term asks for and the part the difference terms
ask for (the free solve with one right-hand side only), the cosine of the two, the window's measured difference
objective before and predicted after, the golden orbit's rms and walk, the line feedback's residual; every
--eps-every steps the emittance as set. Prints means per sweep of the windows and the per-minute samples,
and writes everything as JSON (--out).

    nice -n 5 python bench/dw_window_diagnosis.py --static-dir /tmp/static --seed 3 --minutes 15 --out s3.json
"""
import argparse
import json
import time

import numpy as np

from clic_vacc.control.in_process import InProcessMachine
from clic_vacc.correction import feedback as fbm
from clic_vacc.correction.settings import NOMINAL
from clic_vacc.correction.solver import NoValidReadings, solve_window
from clic_vacc.correction.strategies import StrategyRun, run_strategy
from clic_vacc.engine.config import load_machine_config
from clic_vacc.engine.ground_motion import PULSE_RATE
from clic_vacc.engine.machine import Machine
from clic_vacc.studies import operation as op
from clic_vacc.studies.study import machine_seed

QUIET = {"bunch_population_jitter": 0.0, "energy_jitter": 0.0}


def _task(seed, strategy, options):
    return op.make_operation_tasks(["A"], [seed], [strategy], 3600, profile="operational", machine_overrides=QUIET,
                                   options=options, sample_s=60)[0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--static-dir", required=True)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--minutes", type=float, default=15.0)
    ap.add_argument("--strategy", default="DW-golden:10")
    ap.add_argument("--eps-every", type=int, default=25, help="window steps between two emittances as set")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    task = _task(a.seed, a.strategy, {"gain": 0.1})
    study = _task(a.seed, "DW-golden:10", {"gain": 0.1})  # the study's BPM-noise stream: runs pair with its record
    st = op.static_phase(task, a.static_dir)
    m = Machine(load_machine_config(task.machine, **task.overrides()), seed=machine_seed(task.machine, task.seed),
                noise_seed=int(study.task_id[:8], 16), bpm_resolution=task.bpm_resolution,
                longitudinal_jitter=task.longitudinal_jitter)
    iface = InProcessMachine(m)
    iface.set_correctors(st["kicks_x"], st["kicks_y"])
    lay = iface.layout
    golden = (st["golden_x"], st["golden_y"])
    target = [golden[0].copy(), golden[1].copy()]  # the loop's golden orbit, moved the same way
    cs, bs = np.asarray(lay.corrector_s, float), np.asarray(lay.bpm_s, float)
    rec, original, t0 = [], fbm._window_step, time.time()

    def recorded(settings, lay_, resp, terms, window, nominal, diffs, kicks, gain, reference):
        corr, bpms = window
        local = settings.at(float(lay.corrector_s[corr[0]]))
        before = [kicks[0].copy(), kicks[1].copy()]
        e = dict(step=len(rec), t=iface.pulses_used() / PULSE_RATE, first=int(corr[0]))
        p = 1  # the vertical plane
        u_abs = nominal[p] if reference is None else nominal[p] - reference[p]
        r0 = resp[NOMINAL][p][:, corr]

        def part(ua, scale):  # the free solve with one right-hand side only
            blocks = [(r0[bpms], ua[bpms], local.weight_abs)]
            blocks += [((resp[c][p][:, corr] - r0)[bpms], scale * diffs[c][p][bpms], w) for c, w in terms]
            try:
                return solve_window(blocks, local.svd_cut, local.tikhonov, None)
            except NoValidReadings:
                return np.zeros(len(corr))
        da, dd = part(u_abs, 0.0), part(np.zeros_like(u_abs), 1.0)
        e.update(dk_trajectory=float(gain * np.linalg.norm(da)), dk_difference=float(gain * np.linalg.norm(dd)),
                 cos=float(np.dot(da, dd) / (np.linalg.norm(da) * np.linalg.norm(dd) + 1e-30)),
                 J_diff=float(sum(w * np.nansum(diffs[c][p][bpms] ** 2) for c, w in terms)),
                 residual=float(np.sqrt(np.nanmean((nominal[p] - target[p]) ** 2))))
        skipped = original(settings, lay_, resp, terms, window, nominal, diffs, kicks, gain, reference)
        after = cs[corr[-1] + 1] if corr[-1] + 1 < cs.size else np.inf
        inside = (bs > cs[corr[0]]) & (bs < after)
        for q in (0, 1):
            target[q][inside] += (resp[NOMINAL][q][:, corr] @ (kicks[q][corr] - before[q][corr]))[inside]
        dk = kicks[p][corr] - before[p][corr]
        e.update(dk=float(np.linalg.norm(dk)),
                 J_diff_after=float(sum(w * np.nansum((diffs[c][p][bpms] + (resp[c][p][:, corr] - r0)[bpms] @ dk) ** 2)
                                        for c, w in terms)),
                 target_rms=float(np.sqrt(np.mean(target[p] ** 2))),
                 walk=float(np.sqrt(np.mean((target[p] - golden[p]) ** 2))),
                 kick_rms=float(np.sqrt(np.mean(kicks[p] ** 2))))
        if len(rec) % a.eps_every == 0:
            e["eps_set"] = float(m.final_truth_emittance()[1])
        rec.append(e)
        return skipped

    fbm._window_step = recorded
    n = int(round(a.minutes * 60 * PULSE_RATE))
    run = StrategyRun(task.parsed())
    obs = op._Observer(m, run, n, int(round(60 * PULSE_RATE)))
    op._observe(m, obs)
    run_strategy(iface, task.parsed(), n, responses=st["responses"], dw=task.dw_settings(), run=run, golden=golden)
    m.flush()
    fbm._window_step = original
    nw = len(fbm.windows_for(lay, task.dw_settings()))
    print(f"{a.strategy}, seed {a.seed}, {a.minutes:g} min ({time.time() - t0:.0f} s); per sweep of {nw} windows: "
          "|dk| / trajectory part / difference part [urad], cos, target rms, walk, residual [um], J_diff [1e-12 m^2], "
          "eps as set [1e-8 m rad]")
    for i in range(0, len(rec), nw):
        sweep = rec[i:i + nw]

        def mean(k):
            return np.mean([e[k] for e in sweep if k in e])
        print(f"  {i // nw + 1:3d} t={mean('t') / 60:5.1f} min  {mean('dk') * 1e6:.2f} / {mean('dk_trajectory') * 1e6:.3f} / "
              f"{mean('dk_difference') * 1e6:.2f}  {mean('cos'):+.2f}  {mean('target_rms') * 1e6:.2f} {mean('walk') * 1e6:.2f} "
              f"{mean('residual') * 1e6:.2f}  {mean('J_diff') * 1e12:.0f}  {mean('eps_set') / 1e-8:.2f}")
    print("delivered per minute [1e-8 m rad]:", " ".join(f"{v / 1e-8:.2f}" for v in obs.samples["eps_mean"]))
    print("orbit rms per minute [um]:", " ".join(f"{v * 1e6:.2f}" for v in obs.samples["orbit_rms_y"]))
    with open(a.out, "w", encoding="utf-8") as fh:
        json.dump(dict(steps=rec, samples=obs.samples, kicks_y=[float(v) for v in iface.correctors()[1]],
                       target_y=[float(v) for v in target[1]]), fh)


if __name__ == "__main__":
    main()
