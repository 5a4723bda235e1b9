"""Figures in the style of the seed's: Fig. 1 (the N/10 trajectory against the
wake-free one over 800 m), emittance along s per method (Figs. 2-5) and the
final emittance per method; the design optics (beta, phase advance, design
energy, dispersion along s) and the bunch slice by slice (the "banana" of
slice offsets, slice emittance) for `python -m clic_vacc twiss`.

Every function draws into a matplotlib Axes it is given (or a new one) and
returns it; none selects a backend or saves a file, so scripts, notebooks
and the CLI decide that (`python -m clic_vacc figures`).
"""
from __future__ import annotations

import numpy as np


def _axes(ax):
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots(figsize=(8, 4.5))
    return ax


def fig1(s, u10, u0, ax=None, title: str | None = None):
    """The seed's Fig. 1: y(N/10, wakes) and y(N, wakes off) [um] against s [m]."""
    ax = _axes(ax)
    ax.plot(s, u0 * 1e6, lw=1.2, label="N, wakes off")
    ax.plot(s, u10 * 1e6, lw=1.0, ls="--", label="N/10, wakes on")
    ax.set_xlabel("s [m]")
    ax.set_ylabel("y [um]")
    rms = np.sqrt(np.mean((u10 - u0) ** 2)) / np.sqrt(np.mean(u0 ** 2))
    ax.set_title(title or f"uncorrected machine: rms difference / rms = {rms:.2f}")
    ax.legend(fontsize=8)
    return ax


def emittance_along_s(results_by_recipe: dict[str, list[dict]], ax=None, title: str | None = None):
    """Median gamma eps_y along s per recipe (study results, Figs. 2-5 of the seed)."""
    ax = _axes(ax)
    for name, rs in sorted(results_by_recipe.items()):
        prof = np.array([[np.nan if v is None else v for v in r["profile_y"]] for r in rs])
        with np.errstate(all="ignore"):
            ax.semilogy(rs[0]["profile_s"], np.nanmedian(prof, axis=0), label=f"{name} (n={len(rs)})")
    ax.set_xlabel("s [m]")
    ax.set_ylabel(r"median $\gamma\epsilon_y$ [m rad]")
    if title:
        ax.set_title(title)
    ax.legend(fontsize=8)
    return ax


def final_emittance(results_by_recipe: dict[str, list[dict]], ax=None, title: str | None = None,
                    seed_values: dict[str, float] | None = None):
    """Final gamma eps_y of every machine per recipe, the median as a bar; the
    seed's values (if given) as crosses."""
    ax = _axes(ax)
    names = sorted(results_by_recipe)
    for i, n in enumerate(names):
        d = np.array([np.inf if r["emittance_y"] is None else r["emittance_y"] for r in results_by_recipe[n]])
        ax.scatter(np.full(d.size, i) + np.linspace(-0.15, 0.15, d.size), np.where(np.isfinite(d), d, np.nan),
                   s=12)
        ax.hlines(np.median(d), i - 0.3, i + 0.3, color="k")
        if seed_values and n in seed_values:
            ax.plot([i], [seed_values[n]], "rx", ms=10, mew=2, label="seed" if i == 0 else None)
    ax.set_yscale("log")
    ax.set_xticks(range(len(names)), names, rotation=30, ha="right")
    ax.set_ylabel(r"final $\gamma\epsilon_y$ [m rad]")
    if title:
        ax.set_title(title)
    return ax


def emittance_vs_iteration(results_by_recipe: dict[str, list[dict]], ax=None, title: str | None = None):
    """Median gamma eps_y at the linac end [m rad] after each window iteration, per recipe
    (over the machines' common number of iterations)."""
    ax = _axes(ax)
    for name, rs in sorted(results_by_recipe.items()):
        hist = [r["history"] for r in rs if r.get("history")]
        if not hist:
            continue
        n = min(len(h) for h in hist)
        vals = np.array([[np.nan if e["emittance_y"] is None else e["emittance_y"] for e in h[:n]] for h in hist])
        with np.errstate(all="ignore"):
            ax.semilogy(np.arange(1, n + 1), np.nanmedian(vals, axis=0), label=name)
    return _finish(ax, "window iteration", r"median final $\gamma\epsilon_y$ [m rad]", title)


def _finish(ax, xlabel: str, ylabel: str, title: str | None, legend: int | None = 8):
    """Axis labels, the title if given, a legend of that font size (None: no legend)."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    if legend:
        ax.legend(fontsize=legend)
    return ax


# --------------------------------------------------------------- optics (twiss)
def _planes(ax, s, ux, uy, labels, ylabel, title):
    ax.plot(s, ux, lw=1.0, label=labels[0])
    ax.plot(s, uy, lw=1.0, ls="--", label=labels[1])
    return _finish(ax, "s [m]", ylabel, title)


def beta_functions(opt, ax=None, title: str | None = None):
    """beta_x, beta_y [m] of the design particle at the BPMs against s [m]."""
    return _planes(_axes(ax), opt.bpm_s, opt.beta_x, opt.beta_y, (r"$\beta_x$", r"$\beta_y$"),
                   r"$\beta$ at the BPMs [m]", title)


def phase_advance(opt, ax=None, title: str | None = None):
    """Betatron phase advance from the line entrance, mu / 2 pi [1], against s [m]."""
    return _planes(_axes(ax), opt.bpm_s, opt.phase_x / (2 * np.pi), opt.phase_y / (2 * np.pi),
                   (r"$\mu_x / 2\pi$", r"$\mu_y / 2\pi$"), r"phase advance $\mu / 2\pi$ [1]", title)


def design_energy(opt, ax=None, title: str | None = None):
    """Design energy [GeV] at the BPMs against s [m]."""
    ax = _axes(ax)
    ax.plot(opt.bpm_s, opt.bpm_energy / 1e9, lw=1.2)
    return _finish(ax, "s [m]", "design energy [GeV]", title, legend=None)


def dispersion(s, curves: dict, ax=None, title: str | None = None):
    """Dispersion curves {label: D [m]} at the BPMs against s [m], shown in mm."""
    ax = _axes(ax)
    for label, d in curves.items():
        ax.plot(s, np.asarray(d) * 1e3, lw=0.9, label=label)
    return _finish(ax, "s [m]", r"$D = du/d\delta$ [mm]", title, legend=8 if curves else None)


# ------------------------------------------------------------ along the bunch
def _along_bunch(ax, diags, values, ylabel, title, log=False):
    for d in diags:
        (ax.semilogy if log else ax.plot)(d.z * 1e3, values(d), ".-", ms=3, lw=0.9,
                                          label=f"{d.label} s = {d.s:.0f} m".strip())
    return _finish(ax, "z [mm] (head > 0)", ylabel, title, legend=7)


def slice_offsets(diags, ax=None, relative: bool = True, plane: str = "y", title: str | None = None):
    """The "banana": offset of every slice [um] against z [mm] (head at z > 0),
    one curve per SliceDiagnostics; relative=True subtracts the bunch centroid."""
    def values(d):
        u, c = (d.y, d.centroid_y) if plane == "y" else (d.x, d.centroid_x)
        return (u - (c if relative else 0.0)) * 1e6

    return _along_bunch(_axes(ax), diags, values,
                        f"slice {plane}" + (" - bunch centroid" if relative else "") + " [um]", title)


def slice_emittance(diags, ax=None, plane: str = "y", initial: float | None = None, title: str | None = None):
    """Normalised slice emittance [m rad] against z [mm], one curve per
    SliceDiagnostics; the injected emittance as a dotted line if given."""
    ax = _axes(ax)
    if initial is not None:
        ax.axhline(initial, color="0.5", ls=":", lw=1.0, label="injected")
    return _along_bunch(ax, diags, lambda d: d.emittance_y if plane == "y" else d.emittance_x,
                        rf"slice $\gamma\epsilon_{plane}$ [m rad]", title, log=True)


# ------------------------------------------------------------------ operation
def _median_over(rs, field: str) -> tuple[np.ndarray, np.ndarray]:
    """(t [s], median over the runs of samples[field]) on the runs' common sample times."""
    n = min(len(r["samples"]["t_s"]) for r in rs)
    t = np.asarray(rs[0]["samples"]["t_s"][:n], dtype=float)
    v = np.array([[np.nan if x is None else x for x in r["samples"][field][:n]] for r in rs], dtype=float)
    with np.errstate(all="ignore"):
        return t, np.nanmedian(v, axis=0)


def emittance_vs_time(results_by_strategy: dict[str, list[dict]], ax=None, title: str | None = None):
    """Operation study: median over machines of the mean gamma eps_y of the delivered pulses in
    each sample interval [m rad] against machine time [min], one curve per strategy; the median
    static optimum (the DW-corrected static machines) dotted."""
    ax = _axes(ax)
    static = []
    for name, rs in results_by_strategy.items():
        t, v = _median_over(rs, "eps_mean")
        ax.semilogy(t / 60.0, v, lw=1.0, label=f"{name} (n={len(rs)})")
        static += [r["static_emittance_y"] for r in rs]
    if static:
        ax.axhline(float(np.median(static)), color="k", ls=":", lw=1.0, label="static optimum (median)")
    return _finish(ax, "machine time [min]", r"$\gamma\epsilon_y$ of delivered pulses [m rad]", title, legend=7)


def emittance_vs_test_fraction(results_by_strategy: dict[str, list[dict]], ax=None, title: str | None = None):
    """Operation study, the trade-off: median time-averaged gamma eps_y [m rad] (bars: 10th-90th
    percentile over machines) against the fraction of the beam spent on tests [1] (symlog: the
    strategies without tests at 0), one point per strategy; the median static optimum dotted."""
    ax = _axes(ax)
    static, fractions = [], [1e-3]
    for name, rs in results_by_strategy.items():
        y = np.array([np.inf if r["emittance_y_mean"] is None else r["emittance_y_mean"] for r in rs])
        f = float(np.mean([r["test_fraction"] or 0.0 for r in rs]))
        fractions.append(f)
        med = float(np.median(y))
        lo, hi = (float(np.percentile(y, q)) if np.all(np.isfinite(y)) else np.nan for q in (10, 90))
        ax.errorbar([f], [med], yerr=[[med - lo], [hi - med]] if np.isfinite(lo) else None, fmt="o", ms=5,
                    capsize=3, label=name)
        static += [r["static_emittance_y"] for r in rs]
    if static:
        ax.axhline(float(np.median(static)), color="k", ls=":", lw=1.0, label="static optimum (median)")
    ax.set_yscale("log")
    ax.set_xscale("symlog", linthresh=1e-4)
    ax.set_xlim(-1e-5, 2.0 * max(fractions))  # the largest fraction inside the frame
    return _finish(ax, "fraction of the beam spent on tests", r"time-averaged $\gamma\epsilon_y$ [m rad]", title,
                   legend=7)
