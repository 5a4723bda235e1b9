"""What each operational error costs (issue 13, item 5): final gamma eps_y against each error's level.

Reads the results of error-cost studies, each written by
`python -m clic_vacc study --set '{<error>: <level>}' --out ROOT/<dir>`
(several levels and recipes may share a directory: a task is keyed by its
machine overrides and settings), picks out for each record the one error it
sets (`ERRORS`; a record that sets none is the level-0 baseline, one that sets
several or an unknown one is listed as unplaced) and writes

* error_cost.md: one table, a row per (error, level, pulses averaged per
  reading, recipe) with n, the median and the 10/90 % percentiles of the
  final gamma eps_y [1e-8 m rad] over the machines, and how many kept the
  beam; then, per error, pulses and recipe, the level at which the median
  reaches the seed's DW number (10e-8 m rad), interpolated log-log between
  the two levels that bracket it, or "not reached up to <largest level>";
* error_cost.json: the same rows (+inf for a lost value written as Infinity);
* error_cost_<error>.png: one figure per error, the median against the
  level (log axis) per recipe with the 10-90 % band, pulses > 1 dashed, the
  level-0 medians as dotted horizontal lines, the seed's 10e-8 and 20e-8
  marked, the operational profile's value as a vertical line.

    python -m clic_vacc.studies.error_cost ROOT [ROOT2 ...] --out DIR
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys

import numpy as np

from .seed_facts import keeps_beam
from .study import latest_per_task, load_results, study_dirs
from .tables import _e8, percentile

# error name -> (machine-file keys it sets to the same level, axis label, the operational
# profile's level: clic_vacc/machines/profiles/operational.yaml, docs/operation.md)
ERRORS = {
    "incoming_jitter": (("incoming_jitter_position", "incoming_jitter_angle"),
                        "incoming jitter, position = angle [beam sizes]", 0.1),
    "bunch_population_jitter": (("bunch_population_jitter",), "bunch-population jitter [relative rms]", 1e-2),
    "energy_jitter": (("energy_jitter",), "energy jitter [relative rms]", 1e-3),
    "bpm_scale_error_rms": (("bpm_scale_error_rms",), "BPM gain error [relative rms]", 5e-2),
    "bpm_offset_drift": (("bpm_offset_drift",), "BPM offset drift [m / s^0.5]", 1.67e-9),
    "corrector_calibration_error_rms": (("corrector_calibration_error_rms",),
                                        "corrector calibration error [relative rms]", 1e-2),
    "quadrupole_gradient_error_rms": (("quadrupole_gradient_error_rms",),
                                      "quadrupole gradient error [relative rms]", 1e-4),
}
SEED_DW = 10e-8  # [m rad] the seed's DW after correction, "about" (tables.SEED)
SEED_DFWF = 20e-8  # [m rad] the seed's Ref. [3] DF+WF, "about"
RECIPE_ORDER = ("DW", "DW-paper", "MW", "MW-paper", "DF+WF", "DF+WF-paper")


def classify(machine_overrides: dict) -> tuple[str, float] | None:
    """(error, level) a record's machine overrides set; ('baseline', 0.0) for none; None if unplaced.

    Unplaced: several errors, keys of one error at different levels, or a key outside `ERRORS`.
    """
    mov = {k: float(v) for k, v in (machine_overrides or {}).items()}
    if not any(mov.values()):
        return ("baseline", 0.0) if all(k in _ALL_KEYS for k in mov) else None
    found = []
    for name, (keys, _, _) in ERRORS.items():
        levels = {mov.get(k, 0.0) for k in keys}
        if levels != {0.0}:
            found.append((name, levels))
    if len(found) != 1 or len(found[0][1]) != 1 or any(k not in _ALL_KEYS for k in mov):
        return None
    return found[0][0], found[0][1].pop()


_ALL_KEYS = {k for keys, _, _ in ERRORS.values() for k in keys}


def collect(roots: list[str]) -> tuple[list[dict], list[str]]:
    """(rows, notes): one row per (error, level, pulses, machine, recipe, BPM resolution).

    The baseline rows (no error set) are repeated under every error at level 0.
    notes: records that could not be placed, and failed tasks.
    """
    records, notes = [], []
    for dirpath, files in study_dirs(roots, notes):
        if "results.jsonl" in files:
            records += latest_per_task(load_results(os.path.join(dirpath, "results.jsonl")))
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        if r.get("status") != "done":
            notes.append(f"failed task: {r.get('machine')} {r.get('recipe')} seed {r.get('seed')} "
                         f"{r.get('machine_overrides')}: {str(r.get('error', ''))[:120]}")
            continue
        place = classify(r.get("machine_overrides") or {})
        profile = _profile_of(r.get("machine_overrides") or {})
        if profile is not None:
            place = ("profile " + profile, 0.0)
        elif place is None:
            notes.append(f"unplaced: {r.get('recipe')} seed {r.get('seed')} {r.get('machine_overrides')}")
            continue
        pulses = int((r.get("overrides") or {}).get("pulses", 1))
        key = (place[0], place[1], pulses, r["machine"], r["recipe"], r["bpm_resolution"])
        groups.setdefault(key, {})[r["seed"]] = r  # one record per machine (the latest)
    rows, profiles = [], []
    for (error, level, pulses, machine, recipe, res), by_seed in groups.items():
        rs = list(by_seed.values())
        ey = np.array([np.inf if r.get("emittance_y") is None else float(r["emittance_y"]) for r in rs])
        row = dict(error=error, level=level, pulses=pulses, machine=machine, recipe=recipe, bpm_resolution=res,
                   n=len(rs), median=float(np.median(ey)), p10=percentile(ey, 10), p90=percentile(ey, 90),
                   kept=sum(keeps_beam(r.get("transmission")) for r in rs), seeds=sorted(by_seed))
        if error == "baseline":
            rows += [dict(row, error=name) for name in ERRORS]
        elif error.startswith("profile "):
            profiles.append(row)
        else:
            rows.append(row)
    rows.sort(key=lambda r: (list(ERRORS).index(r["error"]), r["pulses"], _recipe_rank(r["recipe"]), r["level"]))
    profiles.sort(key=lambda r: (r["error"], r["pulses"], _recipe_rank(r["recipe"])))
    return rows + profiles, notes


PROFILES = ("operational", "operational:noisy")  # the named profiles a record's overrides may equal


@functools.lru_cache(maxsize=None)
def _profile_overrides(name: str) -> tuple:
    """A named profile's overrides as sorted (key, value) pairs, read once per process."""
    from ..engine.profiles import load_profile

    base, _, variant = name.partition(":")
    return tuple(sorted((k, float(v)) for k, v in load_profile(base, variant or None).items()))


def _profile_of(machine_overrides: dict) -> str | None:
    """The named profile (`PROFILES`) a record's machine overrides are exactly, or None."""
    if not machine_overrides:
        return None
    mine = tuple(sorted((k, float(v)) for k, v in machine_overrides.items()))
    for name in PROFILES:
        if _profile_overrides(name) == mine:
            return name
    return None


def _recipe_rank(recipe: str) -> int:
    return RECIPE_ORDER.index(recipe) if recipe in RECIPE_ORDER else len(RECIPE_ORDER)


def crossing(levels: list[float], medians: list[float], target: float = SEED_DW) -> tuple[str, float | None]:
    """Where a median curve first reaches `target` [m rad], going up in level.

    ('below', None): already at or above it at the smallest level; ('at', L): between two
    levels, L interpolated log-log (lost counts as above); ('never', None): below it at
    every level. Level 0 takes part only as the start (no log interpolation from it).
    """
    pts = sorted(zip(levels, medians))
    if not pts:
        return "never", None
    if pts[0][1] >= target:
        return "below", pts[0][0]
    for (l0, m0), (l1, m1) in zip(pts, pts[1:]):
        if m1 >= target:
            if l0 <= 0.0 or not math.isfinite(m1):
                return "at", l1  # no log interpolation from level 0 or into a lost point: the bracketing level
            t = (math.log(target) - math.log(m0)) / (math.log(m1) - math.log(m0))
            return "at", float(math.exp(math.log(l0) + t * (math.log(l1) - math.log(l0))))
    return "never", None


def table(rows: list[dict]) -> str:
    """The markdown table and the seed-DW crossings."""
    lines = ["| error | level | pulses | recipe | n | median | p10 | p90 | median / no error | beam kept |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    base = {r["recipe"]: r["median"] for r in rows if r["level"] == 0.0 and r["error"] in ERRORS}
    first = next(iter(ERRORS))
    for r in rows:
        if r["level"] == 0.0 and r["error"] != first and r["error"] in ERRORS:
            continue  # the baseline is listed once, as "none"
        ratio = r["median"] / base[r["recipe"]] if r["recipe"] in base else float("nan")
        name = r["error"] if r["error"] not in ERRORS else ("none" if r["level"] == 0.0 else r["error"])
        lines.append(f"| {name} | {'-' if name.startswith('profile') else format(r['level'], 'g')} | {r['pulses']} | "
                     f"{r['recipe']} | {r['n']} | {_e8(r['median'])} | {_e8(r['p10'])} | {_e8(r['p90'])} | "
                     f"{ratio:.3g} | {r['kept']}/{r['n']} |")
    lines += ["", "Level at which the median reaches the seed's DW 10e-8 m rad (log-log between the "
              "bracketing levels):", "", "| error | pulses | recipe | reaches 10e-8 at |", "|---|---|---|---|"]
    for (error, pulses, recipe), pts in _curves(rows).items():
        how, at = crossing([p[0] for p in pts], [p[1] for p in pts])
        top = max(p[0] for p in pts)
        if how == "below":
            text = "already at level 0" if at == 0 else f"already at {at:g}"
        elif how == "at":
            text = f"{at:.3g}"
        else:
            text = f"not reached up to {top:g}"
        lines.append(f"| {error} | {pulses} | {recipe} | {text} |")
    return "\n".join(lines)


def _curves(rows: list[dict]) -> dict[tuple, list[tuple[float, float]]]:
    """(error, pulses, recipe) -> [(level, median)], the level-0 baseline included in every pulses curve."""
    out: dict[tuple, list] = {}
    base = {(r["error"], r["recipe"]): r["median"] for r in rows if r["level"] == 0.0 and r["error"] in ERRORS}
    for r in rows:
        if r["level"] != 0.0 and r["error"] in ERRORS:
            out.setdefault((r["error"], r["pulses"], r["recipe"]), []).append((r["level"], r["median"]))
    for (error, pulses, recipe), pts in out.items():
        if (error, recipe) in base:
            pts.append((0.0, base[(error, recipe)]))
        pts.sort()
    return dict(sorted(out.items(), key=lambda kv: (list(ERRORS).index(kv[0][0]), kv[0][1], _recipe_rank(kv[0][2]))))


def figure(rows: list[dict], error: str, path: str) -> bool:
    """One error's figure; False (nothing written) when it has no level above 0."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mine = [r for r in rows if r["error"] == error]
    if not any(r["level"] > 0 for r in mine):
        return False
    _, label, profile_level = ERRORS[error]
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    recipes = sorted({r["recipe"] for r in mine}, key=_recipe_rank)
    colours = {rec: f"C{i}" for i, rec in enumerate(recipes)}
    for rec in recipes:
        for pulses in sorted({r["pulses"] for r in mine if r["recipe"] == rec and r["level"] > 0}):
            pts = sorted((r for r in mine if r["recipe"] == rec and r["pulses"] == pulses and r["level"] > 0),
                         key=lambda r: r["level"])
            lv = [r["level"] for r in pts]
            med = [min(r["median"], 1e-2) for r in pts]  # a lost median is drawn at the top
            style = "-o" if pulses == 1 else "--s"
            ax.plot(lv, med, style, color=colours[rec], label=f"{rec}" + (f", {pulses} pulses" if pulses > 1 else ""))
            if pulses == 1:
                ax.fill_between(lv, [min(r["p10"], 1e-2) for r in pts], [min(r["p90"], 1e-2) for r in pts],
                                color=colours[rec], alpha=0.12)
        base = [r for r in mine if r["recipe"] == rec and r["level"] == 0.0]
        if base:
            ax.axhline(base[0]["median"], color=colours[rec], ls=":", lw=1)
    ax.axhline(SEED_DW, color="k", lw=1.2, label="seed DW about 10e-8")
    ax.axhline(SEED_DFWF, color="0.5", lw=1.2, label="seed DF+WF about 20e-8")
    ax.axvline(profile_level, color="0.3", ls="-.", lw=1, label="operational profile")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(label)
    ax.set_ylabel("final gamma eps_y [m rad] (median, 10-90 %)")
    n = sorted({r["n"] for r in mine})
    ax.set_title(f"machine A, {'/'.join(map(str, n))} machines a point; dotted: no error", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("roots", nargs="+", help="directories holding error-cost studies")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    rows, notes = collect(args.roots)
    if not rows:
        print("error_cost: no results found", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "error_cost.md"), "w", encoding="utf-8") as fh:
        fh.write(table(rows) + "\n")
        if notes:
            fh.write("\nNotes:\n\n" + "\n".join(f"- {n}" for n in notes) + "\n")
    with open(os.path.join(args.out, "error_cost.json"), "w", encoding="utf-8") as fh:
        json.dump(rows, fh, indent=1)
    figs = [e for e in ERRORS if figure(rows, e, os.path.join(args.out, f"error_cost_{e}.png"))]
    print(f"error_cost: {len(rows)} rows, figures: {', '.join(figs) or 'none'}; notes: {len(notes)}")
    for n in notes:
        print(f"  {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
