"""Command line: `python -m clic_vacc <command>` (also installed as lib/clic_vacc/clic_vacc).

Commands:
  track   build a machine, apply its seeded misalignments, track one pulse,
          print the emittance along the linac and plot emittance and trajectory
  correct run one correction in-process and report before/after
  study   methods x machines x seeds x BPM resolutions, parallel (Dask), resumable
  summary re-make the summary and plots of a study directory
  operation strategies against time on drifting machines (docs/operation.md), resumable
  twiss   design optics (beta, phase advance, energy) and dispersion along s,
          slice offsets and slice emittance along the bunch at chosen s
  export  write a built machine as JSON or CSV tables (or an xtrack line / MAD-X sequence)
  report  plots from an MCAP log of a ROS run
  recover rewrite an MCAP log cut short by a crash into a complete one
          (also installed as `recover`: ros2 run clic_vacc recover IN OUT)
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

# correction.settings.RESPONSES and the deprecated alias (kept here: the parser imports no physics)
RESPONSE_CHOICES = ("measured", "paper", "wakefree", "model")


def _file_backend():
    """The CLI writes image files: choose the non-interactive backend (the
    library never selects one; scripts and notebooks choose their own)."""
    import matplotlib

    matplotlib.use("Agg")


def _machine_overrides(args) -> dict:
    """Machine parameter overrides: the --profile's ('name' or 'name:variant'), then --set's."""
    over = {}
    if getattr(args, "profile", None):
        from .engine.profiles import load_profile

        name, _, variant = args.profile.partition(":")
        over.update(load_profile(name, variant or None))
    over.update(json.loads(args.set) if getattr(args, "set", None) else {})
    return over


def _machine(args):
    from .engine.config import load_machine_config
    from .engine.machine import Machine

    cfg = load_machine_config(args.machine, **_machine_overrides(args))
    return Machine(cfg, seed=None if args.seed < 0 else args.seed,
                   misalignment=getattr(args, "misalignment", None) or None)


def cmd_track(args) -> int:
    t0 = time.perf_counter()
    m = _machine(args)
    p = m.pulse(profile=True)
    ex0, ey0 = m.initial_emittance()
    print(f"machine {m.cfg.name}, seed {m.seed}: {m.lattice.length:.1f} m, {m.n_correctors} quadrupoles, "
          f"{m.n_bpms} BPMs, {m.lattice.n_structures} structures")
    print(f"initial gamma*eps: x {ex0:.4e}  y {ey0:.4e} m rad")
    print(f"{'s [m]':>8} {'E [GeV]':>8} {'eps_x [m rad]':>14} {'eps_y [m rad]':>14} {'y rms [um]':>11} {'transm.':>8}")
    lat = m.lattice
    for s_mark in np.arange(0.0, lat.length + 1.0, args.every):
        i = min(int(np.searchsorted(lat.bpm_s, s_mark)), m.n_bpms - 1)
        lo = max(0, i - 10)
        yrms = np.sqrt(np.nanmean(p.truth.centroid_y[lo:i + 1] ** 2)) * 1e6
        print(f"{lat.bpm_s[i]:8.1f} {lat.bpm_energy[i] / 1e9:8.2f} {p.truth.profile_x[i]:14.4e} "
              f"{p.truth.profile_y[i]:14.4e} {yrms:11.2f} {p.truth.transmission[i]:8.3f}")
    print(f"final gamma*eps: x {p.truth.emittance_x:.4e}  y {p.truth.emittance_y:.4e} m rad "
          f"(growth y {p.truth.emittance_y / ey0 - 1:+.3g}); correlated energy spread "
          f"{p.truth.energy_spread_correlated * 100:.3f} %")
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        path = os.path.join(args.out, f"track_{m.cfg.name}_seed{m.seed}.png")
        _plot_track(m, p, path)
        print(f"plot: {path}")
    print(f"wall time {time.perf_counter() - t0:.1f} s")
    return 0


def _plot_track(m, p, path):
    _file_backend()
    import matplotlib.pyplot as plt

    s = m.lattice.bpm_s
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    a1.semilogy(s, p.truth.profile_y, label=r"$\gamma\epsilon_y$")
    a1.semilogy(s, p.truth.profile_x, label=r"$\gamma\epsilon_x$")
    a1.set_ylabel("normalized emittance [m rad]")
    a1.legend()
    a1.set_title(f"machine {m.cfg.name}, seed {m.seed}: one pulse")
    a2.plot(s, p.bpm_y * 1e6, ".", ms=2, label="BPM reading y")
    a2.plot(s, p.truth.centroid_y * 1e6, lw=0.8, label="true centroid y")
    a2.set_ylabel("[um]")
    a2.set_xlabel("s [m]")
    a2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cmd_correct(args) -> int:
    from .correction.loop import run_correction
    from .correction.settings import CorrectionSettings
    from .control.in_process import InProcessMachine

    m = _machine(args)
    if args.bpm_resolution is not None:
        m.bpm_resolution = args.bpm_resolution
    settings = CorrectionSettings.from_dict(dict(json.loads(args.settings or "{}"), method=args.method,
                                                 response=args.response))
    before = m.pulse(force_tracking=True).truth
    t0 = time.perf_counter()

    def progress(ev):
        if not args.quiet:
            print(f"window {ev.window + 1:3d}/{ev.n_windows} [{ev.method}] correctors {ev.first_corrector}-"
                  f"{ev.last_corrector}: rms {ev.residual_before * 1e6:8.2f} -> {ev.residual_after * 1e6:8.2f} um, "
                  f"pulses {ev.pulses_used}", flush=True)

    res = run_correction(InProcessMachine(m), settings, progress=progress)
    after = m.pulse(force_tracking=True).truth
    print(f"{settings.method} ({settings.response} responses): final gamma*eps_y {before.emittance_y:.4e} -> "
          f"{after.emittance_y:.4e} m rad, x {before.emittance_x:.4e} -> {after.emittance_x:.4e}; "
          f"{res.pulses_used} pulses, {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_study(args) -> int:
    from .studies.study import make_tasks, plot_study, run_study, write_summary

    seeds = range(args.first_seed, args.first_seed + args.seeds)
    tasks = make_tasks(args.machines.split(","), args.methods.split(","), seeds,
                       [float(v) for v in args.resolutions.split(",")],
                       overrides=json.loads(args.settings or "{}"),
                       machine_overrides=_machine_overrides(args))
    print(f"study: {len(tasks)} tasks -> {args.out}", flush=True)
    _file_backend()
    t0 = time.perf_counter()
    results = run_study(tasks, args.out, workers=args.workers, scheduler=args.scheduler,
                        progress_bar=not args.quiet)
    files = write_summary(results, args.out) + plot_study(results, args.out)
    print(open(files[2], encoding="utf-8").read())
    print(f"{len(results)} results, wall time {time.perf_counter() - t0:.1f} s; files: " + ", ".join(files))
    return 0


def cmd_summary(args) -> int:
    from .studies.study import plot_study, study_results, write_summary

    _file_backend()
    results = study_results(args.out)
    files = write_summary(results, args.out) + plot_study(results, args.out)
    print(open(files[2], encoding="utf-8").read())
    return 0


def cmd_operation(args) -> int:
    from .studies.operation import (make_operation_tasks, operation_results, plot_operation, run_operation_study,
                                    write_operation_summary)

    _file_backend()
    if args.summary_only:
        results = operation_results(args.out)
    else:
        over = json.loads(args.set) if args.set else {}
        if not isinstance(over, dict):
            raise ValueError("--set must be a JSON object")
        tasks = make_operation_tasks(args.machines.split(","), range(args.first_seed, args.first_seed + args.seeds),
                                     [s for s in args.strategies.split(",") if s], args.duration,
                                     profile=args.profile, machine_overrides=over,
                                     settings=json.loads(args.settings or "{}"),
                                     options=json.loads(args.options or "{}"), sample_s=args.sample,
                                     bpm_resolution=args.bpm_resolution,
                                     longitudinal_jitter=args.longitudinal_jitter)
        print(f"operation: {len(tasks)} tasks -> {args.out}", flush=True)
        t0 = time.perf_counter()
        results = run_operation_study(tasks, args.out, workers=args.workers, scheduler=args.scheduler,
                                      progress_bar=not args.quiet)
        print(f"{len(results)} results, wall time {time.perf_counter() - t0:.1f} s")
    files = write_operation_summary(results, args.out) + plot_operation(results, args.out)
    print(open(files[1], encoding="utf-8").read())
    print("files: " + ", ".join(files))
    return 0


def _locations(text: str, lattice) -> list[float]:
    """s [m] of the BPMs named by a comma list of s values or 'end', each BPM once."""
    from .engine.beam_diagnostics import bpm_at

    bpms = []
    for v in (t.strip() for t in text.split(",")):
        if v:
            j = bpm_at(lattice, lattice.length if v == "end" else float(v))
            if j not in bpms:
                bpms.append(j)
    return [float(lattice.bpm_s[j]) for j in bpms]


def cmd_twiss(args) -> int:
    """Design optics and dispersion along s; the bunch slice by slice at chosen s."""
    import csv

    from .correction.loop import run_correction
    from .correction.settings import CorrectionSettings
    from .engine.beam_diagnostics import bunch_at
    from .control.in_process import InProcessMachine
    from .engine.optics import TABLE_COLUMNS, optics_table

    t0 = time.perf_counter()
    m = _machine(args)
    lat = m.lattice
    aligned = m.seed is None and not args.misalignment
    print(f"machine {m.cfg.name}: {lat.length:.1f} m, {m.n_correctors} quadrupoles, {m.n_bpms} BPMs; "
          f"design energy {m.cfg.injection_energy / 1e9:.2f} -> {lat.bpm_energy[-1] / 1e9:.2f} GeV")
    print("misalignments: " + ("none (aligned design line: no bends, so no dispersion)" if aligned
                                else f"seed {m.seed}" if m.seed is not None else args.misalignment))
    tab = optics_table(lat, m.cfg, None if aligned else m.misalignment, *m.corrector_kicks())
    print(f"{'s [m]':>8} {'E [GeV]':>8} {'beta_x [m]':>10} {'beta_y [m]':>10} {'mu_x/2pi':>9} {'mu_y/2pi':>9} "
          f"{'D_y const [mm]':>14} {'D_y inj [mm]':>12}")
    shown = sorted({int(min(np.searchsorted(lat.bpm_s, v), m.n_bpms - 1))
                    for v in np.arange(0.0, lat.length + 1.0, args.every)})
    for i in shown:
        print(f"{tab['s'][i]:8.1f} {tab['energy'][i] / 1e9:8.2f} {tab['beta_x'][i]:10.3f} {tab['beta_y'][i]:10.3f} "
              f"{tab['phase_x'][i] / (2 * math.pi):9.3f} {tab['phase_y'][i] / (2 * math.pi):9.3f} "
              f"{tab['dy_constant'][i] * 1e3:14.4f} {tab['dy_injection'][i] * 1e3:12.4f}")
    print(f"rms D_y over the BPMs: constant offset {np.sqrt(np.mean(tab['dy_constant'] ** 2)) * 1e3:.4f} mm, "
          f"injection offset {np.sqrt(np.mean(tab['dy_injection'] ** 2)) * 1e3:.4f} mm")
    if args.csv:
        os.makedirs(os.path.dirname(os.path.abspath(args.csv)), exist_ok=True)
        with open(args.csv, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(TABLE_COLUMNS)
            for i in range(m.n_bpms):
                w.writerow([int(tab["bpm"][i])] + [repr(float(tab[c][i])) for c in TABLE_COLUMNS[1:]])
        print(f"csv: {args.csv}")

    where = _locations(args.at, lat)
    states = [bunch_at(m, where, "uncorrected" if not any(np.any(k) for k in m.corrector_kicks()) else "as set")]
    if args.correct:
        settings = CorrectionSettings.from_dict(dict(method=args.correct, response=args.response))
        res = run_correction(InProcessMachine(m), settings)
        states.append(bunch_at(m, where, f"after {args.correct}"))
        print(f"{args.correct} ({args.response} responses): {res.pulses_used} pulses")
    e0y = m.initial_emittance()[1]
    print(f"{'state':>16} {'s [m]':>8} {'y centroid [um]':>15} {'rms slice dy [um]':>17} {'slice eps_y max':>15} "
          f"{'projected eps_y':>15} [m rad]")
    for diags in states:
        for d in diags:
            ok = d.charge_fraction > 0
            spread = float(np.sqrt(np.sum(d.charge_fraction[ok] * (d.y[ok] - d.centroid_y) ** 2)
                                   / np.sum(d.charge_fraction[ok])))
            print(f"{d.label:>16} {d.s:8.1f} {d.centroid_y * 1e6:15.3f} {spread * 1e6:17.4f} "
                  f"{np.nanmax(d.emittance_y):15.4e} {d.projected_y:15.4e}")
    if args.out:
        _file_backend()
        import matplotlib.pyplot as plt

        from .studies import figures
        from .logs.report import save_figure

        os.makedirs(args.out, exist_ok=True)
        opt = m.design_optics()
        fig, axes = plt.subplots(4, 1, figsize=(9, 11), sharex=True)
        figures.beta_functions(opt, axes[0], title=f"machine {m.cfg.name}: design optics")
        figures.phase_advance(opt, axes[1])
        figures.design_energy(opt, axes[2])
        figures.dispersion(tab["s"], {"D_y, constant momentum offset": tab["dy_constant"],
                                      "D_y, injection offset": tab["dy_injection"]}, axes[3],
                           title="aligned: D = 0" if aligned else None)
        tag = f"{m.cfg.name}" + ("" if aligned else f"_seed{m.seed}")
        files = [save_figure(fig, args.out, f"optics_{tag}.png")]
        fig, axes = plt.subplots(len(states), 2, figsize=(12, 4.2 * len(states)), squeeze=False)
        for row, diags in zip(axes, states):
            figures.slice_offsets(diags, row[0], title=f"slice offsets ({diags[0].label})")
            figures.slice_emittance(diags, row[1], initial=e0y, title=f"slice emittance ({diags[0].label})")
        files.append(save_figure(fig, args.out, f"slices_{tag}.png"))
        for f in files:
            print(f"plot: {f}")
    print(f"wall time {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_export(args) -> int:
    from .engine.export import export_as

    for f in export_as(_machine(args), args.path, args.format):
        print(f)
    return 0


SEED_FINAL = {"DW": 10e-8, "DF+WF": 20e-8, "DW-schedule": 10e-8}  # seed, about (machine A; C: DW-schedule)


def cmd_figures(args) -> int:
    """Seed-style figures: Fig. 1 per machine, emittance along s and final emittance per method."""
    _file_backend()
    import matplotlib.pyplot as plt

    from .studies import figures
    from .engine.config import load_machine_config
    from .engine.machine import Machine
    from .logs.report import save_figure
    from .studies.seed_facts import fig1_trajectories
    from .studies.study import completed, machine_seed, study_results

    os.makedirs(args.out, exist_ok=True)
    written = []
    for name in [n for n in (args.fig1 or "").split(",") if n]:
        m = Machine(load_machine_config(name), seed=machine_seed(name, args.seed), bpm_resolution=0.0)
        s, u10, u0 = fig1_trajectories(m)
        fig, ax = plt.subplots(figsize=(8, 4.5))
        figures.fig1(s, u10, u0, ax=ax)
        ax.set_title(f"machine {name} (seed {args.seed}), uncorrected: " + ax.get_title().split(": ", 1)[-1])
        written.append(save_figure(fig, args.out, f"fig1_{name}.png"))
    results = completed(study_results(*args.study))
    by = {}
    for r in results:
        if r.get("overrides") or r.get("machine_overrides") or r["bpm_resolution"] != args.resolution:
            continue  # the main tables: default settings at the chosen resolution
        by.setdefault(r["machine"], {}).setdefault(r["recipe"], []).append(r)
    for machine, recipes in sorted(by.items()):
        fig, ax = plt.subplots(figsize=(8, 5))
        figures.emittance_along_s(recipes, ax=ax, title=f"machine {machine}: emittance along the linac")
        written.append(save_figure(fig, args.out, f"emittance_vs_s_{machine}.png"))
        fig, ax = plt.subplots(figsize=(8, 5))
        figures.final_emittance(recipes, ax=ax, title=f"machine {machine}: final emittance (line: median)",
                                seed_values=None if machine.endswith("-bane") else SEED_FINAL)
        written.append(save_figure(fig, args.out, f"final_emittance_{machine}.png"))
    for f in written:
        print(f)
    return 0


def cmd_tables(args) -> int:
    """Markdown tables of study results beside the seed's numbers."""
    from .studies.study import study_results
    from .studies.tables import reproduction_table

    results = study_results(*args.study)
    if args.machines:
        results = [r for r in results if r["machine"] in args.machines.split(",")]
    print(reproduction_table(results))
    return 0


def cmd_report(args) -> int:
    from .logs.report import make_report

    _file_backend()
    for f in make_report(args.log, args.out):
        print(f)
    return 0


def cmd_recover(args) -> int:
    from .logs.mcap_recover import recover_log

    print(recover_log(args.input, args.output, force=args.force).line())
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="clic_vacc", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    def machine_args(sp, seed=1):
        sp.add_argument("--machine", default="A", help="A, B, C or a machine YAML path (default A)")
        sp.add_argument("--seed", type=int, default=seed, help=f"misalignment seed; -1 = perfectly aligned "
                                                               f"(default {seed})")
        sp.add_argument("--misalignment", help="misalignment file (.npz/.json) instead of a seed")
        sp.add_argument("--set", help='JSON of machine parameter overrides, e.g. \'{"final_energy": 30e9}\'')
        sp.add_argument("--profile", help="parameter profile applied before --set: 'operational', "
                                          "'operational:noisy' or a path (docs/operation.md)")

    sp = sub.add_parser("track", help="track one pulse and print/plot the emittance along the linac")
    machine_args(sp)
    sp.add_argument("--every", type=float, default=200.0, help="print spacing [m]")
    sp.add_argument("--out", default="out", help="plot directory ('' = no plot)")
    sp.set_defaults(fn=cmd_track)

    sp = sub.add_parser("correct", help="run one correction in-process")
    machine_args(sp)
    sp.add_argument("--method", default="DW")
    sp.add_argument("--response", default="measured", choices=RESPONSE_CHOICES,
                    help="measured; paper (the seed's eqs. 1-3); wakefree (all wake-free optics; 'model': "
                         "deprecated alias)")
    sp.add_argument("--bpm-resolution", type=float)
    sp.add_argument("--settings", help="JSON of CorrectionSettings overrides")
    sp.add_argument("--quiet", action="store_true")
    sp.set_defaults(fn=cmd_correct)

    sp = sub.add_parser("study", help="many machines x methods, parallel and resumable")
    sp.add_argument("--machines", default="A")
    sp.add_argument("--methods", default="pre-aligned,one-to-one,DF+WF,MW,MW+DF,DW,DW-schedule")
    sp.add_argument("--seeds", type=int, default=20, help="number of random machines")
    sp.add_argument("--first-seed", type=int, default=1)
    sp.add_argument("--resolutions", default="1e-7", help="comma list of BPM resolutions [m]")
    sp.add_argument("--settings", help="JSON of CorrectionSettings overrides for every task")
    sp.add_argument("--set", help="JSON of machine parameter overrides for every task (after --profile), "
                                  "e.g. one error at a level: '{\"incoming_jitter_position\": 0.1}'")
    sp.add_argument("--profile", help="parameter profile for every task, applied before --set: 'operational', "
                                      "'operational:noisy' or a path (docs/operation.md)")
    sp.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
    sp.add_argument("--scheduler", help="address of an existing Dask scheduler (tcp://host:8786)")
    sp.add_argument("--out", default="out/study")
    sp.add_argument("--quiet", action="store_true")
    sp.set_defaults(fn=cmd_study)

    sp = sub.add_parser("operation", help="the operation study: strategies against time on drifting machines "
                                          "(docs/operation.md), parallel and resumable")
    sp.add_argument("--machines", default="A")
    sp.add_argument("--seeds", type=int, default=10, help="number of random machines")
    sp.add_argument("--first-seed", type=int, default=1)
    sp.add_argument("--strategies", default="none,one-to-one,golden-orbit,golden-line,periodic-DW:600,DW-golden:10,"
                                            "DW-golden:50,DW-golden:200,DW-golden:1000,DFS-online:10,DFS-golden:10",
                    help="comma list (correction/strategies.py): none, one-to-one[:N pulses a step], golden-orbit[:N], "
                         "golden-line[:N] (whole line), periodic-DW:T [s], DW-feedback:k, DW-golden:k (beside "
                         "golden-line), DW-guarded:k (DW-golden, window steps toward the moved golden orbit), "
                         "DFS-online:k, DFS-golden:k (beside golden-line) (a test pulse every k pulses); "
                         "DW-golden, DW-guarded, DFS-golden also as kind:k/T (window steps for the first T s, "
                         "then golden-line holds the orbit they reached)")
    sp.add_argument("--duration", type=float, default=3600.0, help="machine time of each run [s]")
    sp.add_argument("--sample", type=float, default=30.0, help="machine time per recorded sample [s]")
    sp.add_argument("--profile", default="operational:noisy", help="parameter profile ('' = none), before --set")
    sp.add_argument("--set", help="JSON of machine parameter overrides after the profile, e.g. "
                                  "'{\"final_energy\": 20e9}'")
    sp.add_argument("--settings", help="JSON of CorrectionSettings overrides of the DW set-up")
    sp.add_argument("--options", help='JSON of strategy options for every feedback: {"gain": 0.5, "averages": 2}')
    sp.add_argument("--bpm-resolution", type=float, help="BPM resolution [m] (default: the machine file's)")
    sp.add_argument("--longitudinal-jitter", default="tracked", choices=("tracked", "derivative"),
                    help="pulses with population/energy jitter: tracked one by one (exact) or from the "
                         "interpolation model (engine/jitter_model.py; slower on a moving full A)")
    sp.add_argument("--workers", type=int, help="local worker processes (default: all cores; 0 = in this process)")
    sp.add_argument("--scheduler", help="address of an existing Dask scheduler (tcp://host:8786)")
    sp.add_argument("--out", default="out/operation")
    sp.add_argument("--summary-only", action="store_true", help="re-make the summary and figures of --out only")
    sp.add_argument("--quiet", action="store_true")
    sp.set_defaults(fn=cmd_operation)

    sp = sub.add_parser("summary", help="re-make the summary and plots of a study directory")
    sp.add_argument("--out", default="out/study")
    sp.set_defaults(fn=cmd_summary)

    sp = sub.add_parser("twiss", help="design optics and dispersion along s; slice offsets and emittance "
                                      "along the bunch")
    machine_args(sp, seed=-1)
    sp.add_argument("--every", type=float, default=200.0, help="print spacing [m]")
    sp.add_argument("--at", default="100,800,end",
                    help="where to show the bunch slice by slice: comma list of s [m] or 'end' (the first BPM at "
                         "or after each)")
    sp.add_argument("--correct", metavar="METHOD", help="also show the bunch after this correction (e.g. DW)")
    sp.add_argument("--response", default="measured", choices=RESPONSE_CHOICES,
                    help="measured; paper (the seed's eqs. 1-3); wakefree (all wake-free optics; 'model': "
                         "deprecated alias)")
    sp.add_argument("--csv", help="write the table at every BPM to this CSV file")
    sp.add_argument("--out", default="out/twiss", help="plot directory ('' = no plot)")
    sp.set_defaults(fn=cmd_twiss)

    sp = sub.add_parser("export", help="export the built machine (elements, offsets, beam) as JSON or CSV")
    machine_args(sp)
    sp.add_argument("path", help="output .json or .csv (tables), .xtrack.json (xtrack Line), .madx (MAD-X sequence)")
    sp.add_argument("--format", default="auto", choices=["auto", "json", "csv", "xtrack", "madx"],
                    help="default: from the file name (docs/optics.md)")
    sp.set_defaults(fn=cmd_export)

    sp = sub.add_parser("figures", help="seed-style figures: Fig. 1, emittance along s and final emittance per method")
    sp.add_argument("--fig1", default="A,B,C", help="machines for Fig. 1 (comma list; '' = none)")
    sp.add_argument("--seed", type=int, default=1, help="misalignment seed for Fig. 1")
    sp.add_argument("--study", action="append", default=[], help="study directory (repeatable)")
    sp.add_argument("--resolution", type=float, default=1e-7, help="BPM resolution of the main tables [m]")
    sp.add_argument("--out", default="out/figures")
    sp.set_defaults(fn=cmd_figures)

    sp = sub.add_parser("tables", help="markdown tables of study results beside the seed's numbers")
    sp.add_argument("--study", action="append", default=[], help="study directory (repeatable)")
    sp.add_argument("--machines", help="comma list to keep")
    sp.set_defaults(fn=cmd_tables)

    sp = sub.add_parser("report", help="plots from an MCAP log of a ROS run")
    sp.add_argument("log", help="the .mcap file")
    sp.add_argument("--out", default="out/report")
    sp.set_defaults(fn=cmd_report)

    sp = sub.add_parser("recover", help="rewrite an MCAP log cut short by a crash into a complete one",
                        description="Copy every schema, channel, message and metadata record of IN up to "
                                    "its last complete chunk into OUT, with a summary section, so that "
                                    "rosbags, mcap, ros2 bag and Foxglove read it. IN is never modified.")
    sp.add_argument("input", metavar="IN", help="the cut .mcap file")
    sp.add_argument("output", metavar="OUT", help="the complete .mcap file to write")
    sp.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    sp.set_defaults(fn=cmd_recover)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.fn(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, json.JSONDecodeError) as exc:  # ConfigError, SettingError are ValueErrors
        print(f"clic_vacc {args.command}: error: {exc}", file=sys.stderr)
        return 2


def recover_main(argv=None) -> int:
    """The `recover` executable (`ros2 run clic_vacc recover IN OUT`)."""
    return main(["recover", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
