"""The wake-strength axis of the reproduction (issue 13, item 3): final gamma eps_y against the iris radius.

Reads the study summaries of an iris scan, one study per machine, iris and
recipe (as `python -m clic_vacc study --set '{"iris_radius": r}' --out
ROOT/iris_<mm>/<recipe>` writes them: summary.json, a list of rows with the
median and the 10/90 % percentiles of the final gamma eps_y [m rad] over n
machines, `lost` of them without a beam at the end, a lost value being
+inf), and makes one table (wake_scan.md), one figure (wake_scan.png) and
the rows as JSON (wake_scan.json, lost values written as Infinity as in
summary.json). The figure marks the seed's numbers, the default iris and
the bands of irises each seed fact admits (`FACT_BANDS`).

A cell of the scan (machine, iris, recipe) that has no summary.json is
listed as missing: "running or interrupted" when its results.jsonl holds
results already (a study writes its summary at the end), else "not run".

    python -m clic_vacc.studies.wake_scan ROOT [ROOT2 ...] --out DIR
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys

# The seed's final gamma eps_y [m rad] after correction ("about"; docs/reproduction.md and the
# strings of tables.SEED): DW about 10e-8 (machine A, and machine C with its DW-MW schedule),
# DF+WF (the seed's Ref. [3]) about 20e-8.
SEED_NUMBERS = (("seed DW about 10e-8", 10e-8), ("seed DF+WF about 20e-8 (Ref. [3])", 20e-8))

# The irises [mm] each seed fact admits, on the 0.1 mm grid of seed_facts.RULE_IRIS_GRID: computed
# by bench/wake_strength_facts.py, table and reading in docs/model.md, "A structure from the facts
# alone". Each band is (first, last) admitted grid iris; drawn half a grid step wider on each side.
FACT_BANDS = (  # (short name, what holds, admitted bands)
    ("Fig. 1", "metric <= 0.2 on A, B, C", ((2.6, 2.8),)),
    ("factor 18 (b)", "bunch-averaged, in [14.4, 22.5]", ((2.3, 2.5),)),
    ("factor 18 (a)", "equal s/lambda (not in the rule)", ((1.8, 1.9),)),
    ("spread A/C", "A/C energy spread in [1.5, 3]", ((1.8, 1.9), (2.3, 2.8))),
)
FACT_GRID_STEP = 0.1  # [mm]

# The scan issue 13 asks for and the study scripts run (machines A and C; C also with the schedule).
SCAN_IRISES = (1.8, 2.0, 2.2, 2.4, 2.6, 2.8)  # [mm]
_RECIPES = ("DW", "DW-paper", "MW", "MW-paper", "DF+WF", "DF+WF-paper")
SCAN_RECIPES = {"A": _RECIPES, "C": _RECIPES[:2] + ("DW-schedule", "DW-schedule-paper") + _RECIPES[2:]}
MIN_MACHINES = 10  # at least this many machines a point (issue 13)

_IRIS_DIR = re.compile(r"^iris_(\d+(?:\.\d*)?)$")


def _iris_mm(radius_m: float) -> float:
    """An iris radius [m] as the scan's key [mm], rounded to 1 um (the grid is 0.1 mm)."""
    return round(float(radius_m) * 1e3, 3)


def _iris_from_path(path: str) -> float | None:
    """The iris [mm] of the nearest ancestor directory named iris_<mm>, or None."""
    for part in reversed(os.path.normpath(os.path.abspath(path)).split(os.sep)):
        m = _IRIS_DIR.match(part)
        if m:
            return round(float(m.group(1)), 3)
    return None


def _default_iris(machine: str) -> float | None:
    """The machine file's iris [mm] (a study without an iris override ran that), or None."""
    from ..engine.config import load_machine_config

    try:
        return _iris_mm(load_machine_config(machine).iris_radius)
    except Exception:  # noqa: BLE001 - an unknown machine: the iris comes from elsewhere or the row is unplaced
        return None


def _read_results(path: str) -> list[dict]:
    """The records of a results.jsonl ([] when absent; a line cut by an interruption is skipped)."""
    out = []
    if not os.path.exists(path):
        return out
    with open(path, "r", encoding="utf-8") as fh:
        for line in fh:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


def _override_iris(records: list[dict]) -> set[float]:
    """The iris radii [mm] the records' machine (or settings) overrides set."""
    out = set()
    for r in records:
        for key in ("machine_overrides", "overrides"):
            ov = r.get(key) or {}
            if "iris_radius" in ov:
                out.add(_iris_mm(ov["iris_radius"]))
    return out


def collect(roots: list[str]) -> tuple[list[dict], list[dict], list[str]]:
    """(rows, partial, notes) of every study directory under the roots.

    rows: one per summary.json row, with machine, iris [mm], recipe, n,
    median, p10, p90 [m rad] (+inf: lost), lost, kept (machines that kept
    the beam, from results.jsonl; None without it), path and iris_source (the
    results' machine overrides, the summary's overrides, the directory
    name or the machine file, in that order of trust). partial: study
    directories with results.jsonl but no summary.json (machine, iris,
    recipe, results: how many distinct machines so far). notes: what
    looked wrong (an iris the sources disagree on, an unreadable summary).
    """
    from .study import study_dirs

    rows, partial, notes = [], [], []
    for dirpath, files in study_dirs(roots, notes):
        if "summary.json" in files:
            try:
                with open(os.path.join(dirpath, "summary.json"), "r", encoding="utf-8") as fh:
                    summary = json.load(fh)
            except (OSError, json.JSONDecodeError) as exc:
                notes.append(f"{dirpath}/summary.json: unreadable ({exc})")
                continue
            records = _read_results(os.path.join(dirpath, "results.jsonl"))
            for s in summary:
                rows.append(_row(s, records, dirpath, notes))
        elif "results.jsonl" in files:
            records = _read_results(os.path.join(dirpath, "results.jsonl"))
            done = [r for r in records if r.get("status") == "done"]
            first = (done or records or [{}])[0]
            machine = first.get("machine", "?")
            recipe = first.get("recipe", os.path.basename(dirpath))
            irises = _override_iris(records)
            iris = (min(irises) if irises else None) or _iris_from_path(dirpath) or _default_iris(machine)
            partial.append(dict(machine=machine, iris=iris, recipe=recipe, path=dirpath,
                                results=len({r.get("seed") for r in done})))
    return rows, partial, notes


def _row(s: dict, records: list[dict], dirpath: str, notes: list[str]) -> dict:
    machine, recipe = s["machine"], s["recipe"]
    mine = [r for r in records if r.get("machine") == machine and r.get("recipe") == recipe]
    candidates = [("results' overrides", _override_iris(mine)), ("summary's overrides", _override_iris([s])),
                  ("directory name", {_iris_from_path(dirpath)} - {None})]
    iris, source = None, None
    for name, found in candidates:
        if len(found) > 1:
            notes.append(f"{dirpath}: {machine} {recipe}: the {name} give several irises {sorted(found)} mm")
        if found and iris is None:
            iris, source = min(found), name
    if iris is None:
        iris, source = _default_iris(machine), "machine file"
    for name, found in candidates:
        if found and iris not in found:
            notes.append(f"{dirpath}: {machine} {recipe}: iris {iris} mm from the {source}, "
                         f"{sorted(found)} mm from the {name}")
    kept = _kept(mine)
    if mine and kept[1] != int(s["n"]):
        notes.append(f"{dirpath}: {machine} {recipe}: results.jsonl holds {kept[1]} machines, the summary {s['n']}")
    return dict(machine=machine, iris=iris, recipe=recipe, n=int(s["n"]), median=float(s["median"]),
                p10=float(s["p10"]), p90=float(s["p90"]), lost=int(s.get("lost", 0)),
                kept=kept[0] if mine else None, path=dirpath, iris_source=source)


def _kept(records: list[dict]) -> tuple[int, int]:
    """(machines that kept the beam, machines) among the completed records, the last one per task.

    'Kept' is seed_facts.keeps_beam (>= 99 % of the charge at the last BPM):
    a machine that lost part of its beam still has a finite emittance (of
    what is left), which the summary's 'lost' does not count.
    """
    from .seed_facts import keeps_beam

    last = {}
    for r in records:
        if r.get("status") == "done":
            last[(r.get("seed"), r.get("bpm_resolution"), json.dumps(r.get("overrides") or {}, sort_keys=True))] = r
    return sum(keeps_beam(r.get("transmission")) for r in last.values()), len(last)


def _e8(v: float) -> str:
    """A gamma eps_y [m rad] in 1e-8 m rad, 'lost' for +inf."""
    return "lost" if not math.isfinite(v) else f"{v / 1e-8:.3g}"


def columns(rows: list[dict], expected: dict[str, tuple]) -> list[tuple[str, str]]:
    """(machine, recipe) columns: the expected ones in their order, then any others found, sorted."""
    cols = [(m, r) for m, recipes in expected.items() for r in recipes]
    cols += sorted({(r["machine"], r["recipe"]) for r in rows} - set(cols))
    return cols


def missing_cells(rows: list[dict], partial: list[dict], irises, expected: dict[str, tuple]) -> list[dict]:
    """The expected (machine, iris, recipe) cells without a summary, each with why (running or not run)."""
    have = {(r["machine"], r["iris"], r["recipe"]) for r in rows}
    running = {(p["machine"], p["iris"], p["recipe"]): p for p in partial}
    out = []
    for m, recipes in expected.items():
        for iris in irises:
            for recipe in recipes:
                key = (m, round(float(iris), 3), recipe)
                if key in have:
                    continue
                p = running.get(key)
                why = (f"running or interrupted ({p['results']} machine(s) in results.jsonl, no summary.json)"
                       if p else "not run")
                out.append(dict(machine=m, iris=key[1], recipe=recipe, why=why))
    return out


def _mm(iris: float) -> str:
    return f"{iris:.1f}" if round(iris, 1) == iris else f"{iris:g}"


def _cell(r: dict | None, running: dict | None = None) -> str:
    if r is None:
        return f"(running: {running['results']})" if running else "-"
    text = f"{_e8(r['median'])} ({_e8(r['p10'])}-{_e8(r['p90'])})"
    if r["lost"]:
        text += f", lost {r['lost']}/{r['n']}"
    elif r["n"] < MIN_MACHINES:
        text += f", n {r['n']}"
    if r.get("kept") is not None and r["kept"] < r["n"]:
        text += f", kept {r['kept']}/{r['n']}"
    return text


def scan_irises(rows: list[dict], expected) -> list[float]:
    """The table's irises [mm]: the expected ones and every one found, ascending."""
    return sorted({round(float(i), 3) for i in expected} | {r["iris"] for r in rows if r["iris"] is not None})


def table(rows: list[dict], partial: list[dict], notes: list[str], irises, expected: dict[str, tuple]) -> str:
    """wake_scan.md: one markdown line per iris, a column per machine and recipe; then what is missing."""
    cols = columns(rows, expected)
    cell = {(r["machine"], r["iris"], r["recipe"]): r for r in rows}
    running = {(p["machine"], p["iris"], p["recipe"]): p for p in partial}
    all_irises = scan_irises(rows, irises)
    lines = ["Final gamma eps_y [1e-8 m rad] against the structure's iris radius: median (p10-p90) over the "
             "machines of each point; 'lost k/n': k of the n machines lost the beam (a lost machine counts "
             "as +inf, so a median or percentile that reaches one is 'lost'); 'kept k/n': only k kept "
             "at least 99 % of the charge (seed_facts.keeps_beam; the others' emittance is of what is left); "
             "'-': no summary; '(running: k)': no summary yet, k machines in its results.jsonl.",
             "",
             "| iris [mm] | " + " | ".join(f"{m} {r}" for m, r in cols) + " |",
             "|---" * (len(cols) + 1) + "|"]
    for iris in all_irises:
        lines.append(f"| {_mm(iris)} | "
                     + " | ".join(_cell(cell.get((m, iris, r)), running.get((m, iris, r))) for m, r in cols) + " |")
    missing = missing_cells(rows, partial, all_irises, expected)
    lines += ["", f"Missing cells ({len(missing)}):" if missing else "Missing cells: none.", ""]
    grouped: dict[tuple, list[str]] = {}  # one line per machine, iris and reason
    for c in missing:
        grouped.setdefault((c["machine"], c["iris"], c["why"]), []).append(c["recipe"])
    lines += [f"- {m}, iris {_mm(iris)} mm: {', '.join(recipes)}: {why}" for (m, iris, why), recipes in grouped.items()]
    short = [r for r in rows if r["n"] < MIN_MACHINES]
    if short:
        lines += ["", f"Points with fewer than {MIN_MACHINES} machines:", ""]
        lines += [f"- {r['machine']}, iris {_mm(r['iris'])} mm, {r['recipe']}: n = {r['n']}" for r in short]
    unplaced = [r for r in rows if r["iris"] is None]
    if unplaced or notes:
        lines += ["", "Notes:", ""]
        lines += [f"- {r['path']}: {r['machine']} {r['recipe']}: no iris found, not in the table" for r in unplaced]
        lines += [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


# one colour per method family, full line: measured responses, dashed: the seed's recipe (-paper)
_COLOURS = {"DW": "tab:blue", "DW-schedule": "tab:purple", "MW": "tab:green", "DF+WF": "tab:red"}
_BAND_COLOURS = ("tab:orange", "tab:cyan", "tab:olive", "tab:pink")


def _style(recipe: str) -> dict:
    family = recipe.removesuffix("-paper")
    return dict(color=_COLOURS.get(family, "tab:gray"), ls="--" if recipe.endswith("-paper") else "-",
                marker="s" if recipe.endswith("-paper") else "o")


def figure(rows: list[dict], missing: list[dict], machines: list[str], path: str) -> str:
    """Draw wake_scan.png: one panel per machine (median, p10-p90 bars, log y), the fact bands below it."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.transforms import blended_transform_factory

    rows = [r for r in rows if r["iris"] is not None]
    finite = [v for r in rows for v in (r["median"], r["p10"], r["p90"]) if math.isfinite(v) and v > 0]
    finite += [v for _, v in SEED_NUMBERS]
    y_lo, y_hi = min(finite) / 2.0, max(finite) * 3.0
    x_all = [r["iris"] for r in rows] + [lo for *_, bands in FACT_BANDS for lo, _ in bands]
    x_all += [hi for *_, bands in FACT_BANDS for _, hi in bands]
    x_lo, x_hi = min(x_all) - 0.1, max(x_all) + 0.1

    fig, axes = plt.subplots(2, len(machines), figsize=(6.0 * len(machines), 7.5), squeeze=False,
                             gridspec_kw=dict(height_ratios=(4, 1.2)), sharex=True)
    handles: dict[str, object] = {}
    for k, machine in enumerate(machines):
        ax, bx = axes[0, k], axes[1, k]
        mine = [r for r in rows if r["machine"] == machine]
        recipes = sorted({r["recipe"] for r in mine}, key=lambda n: (n.removesuffix("-paper"), n))
        top = blended_transform_factory(ax.transData, ax.transAxes)
        for j, recipe in enumerate(recipes):
            pts = sorted((r for r in mine if r["recipe"] == recipe), key=lambda r: r["iris"])
            dx = 0.012 * (j - (len(recipes) - 1) / 2)  # side by side, so the bars do not hide each other
            st = _style(recipe)
            x = [r["iris"] + dx for r in pts]
            med = [r["median"] if math.isfinite(r["median"]) else float("nan") for r in pts]
            (line,) = ax.plot(x, med, color=st["color"], ls=st["ls"], marker=st["marker"], ms=5, lw=1.3)
            handles.setdefault(recipe, line)
            for xi, r in zip(x, pts):
                lo = r["p10"] if math.isfinite(r["p10"]) else y_hi
                hi = r["p90"] if math.isfinite(r["p90"]) else y_hi
                ax.vlines(xi, lo, hi, color=st["color"], lw=1.0, alpha=0.8)
                if not math.isfinite(r["p90"]):  # the bar goes on beyond the frame: a lost machine
                    ax.plot([xi], [0.985], marker="^", color=st["color"], ms=6, transform=top, clip_on=False)
                if not math.isfinite(r["median"]):
                    ax.plot([xi], [0.985], marker=st["marker"], mfc="none", color=st["color"], ms=8,
                            transform=top, clip_on=False)
        for (label, value), ls in zip(SEED_NUMBERS, (":", "-.")):
            handles[label] = ax.axhline(value, color="k", ls=ls, lw=1.2)
        default = _default_iris(machine)  # the machine file's iris (2.6 mm for A, B, C)
        if default is not None:
            for a in (ax, bx):
                a.axvline(default, color="0.4", ls="--", lw=1.0)
            ax.text(default, 0.02, f" default {default:g} mm", transform=top, fontsize=8, color="0.3")
        ax.set_yscale("log")
        ax.set_ylim(y_lo, y_hi)
        ax.set_xlim(x_lo, x_hi)
        ax.set_ylabel("final gamma eps_y [m rad]")
        n_missing = sum(c["machine"] == machine for c in missing)
        ax.set_title(f"machine {machine}: median and p10-p90 over the machines"
                     + (f" ({n_missing} cells missing)" if n_missing else ""), fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
        if not mine:
            ax.text(0.5, 0.5, "no results yet", transform=ax.transAxes, ha="center")
        for i, ((short, label, bands), colour) in enumerate(zip(FACT_BANDS, _BAND_COLOURS)):
            y = len(FACT_BANDS) - 1 - i
            for lo, hi in bands:
                half = FACT_GRID_STEP / 2
                patch = bx.fill_between([lo - half, hi + half], y - 0.35, y + 0.35, color=colour, alpha=0.6, lw=0)
            handles.setdefault(f"{short}: {label}", patch)
        bx.set_yticks(range(len(FACT_BANDS)))
        bx.set_yticklabels([short for short, *_ in reversed(FACT_BANDS)], fontsize=8)
        bx.set_ylim(-0.6, len(FACT_BANDS) - 0.4)
        bx.set_xlabel("iris radius a [mm] (the rest of the cell fixed)")
        bx.set_title("irises each seed fact admits (docs/model.md)", fontsize=8)
        bx.grid(True, axis="x", alpha=0.3)
    order = [n for n in handles if n in {r["recipe"] for r in rows}]
    order = sorted(order, key=lambda n: (n.removesuffix("-paper"), n)) + [n for n in handles if n not in order]
    fig.tight_layout()
    fig.legend([handles[n] for n in order], order, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8,
               frameon=False, title="open marker / triangle at the top:\nmedian / p90 lost", title_fontsize=8)
    fig.savefig(path, dpi=110, bbox_inches="tight")  # "tight": the canvas grows to hold the legend
    plt.close(fig)
    return path


def _json_row(r: dict) -> dict:
    return {k: r[k] for k in ("machine", "iris", "recipe", "n", "median", "p10", "p90", "lost", "kept", "iris_source",
                                 "path")}


def main(argv: list[str] | None = None) -> int:
    """The command line: read the roots, write wake_scan.md, .png and .json into --out; prints the paths."""
    ap = argparse.ArgumentParser(prog="python -m clic_vacc.studies.wake_scan", description=__doc__.split("\n")[0])
    ap.add_argument("roots", nargs="+", help="directories holding the scan's study directories (searched recursively)")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--machines", nargs="+", default=list(SCAN_RECIPES), help="machines of the scan (default: A C)")
    ap.add_argument("--recipes", nargs="+", default=None,
                    help="recipes expected on every machine (default: issue 13's, C also with DW-schedule)")
    ap.add_argument("--irises", nargs="+", type=float, default=list(SCAN_IRISES),
                    help="irises [mm] expected (default: 1.8-2.8 in 0.2 mm steps)")
    args = ap.parse_args(argv)
    if any(not (0.0 < i < 10.0) for i in args.irises):
        ap.error("--irises are radii in mm, between 0 and 10")
    expected = {m: tuple(args.recipes) if args.recipes else SCAN_RECIPES.get(m, _RECIPES) for m in args.machines}
    rows, partial, notes = collect(args.roots)
    os.makedirs(args.out, exist_ok=True)
    md = table(rows, partial, notes, args.irises, expected)
    missing = missing_cells(rows, partial, scan_irises(rows, args.irises), expected)
    machines = list(dict.fromkeys(list(args.machines) + sorted({r["machine"] for r in rows})))
    files = [os.path.join(args.out, n) for n in ("wake_scan.md", "wake_scan.png", "wake_scan.json")]
    with open(files[0], "w", encoding="utf-8") as fh:
        fh.write(md)
    figure(rows, missing, machines, files[1])
    with open(files[2], "w", encoding="utf-8") as fh:
        json.dump(dict(rows=[_json_row(r) for r in rows], missing=missing, partial=partial, notes=notes), fh, indent=1)
    print(f"wake_scan: {len(rows)} points, {len(missing)} missing cells; files: {', '.join(files)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
