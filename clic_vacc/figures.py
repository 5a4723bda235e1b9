"""Figures in the style of the seed's: Fig. 1 (the N/10 trajectory against the
wake-free one over 800 m), emittance along s per method (Figs. 2-5) and the
final emittance per method.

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
    ax.set_xlabel("window iteration")
    ax.set_ylabel(r"median final $\gamma\epsilon_y$ [m rad]")
    if title:
        ax.set_title(title)
    ax.legend(fontsize=8)
    return ax
