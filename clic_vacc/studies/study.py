"""Offline studies: methods x machines x seeds x BPM resolutions.

Each task builds one random machine, runs one correction recipe through the
same `MachineInterface` the ROS corrector uses, and records the truth
(final emittance, emittance along s, emittance after every window). Tasks
run on all local cores through a Dask distributed LocalCluster, or on an
existing cluster given its scheduler address. Results append to
`results.jsonl` as they finish, so an interrupted study resumes where it
stopped; the summary (CSV + JSON + Markdown) and plots are made from that file.

Resumption reuses a stored result only if its key matches: the key covers
the task's fields, the recipe's content (RECIPES), the machine's resolved
parameters (machine file plus overrides) and the package version, so
editing a recipe or a machine file reruns the affected tasks. The BPM noise
of a task is seeded from `Task.task_id` (the task's fields alone), so a
rerun task sees the same noise as before. A task that cannot build its
machine (e.g. a bad machine override), or that crashes, is recorded with
status "failed" and its error; the study goes on, the summary leaves it
out and names it, and a resumed study tries it again.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from .. import __version__
from ..engine.config import OPERATION_PARAMETERS, load_machine_config, resolve_machine_file
from ..correction.loop import run_correction
from ..correction.settings import CorrectionSettings
from ..control.in_process import InProcessMachine
from ..engine.machine import Machine

# Machine B is machine A with other random misalignments: its seeds are offset.
# A variant (e.g. "B-bane") draws the seeds of its family ("B").
SEED_OFFSET = {"A": 0, "B": 100_000, "C": 200_000}


def machine_seed(machine: str, seed: int) -> int:
    return SEED_OFFSET.get(machine.split("-")[0], 0) + int(seed)


# Named correction recipes. Values not given use CorrectionSettings defaults.
RECIPES: dict[str, dict | None] = {
    "pre-aligned": None,  # no beam-based correction: the survey-aligned machine
    "one-to-one": dict(method="one-to-one"),
    # the seed's Ref. [3]: both chains detuned together and in opposite directions, nominal
    # charge, each difference term weighted by its inverse noise variance (BPM offset/resolution)
    "DF+WF": dict(method="DF+WF", difference_weights="bpm"),
    "DFS": dict(method="DFS"),
    "WFS": dict(method="WFS"),
    "MW": dict(method="MW"),
    "MW+DF": dict(method="MW+DF"),
    "DW": dict(method="DW"),
    # seed, machines B and C: DW in the first half, MW from about 1500 m,
    # trajectory term stressed near the end (chosen: x10 beyond 2800 m)
    "DW-schedule": dict(method="DW", schedule=[dict(until_s=1500.0, method="DW"),
                                               dict(until_s=2800.0, method="MW"),
                                               dict(until_s=math.inf, method="MW", weight_abs=10.0)]),
}
# the seed's recipe (eqs. 1-3, CorrectionSettings.response 'paper'): responses from models of the
# design lattice, the full-charge conditions from the design machine with its wakes, the
# reduced-charge test beams from the wake-free optics
RECIPES.update({f"{name}-paper": dict(RECIPES[name], response="paper") for name in ("DW", "MW", "DW-schedule", "DF+WF")})
# every condition from the wake-free optics (not the seed's recipe: its R(N, p0) has no wakes;
# called '-model' before)
RECIPES.update({f"{name}-wakefree": dict(RECIPES[name], response="wakefree") for name in ("DW", "DW-schedule", "DF+WF")})


@dataclass
class Task:
    machine: str
    recipe: str
    seed: int
    bpm_resolution: float
    overrides: dict = field(default_factory=dict)  # CorrectionSettings overrides
    machine_overrides: dict = field(default_factory=dict)  # MachineConfig overrides

    @property
    def task_id(self) -> str:
        """Hash of the task's own fields; seeds the task's BPM noise stream."""
        return _hash(dataclasses.asdict(self))

    @property
    def key(self) -> str:
        """Resume key: task fields, recipe content, resolved machine parameters, package version."""
        return _hash(dict(task=dataclasses.asdict(self), recipe=recipe_content(self.recipe),
                          machine=machine_parameters(self.machine, self.machine_overrides),
                          version=__version__))


def _hash(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def recipe_content(name: str):
    """The recipe's settings as stored in RECIPES (None: no correction); KeyError if unknown."""
    return RECIPES[name]


def machine_parameters(machine: str, overrides: dict):
    """The machine's parameters as loaded with the overrides, or the load error
    (which the task will record). Cached per machine file version (path, mtime, size)."""
    try:
        path = resolve_machine_file(machine)
        st = os.stat(path)
        stamp = (os.path.abspath(path), st.st_mtime_ns, st.st_size)
    except (OSError, ValueError) as exc:
        return f"unloadable: {type(exc).__name__}: {exc}"
    return _machine_parameters(machine, stamp, json.dumps(overrides, sort_keys=True, default=str))


@functools.lru_cache(maxsize=64)
def _machine_parameters(machine: str, stamp: tuple, overrides_json: str):
    try:
        params = load_machine_config(machine, **json.loads(overrides_json)).as_dict()
        # a zero operation parameter is the static machine: keys stay those of before it existed
        return {k: v for k, v in params.items() if not (k in OPERATION_PARAMETERS and v == 0.0)}
    except Exception as exc:  # noqa: BLE001 - a bad machine is a failed task, not a crash
        return f"unloadable: {type(exc).__name__}: {exc}"


def settings_for(task: Task) -> CorrectionSettings | None:
    recipe = RECIPES[task.recipe]
    if recipe is None:
        return None
    d = dict(recipe)
    d.update(task.overrides)
    return CorrectionSettings.from_dict(d)


def _record(task: Task) -> dict:
    """What every result carries: the task, its keys, the recipe content, the version."""
    return dict(dataclasses.asdict(task), key=task.key, task_id=task.task_id,
                recipe_content=recipe_content(task.recipe), version=__version__)


def failed_result(task: Task, error: str, wall_s: float = 0.0) -> dict:
    """The record of a task that produced no result (machine not built, or a crash)."""
    return dict(_record(task), status="failed", error=error, machine_seed=machine_seed(task.machine, task.seed),
                emittance_x=None, emittance_y=None, wall_s=wall_s)


def is_failed(result: dict) -> bool:
    return result.get("status") == "failed"


def run_task(task: Task | dict) -> dict:
    """Run one task; returns a JSON-serialisable result. Never raises for physics
    failures (a diverging correction is a result with `error`), nor for a machine
    that cannot be built (status "failed")."""
    if isinstance(task, dict):
        task = Task(**task)
    t0 = time.perf_counter()
    seed = machine_seed(task.machine, task.seed)
    # the noise stream depends on the task too, so methods do not share noise
    noise_seed = int(task.task_id[:8], 16)
    try:
        cfg = load_machine_config(task.machine, **task.machine_overrides)
        machine = Machine(cfg, seed=seed, noise_seed=noise_seed, bpm_resolution=task.bpm_resolution)
    except Exception as exc:  # noqa: BLE001 - recorded, the study goes on
        return failed_result(task, f"machine not built: {type(exc).__name__}: {exc}", time.perf_counter() - t0)
    iface = InProcessMachine(machine)
    ex0, ey0 = machine.initial_emittance()
    history = []
    settings = settings_for(task)
    error = None
    if settings is not None:
        truth_resume = [None]  # the truth track after a window starts where that window's kicks begin

        def progress(ev):
            # noise-free truth; does not touch the BPM noise stream
            _, ey, truth_resume[0] = machine.final_truth_emittance(truth_resume[0])
            history.append(dict(window=ev.window, s=float(machine.lattice.quad_s[ev.first_corrector]),
                                pulses=ev.pulses_used, method=ev.method, emittance_y=_nan_to_none(ey)))
        try:
            run_correction(iface, settings, progress=progress)
        except Exception as exc:  # a diverging run is a result, not a crash of the study
            error = f"{type(exc).__name__}: {exc}"
    out, _ = machine.track_truth()
    s, ex, ey = machine.lattice.bpm_s, out.emittance_x, out.emittance_y
    step = max(1, len(s) // 64)
    out = dict(_record(task), status="done", machine_seed=seed,
               emittance_x_initial=ex0, emittance_y_initial=ey0,
               emittance_x=_nan_to_none(ex[-1]), emittance_y=_nan_to_none(ey[-1]),
               profile_s=s[::step].tolist(), profile_y=[_nan_to_none(v) for v in ey[::step]],
               profile_x=[_nan_to_none(v) for v in ex[::step]],
               transmission=float(out.transmission[-1]),
               pulses=iface.pulses_used(), windows=len(history), history=history,
               wall_s=time.perf_counter() - t0, error=error)
    return out


def _nan_to_none(v):
    v = float(v)
    return None if not math.isfinite(v) else v


def make_tasks(machines, recipes, seeds, resolutions, overrides=None, machine_overrides=None) -> list[Task]:
    for r in recipes:
        if r not in RECIPES:
            raise ValueError(f"unknown recipe {r!r}; known: {sorted(RECIPES)}")
    return [Task(m, r, int(s), float(res), dict(overrides or {}), dict(machine_overrides or {}))
            for m in machines for res in resolutions for s in seeds for r in recipes]


def load_results(path: str) -> list[dict]:
    if not os.path.exists(path):
        return []
    out = []
    with open(path, "r", encoding="utf-8") as fh:
        for line in fh:
            line = line.strip()
            if line:
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    pass  # a line cut by an interruption: that task reruns
    return out


def study_dirs(roots: list[str], notes: list[str]):
    """(dirpath, files) of every directory under the roots, in sorted order; a root that is
    not a directory is noted in `notes` and skipped."""
    for root in roots:
        if not os.path.isdir(root):
            notes.append(f"{root}: no such directory")
            continue
        for dirpath, dirnames, files in os.walk(root):
            dirnames.sort()
            yield dirpath, files


def latest_per_task(results: list[dict]) -> list[dict]:
    """One record per task (machine, recipe, seed, resolution, overrides), the last
    completed one in file order (else the last failure). A study resumed under a new
    key (another version, an edited recipe) appends the same task again; tables and
    plots must count it once."""
    def task_id(r):
        return Task(machine=r["machine"], recipe=r["recipe"], seed=r["seed"], bpm_resolution=r["bpm_resolution"],
                    overrides=r.get("overrides") or {}, machine_overrides=r.get("machine_overrides") or {}).task_id
    return _latest_by(results, task_id)


def study_results(*out_dirs: str) -> list[dict]:
    """The results of one or more study directories (their results.jsonl),
    each task counted once (`latest_per_task`)."""
    return latest_per_task([r for d in out_dirs for r in load_results(os.path.join(d, "results.jsonl"))])


def _latest_by(results: list[dict], key_of) -> list[dict]:
    """One record per key_of(record): the last completed one in file order, else
    the last failure (a retried failure's new record replaces the old one)."""
    latest: dict[str, dict] = {}
    for r in results:
        k = key_of(r)
        if k not in latest or not is_failed(r) or is_failed(latest[k]):
            latest[k] = r
    return list(latest.values())


def pending_tasks(tasks: list[Task], results: list[dict]) -> list[Task]:
    """The tasks without a stored result of the same key (failed ones are tried again)."""
    done = {r["key"] for r in results if not is_failed(r)}
    return [t for t in tasks if t.key not in done]


def run_study(tasks: list[Task], out_dir: str, workers: int | None = None, scheduler: str | None = None,
              progress_bar: bool = True) -> list[dict]:
    """Run the tasks not yet in out_dir/results.jsonl; returns the latest result of every task."""
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "results.jsonl")
    todo = pending_tasks(tasks, load_results(path))
    if todo:
        _execute(todo, path, workers, scheduler, progress_bar)
    keys = {t.key for t in tasks}
    return _latest_by([r for r in load_results(path) if r.get("key") in keys], lambda r: r["key"])


def _execute(todo, path, workers, scheduler, progress_bar, fn=None, failed=None, desc="study"):
    """Run `todo` (tasks with a `key`) through fn(asdict(task)) (default run_task) on Dask workers,
    appending each result to `path` as it finishes; failed(task, error) records a crash."""
    from dask.distributed import Client, LocalCluster, as_completed
    from tqdm import tqdm

    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        n = workers or os.cpu_count() or 1
        # processes, one thread each: the kernel holds the GIL while in numba
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    try:
        futures = client.map(fn or run_task, [dataclasses.asdict(t) for t in todo], pure=False)
        task_of = dict(zip(futures, todo))
        bar = tqdm(total=len(todo), desc=desc, disable=not progress_bar)
        with open(path, "a", encoding="utf-8") as fh:
            if fh.tell() > 0 and not _ends_with_newline(path):
                fh.write("\n")  # an interrupted write left half a line: keep new lines whole
            for fut in as_completed(futures):
                try:
                    res = fut.result()
                except Exception as exc:  # noqa: BLE001 - a crashed task (or lost worker) is recorded
                    res = (failed or failed_result)(task_of[fut], f"task crashed: {type(exc).__name__}: {exc}")
                if res.get("key") != task_of[fut].key:  # the worker keyed it with other files or version
                    print(f"study: warning: task {task_of[fut].key} came back with key {res.get('key')} "
                          f"(version {res.get('version')}): the worker's clic_vacc or machine files differ "
                          "from this process's; it will not count as done here", file=sys.stderr, flush=True)
                fh.write(json.dumps(res) + "\n")
                fh.flush()  # one finished task is never lost
                bar.update(1)
        bar.close()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _ends_with_newline(path: str) -> bool:
    with open(path, "rb") as fh:
        fh.seek(-1, os.SEEK_END)
        return fh.read(1) == b"\n"


def completed(results: list[dict]) -> list[dict]:
    """The results that have numbers (not failed)."""
    return [r for r in results if not is_failed(r)]


def summarize(results: list[dict]) -> list[dict]:
    """Median, 10th and 90th percentile of final gamma eps_y per (machine, recipe, resolution)."""
    from .tables import percentile  # lost machines as inf, as in the reproduction tables

    groups: dict[tuple, list[dict]] = {}
    for r in completed(results):
        groups.setdefault((r["machine"], r["recipe"], r["bpm_resolution"],
                           json.dumps(r.get("overrides", {}), sort_keys=True)), []).append(r)
    rows = []
    for (machine, recipe, res, ov), rs in sorted(groups.items()):
        ey = np.array([np.inf if r["emittance_y"] is None else r["emittance_y"] for r in rs])
        rows.append(dict(machine=machine, recipe=recipe, bpm_resolution=res, overrides=json.loads(ov),
                         n=len(rs), median=float(np.median(ey)), p10=percentile(ey, 10),
                         p90=percentile(ey, 90), lost=int(np.sum(~np.isfinite(ey))),
                         initial=float(rs[0]["emittance_y_initial"]),
                         windows=float(np.median([r["windows"] for r in rs])),
                         pulses=float(np.median([r["pulses"] for r in rs])),
                         wall_s=float(np.median([r["wall_s"] for r in rs]))))
    return rows


def write_summary(results: list[dict], out_dir: str) -> list[str]:
    rows = summarize(results)
    files = [os.path.join(out_dir, n) for n in ("summary.json", "summary.csv", "summary.md")]
    with open(files[0], "w", encoding="utf-8") as fh:
        json.dump(rows, fh, indent=1)
    cols = ["machine", "recipe", "bpm_resolution", "n", "median", "p10", "p90", "lost", "initial",
            "windows", "pulses", "wall_s", "overrides"]
    with open(files[1], "w", encoding="utf-8") as fh:
        fh.write(",".join(cols) + "\n")
        for r in rows:
            fh.write(",".join(json.dumps(r[c]) if c == "overrides" else str(r[c]) for c in cols) + "\n")
    with open(files[2], "w", encoding="utf-8") as fh:
        fh.write("| machine | method | BPM res. [um] | overrides | n | median gamma eps_y [1e-8 m rad] "
                 "| p10 | p90 | lost | windows | pulses |\n|---|---|---|---|---|---|---|---|---|---|---|\n")
        for r in rows:
            ov = ", ".join(f"{k}={v}" for k, v in r["overrides"].items()) or "-"
            fh.write(f"| {r['machine']} | {r['recipe']} | {r['bpm_resolution'] * 1e6:g} | {ov} | {r['n']} "
                     f"| {_e8(r['median'])} | {_e8(r['p10'])} | {_e8(r['p90'])} | {r['lost']} "
                     f"| {r['windows']:.0f} | {r['pulses']:.0f} |\n")
        write_failed(fh, results, "recipe")
    return files


def write_failed(fh, results: list[dict], what: str) -> None:
    """The failed tasks of `results` as a markdown list after a summary table, each named by
    machine, its `what` field (recipe, strategy), seed and key; nothing when none failed."""
    failed = [r for r in results if is_failed(r)]
    if failed:
        fh.write(f"\n{len(failed)} failed task(s), not in the table:\n\n")
        for r in failed:
            fh.write(f"- {r['machine']} {r[what]} seed {r['seed']} (key {r['key']}): {r['error']}\n")


def _e8(v):
    return "lost" if not math.isfinite(v) else f"{v / 1e-8:.3g}"


def plot_study(results: list[dict], out_dir: str) -> list[str]:
    """Plots per (machine, BPM resolution): median emittance along s, final
    emittance per recipe, emittance at the end vs window iteration. Draws with
    pyplot into files; the caller chooses the backend (the CLI: Agg)."""
    import matplotlib.pyplot as plt

    from . import figures
    from ..logs.report import save_figure as _save

    files = []
    by = {}
    for r in completed(results):
        by.setdefault((r["machine"], r["bpm_resolution"]), {}).setdefault(r["recipe"], []).append(r)
    for (machine, res), recipes in sorted(by.items()):
        tag = f"{machine}_res{res * 1e6:g}um"
        fig, ax = plt.subplots(figsize=(8, 5))
        figures.emittance_along_s(recipes, ax=ax, title=f"machine {machine}, BPM resolution {res * 1e6:g} um: "
                                                        "emittance along the linac")
        files.append(_save(fig, out_dir, f"emittance_vs_s_{tag}.png"))

        fig, ax = plt.subplots(figsize=(8, 5))
        figures.final_emittance(recipes, ax=ax, title=f"machine {machine}: final emittance per method (line: median)")
        files.append(_save(fig, out_dir, f"final_emittance_{tag}.png"))

        fig, ax = plt.subplots(figsize=(8, 5))
        figures.emittance_vs_iteration(recipes, ax=ax,
                                       title=f"machine {machine}: emittance at the linac end vs iteration")
        files.append(_save(fig, out_dir, f"emittance_vs_iteration_{tag}.png"))
    return files
