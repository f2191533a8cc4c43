"""An experiment's cells → aligned learning curves and per-group statistics (the numbers behind the figures).

    agg = aggregate(Path("runs/<experiment>"))
    agg.curves      one row per (task, method, axes, metric, env_step): mean, sem, n_seeds
    agg.per_seed    the interpolated value of every seed at every grid step it reached
    agg.summary     one row per (task, method, axes): final return/success, steps to first success and to
                    success >= 0.8, AUC, IQM [95 % CI] (rliable), seeds used / cells ok / cells found
    agg.gaps        per task, each method's share of the AUC-of-success gap between sparse and pbrs-truth
    agg.excluded    every cell left out of the statistics, with the reason (not ok, no summary, no evaluations)
    agg.missing     cells the spec asks for that have no folder

A cell is a folder under the experiment holding ``cell.json`` (what it is: task, method, seed, axes, budget)
next to the launcher's ``summary.json`` and ``metrics.csv``. Only cells whose summary says ``ok`` count;
every other one is listed in ``excluded`` with its status, never mixed into a mean.

Alignment (``ALIGNMENT`` says the same in words for the report). The evaluator evaluates the first policy at
or past each multiple of ``eval.every_steps``, at that policy's env step, so two seeds' evaluations sit at
slightly different steps. Per task the grid is the multiples of the eval interval (the smallest
``eval.every_steps`` of the task's cells, or ``grid_step``) from one interval up to the largest budget. An
evaluation within ``snap`` × interval of a grid step is placed on it; then each seed's curve is linearly
interpolated between its own evaluations onto the grid — never before its first or past its last evaluation:
a seed that has not reached a grid step contributes nothing there, and ``n_seeds`` counts who did.
Mean and standard error of the mean (sample std, ddof=1, / √n; NaN for n = 1) over seeds, as the paper.
"""

from __future__ import annotations

import json
import math
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from common.run_dir import RunDir

RETURN = "eval/return_discounted"          # the paper's y-axis: discounted return on the sparse reward
SUCCESS = "eval/success_rate"
CURVE_METRICS = (RETURN, SUCCESS)
EPISODE_METRICS = {RETURN: "eval/episode_return_discounted", SUCCESS: "eval/episode_success"}
SUCCESS_THRESHOLD = 0.8
DEFAULT_SNAP = 0.1
DEFAULT_REPS = 5_000        # rliable's own default is 50,000: ~0.1 ms per resample and metric here
KEY = ["task", "method", "axes"]

ALIGNMENT = (
    "Curves are aligned per task on a grid of the multiples of the evaluation interval (eval.every_steps; "
    "{grid}) from one interval up to the largest budget. Runs evaluate at exactly these multiples (and at their "
    "budget); an evaluation of an older run within {snap:g} × the interval of a grid step is placed on that step; each "
    "seed's curve is then linearly interpolated between its own evaluations — never extrapolated before its "
    "first or past its last evaluation, so a seed that has not reached a grid step contributes nothing there "
    "(n_seeds in curves.csv counts the seeds at each step). Lines are the mean over seeds, bands ± one standard "
    "error of the mean (sample standard deviation, ddof = 1, / √n; none for a single seed), as in the paper. "
    "Final return and final success rate are each seed's last evaluation (every counted cell finished ok), from its per-episode rows where the metrics hold them, else the evaluation's mean. "
    "Steps to first success: the env step of a seed's first evaluation with success rate > 0; to success "
    "≥ {thr:g}: its first with success rate ≥ {thr:g} (means over the seeds that got there; 'never' counts "
    "the others). AUC: the trapezoid area under a seed's interpolated curve over the grid steps every seed of "
    "the group reached, divided by that x-range (so it is the curve's mean value). IQM: interquartile mean "
    "over seeds (rliable.metrics.aggregate_iqm) with a {ci:g} % percentile stratified-bootstrap confidence "
    "interval (rliable.library.get_interval_estimates, {reps} resamples); for the IQM of the first success, "
    "a seed that never succeeded counts at its last evaluation's step (a lower bound). Share of the gap "
    "closed: (IQM AUC of success of a method − sparse's) ÷ (pbrs-truth's − sparse's), its CI from {reps} "
    "resamples of each group's seeds."
)


@dataclass(eq=False)            # identity: two cells are never the same cell (and arrays don't compare)
class CellResult:
    path: Path                         # the cell folder
    rel: str                           # relative to the experiment folder
    task: str
    method: str
    seed: int
    axes: dict[str, Any]
    budget: int | None
    status: str                        # summary.json's status, or "missing" / "no cell.json"
    reason: str = ""
    experiment: str = ""
    eval_every: int | None = None
    evals: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)   # metric → (steps, values)
    episodes: dict[str, dict[float, np.ndarray]] = field(default_factory=dict)      # metric → step → episodes

    @property
    def axes_text(self) -> str:
        return axes_text(self.axes)

    @property
    def key(self) -> tuple[str, str, str]:
        return self.task, self.method, self.axes_text


@dataclass
class Aggregate:
    experiment: str
    cells: list[CellResult]                  # every cell found, ok or not
    curves: pd.DataFrame
    per_seed: pd.DataFrame
    summary: pd.DataFrame
    gaps: pd.DataFrame                 # gap_closed: each group's share of the sparse → pbrs-truth AUC gap
    excluded: list[CellResult]
    missing: list[str]                 # spec cells with no folder
    grids: dict[str, np.ndarray]       # task → grid
    alignment: str                     # ALIGNMENT filled in
    also: list[str] = field(default_factory=list)   # other experiments' folders whose cells were added

    @property
    def used(self) -> list[CellResult]:
        return [c for c in self.cells if c not in self.excluded]


def value_text(v: Any) -> str:
    """An axis value as text: YAML flow style, one line (0.5 → '0.5', True → 'true')."""
    if isinstance(v, str):
        return v
    return yaml.safe_dump(v, default_flow_style=True).strip().removesuffix("...").strip()


def axes_text(axes: dict[str, Any]) -> str:
    """``key=value,key=value`` in the cell's order; '' without axes."""
    return ",".join(f"{k}={value_text(v)}" for k, v in axes.items())


def group_label(method: str, axes: str) -> str:
    return f"{method} {axes.replace(',', ', ')}" if axes else method


# ---------------------------------------------------------------------------------------------------- loading

def _read_json(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _read_yaml(path: Path) -> dict | None:
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError):
        return None
    return data if isinstance(data, dict) else None


def read_evals(metrics_csv: Path) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], dict[str, dict[float, np.ndarray]]]:
    """The evaluator's rows of a metrics.csv: per curve metric (steps, values) sorted by step, and the
    per-episode rows (metric → env step → that evaluation's episode values) where the file has them.

    A step evaluated twice (an evaluator restarted from a checkpoint) keeps its last row. A metric with no
    mean rows but per-episode rows gets its means from the episodes."""
    wanted = {*CURVE_METRICS, *EPISODE_METRICS.values()}
    m = pd.read_csv(metrics_csv, usecols=["env_step", "source", "metric", "value"])
    m = m[(m["source"] == "evaluator") & m["metric"].isin(wanted)]
    m = m.assign(env_step=pd.to_numeric(m["env_step"], errors="coerce"), value=pd.to_numeric(m["value"], errors="coerce"))
    m = m.dropna(subset=["env_step"])
    episodes: dict[str, dict[float, np.ndarray]] = {}
    for metric, ep_metric in EPISODE_METRICS.items():
        rows = m[m["metric"] == ep_metric]
        if len(rows):
            episodes[metric] = {float(s): g["value"].to_numpy(float) for s, g in rows.groupby("env_step")}
    evals: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for metric in CURVE_METRICS:
        rows = m[m["metric"] == metric].drop_duplicates("env_step", keep="last").sort_values("env_step", kind="stable")
        if len(rows):
            evals[metric] = rows["env_step"].to_numpy(float), rows["value"].to_numpy(float)
        elif metric in episodes:
            steps = np.array(sorted(episodes[metric]), float)
            evals[metric] = steps, np.array([np.mean(episodes[metric][s]) for s in steps])
    return evals, episodes


def _cell_from_path(exp_dir: Path, folder: Path) -> tuple[str, str, int, dict[str, Any]]:
    """task, method, seed, axes from ``<task>/<method>[/<axes>]/seed-<n>`` (for a folder without cell.json)."""
    parts = folder.relative_to(exp_dir).parts
    seed = int(parts[-1].removeprefix("seed-")) if parts[-1].startswith("seed-") else -1
    axes: dict[str, Any] = {}
    if len(parts) >= 4:
        for item in parts[2].split(","):
            k, _, v = item.partition("=")
            axes[k] = yaml.safe_load(v) if v else v
    return (parts[0] if parts else "?"), (parts[1] if len(parts) > 1 else "?"), seed, axes


def load_cell(exp_dir: Path, folder: Path) -> CellResult:
    """One cell folder: what it is (cell.json), whether it counts (summary.json) and its evaluations."""
    rel = str(folder.relative_to(exp_dir))
    files = RunDir(folder)
    info = _read_json(files.cell)
    summary = _read_json(files.summary)
    if info is None:
        task, method, seed, axes = _cell_from_path(exp_dir, folder)
        return CellResult(folder, rel, task, method, seed, axes, None, "no cell.json", "the cell was never started")
    cfg = _read_yaml(files.config) or _read_yaml(files.cell_config) or {}
    budget = info.get("budget", (summary or {}).get("budget", (cfg.get("run") or {}).get("steps")))
    every = (cfg.get("eval") or {}).get("every_steps")
    cell = CellResult(folder, rel, str(info.get("task")), str(info.get("method")), int(info.get("seed", -1)),
                dict(info.get("axes") or {}), int(budget) if budget is not None else None, "missing",
                experiment=str(info.get("experiment") or ""), eval_every=int(every) if every else None)
    if summary is None:
        cell.reason = "no summary.json (not run yet, still running, or killed)"
        return cell
    cell.status = str(summary.get("status", "unknown"))
    cell.reason = str(summary.get("reason", "") or "")
    if cell.status != "ok":
        return cell
    if not files.metrics.exists():
        cell.status, cell.reason = "no metrics", "summary ok but no metrics.csv"
        return cell
    cell.evals, cell.episodes = read_evals(files.metrics)
    if RETURN not in cell.evals:
        cell.status, cell.reason = "no evaluations", f"summary ok but metrics.csv has no {RETURN} rows"
    return cell


def find_cells(exp_dir: Path) -> list[CellResult]:
    """Every cell under the experiment: each folder with a cell.json, and each ``seed-<n>`` folder (one
    without cell.json is listed, as never started). Sorted by path."""
    exp_dir = Path(exp_dir)
    folders = {p.parent for p in exp_dir.rglob(RunDir(".").cell.name)}
    folders |= {p for p in exp_dir.rglob("seed-*") if p.is_dir()}
    folders = {f for f in folders if "analysis" not in f.relative_to(exp_dir).parts}
    return [load_cell(exp_dir, f) for f in sorted(folders)]


def spec_of(exp_dir: Path) -> dict:
    """The spec's fields (tasks, methods, seeds, axes, budget, name) from spec.yaml or experiment.yaml; {} if none."""
    for name in ("spec.yaml", "experiment.yaml"):
        raw = _read_yaml(Path(exp_dir) / name)
        if raw and "tasks" in raw and "methods" in raw:
            return raw
    return {}


def expected_cells(spec: dict) -> list[tuple[str, str, str, int]]:
    """(task, method, axes text, seed) of every cell the spec asks for (seeds: a count 0..n-1 or a list)."""
    if not spec:
        return []
    as_list = lambda v: v if isinstance(v, list) else [v]   # noqa: E731
    seeds = spec.get("seeds", [])
    seeds = list(range(seeds)) if isinstance(seeds, int) else as_list(seeds)
    axes = {k: as_list(v) for k, v in (spec.get("axes") or {}).items()}
    combos = [dict(zip(axes, vals)) for vals in _product(list(axes.values()))]
    return [(str(t), str(m), axes_text(a), int(s))
            for t in as_list(spec["tasks"]) for m in as_list(spec["methods"]) for a in combos for s in seeds]


def _product(lists: list[list]) -> list[tuple]:
    out: list[tuple] = [()]
    for values in lists:
        out = [(*o, v) for o in out for v in values]
    return out


# ---------------------------------------------------------------------------------------------- statistics

def make_grid(interval: int, upper: int) -> np.ndarray:
    """interval, 2·interval, …, the last multiple ≤ upper."""
    return np.arange(1, int(upper) // int(interval) + 1, dtype=float) * interval


def interpolate(steps: np.ndarray, values: np.ndarray, grid: np.ndarray, snap_steps: float = 0.0) -> np.ndarray:
    """One seed's curve on ``grid``: evaluations within ``snap_steps`` of a grid step are placed on it (the one
    closest wins if two are), then linear interpolation between evaluations; NaN before the first and past
    the last one (no extrapolation)."""
    x = np.asarray(steps, float)
    y = np.asarray(values, float)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    out = np.full(len(grid), np.nan)
    if not len(x) or not len(grid):
        return out
    if snap_steps > 0:
        idx = np.clip(np.searchsorted(grid, x), 1, len(grid) - 1) if len(grid) > 1 else np.zeros(len(x), int)
        if len(grid) > 1:
            idx = np.where(np.abs(grid[idx - 1] - x) <= np.abs(grid[idx] - x), idx - 1, idx)
        dist = np.abs(grid[idx] - x)
        x = np.where(dist <= snap_steps, grid[idx], x)
        # a grid step two evaluations snapped onto keeps the closer one
        order = np.lexsort((dist, x))
        x, y = x[order], y[order]
        first = np.r_[True, np.diff(x) > 0]
        x, y = x[first], y[first]
    order = np.argsort(x, kind="stable")
    x, y = x[order], y[order]
    inside = (grid >= x[0]) & (grid <= x[-1])
    out[inside] = np.interp(grid[inside], x, y)
    return out


def mean_sem(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column-wise over the finite values of ``matrix`` (seeds × steps): mean, SEM (ddof = 1; NaN for one
    value), and how many values. A column with none has mean NaN and n 0."""
    a = np.atleast_2d(np.asarray(matrix, float))
    finite = np.isfinite(a)
    n = finite.sum(axis=0)
    filled = np.where(finite, a, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, filled.sum(axis=0) / np.maximum(n, 1), np.nan)
        dev = np.where(finite, a - mean, 0.0)
        var = (dev ** 2).sum(axis=0) / (n - 1)
        sem = np.where(n > 1, np.sqrt(var) / np.sqrt(np.maximum(n, 1)), np.nan)
    return mean, sem, n


def first_step(steps: np.ndarray, values: np.ndarray, threshold: float, strict: bool = False) -> float:
    """The env step of the first evaluation with value > threshold (strict) or ≥ threshold; NaN if none."""
    v = np.asarray(values, float)
    hit = v > threshold if strict else v >= threshold
    return float(np.asarray(steps, float)[np.argmax(hit)]) if hit.any() else math.nan


def auc(grid: np.ndarray, values: np.ndarray) -> float:
    """Trapezoid area under ``values`` over ``grid`` divided by the x-range: the curve's mean value (the
    value itself for a single step; NaN if any value is missing or there are none)."""
    x, y = np.asarray(grid, float), np.asarray(values, float)
    if not len(x) or not np.isfinite(y).all():
        return math.nan
    if len(x) == 1:
        return float(y[0])
    return float(np.sum((y[1:] + y[:-1]) * np.diff(x)) / 2 / (x[-1] - x[0]))


def iqm_ci(scores: np.ndarray, reps: int = DEFAULT_REPS, seed: int = 0,
           ci: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IQM of each column of ``scores`` (runs × columns) and its percentile bootstrap CI, by rliable:
    ``get_interval_estimates`` with ``metrics.aggregate_iqm`` per column. Its stratified bootstrap resamples
    runs within each column, so each column's interval is that of its own runs. NaN runs are dropped per
    column first, which needs equal counts: columns with unequal counts are estimated one at a time."""
    from rliable import library as rly  # imports arch/statsmodels: ~1 s, so only when asked
    from rliable import metrics

    a = np.asarray(scores, float)
    a = a.reshape(len(a), -1)
    cols = [a[np.isfinite(a[:, j]), j] for j in range(a.shape[1])]
    point, lo, hi = (np.full(a.shape[1], np.nan) for _ in range(3))
    sizes = {len(c) for c in cols if len(c)}
    batches = ([[j for j, c in enumerate(cols) if len(c)]] if len(sizes) == 1
               else [[j] for j, c in enumerate(cols) if len(c)])
    for js in batches:
        if not js:
            continue
        m = np.stack([cols[j] for j in js], axis=1)
        func = lambda x: np.array([metrics.aggregate_iqm(x[:, k]) for k in range(x.shape[1])])   # noqa: E731
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)     # arch: random_state= is deprecated
            p, c = rly.get_interval_estimates({"s": m}, func, reps=reps, confidence_interval_size=ci,
                                              random_state=np.random.RandomState(seed))
        point[js], lo[js], hi[js] = p["s"], c["s"][0], c["s"][1]
    return point, lo, hi


def _final(cell: CellResult, metric: str) -> tuple[float, float]:
    """(env step, value) of the cell's last evaluation of ``metric``: the mean of its episode rows if any."""
    steps, values = cell.evals[metric]
    step = float(steps[-1])
    eps = cell.episodes.get(metric, {}).get(step)
    return step, float(np.mean(eps)) if eps is not None and len(eps) else float(values[-1])


# ----------------------------------------------------------------------------------------------- aggregate

def aggregate(experiment_dir: Path, grid_step: int | None = None, snap: float = DEFAULT_SNAP,
              reps: int = DEFAULT_REPS, seed: int = 0, ci: float = 0.95, also: list[Path] = ()) -> Aggregate:
    """Load every cell under ``experiment_dir`` and aggregate the ok ones (see the module docstring).

    grid_step: the grid's spacing in env steps (default per task: the smallest eval.every_steps of its
    cells; if no config says, the smallest gap between a cell's evaluations). snap: the fraction of the
    spacing within which an evaluation is placed on a grid step (0: pure interpolation). reps, seed, ci:
    the bootstrap's resamples, random seed and interval size. also: other experiments' folders whose cells
    join these (a third arm run elsewhere with the same settings: each cell's cell.json still names its own
    experiment); their specs' cells are not counted as missing here."""
    exp_dir = Path(experiment_dir)
    cells = find_cells(exp_dir) + [c for other in also for c in find_cells(Path(other))]
    used = [c for c in cells if c.status == "ok"]
    excluded = [c for c in cells if c.status != "ok"]
    spec = spec_of(exp_dir)
    found = {(c.task, c.method, c.axes_text, c.seed) for c in cells}
    missing = ["/".join(p for p in (t, m, a, f"seed-{s}") if p)
               for t, m, a, s in expected_cells(spec) if (t, m, a, s) not in found]
    experiment = next((c.experiment for c in cells if c.experiment), None) or str(spec.get("name") or
                                                                                exp_dir.resolve().name)
    expected = Counter((t, m, a) for t, m, a, _ in expected_cells(spec))

    grids: dict[str, np.ndarray] = {}
    grid_steps: dict[str, int] = {}
    curve_rows, seed_rows, summary_rows = [], [], []
    for task in sorted({c.task for c in used}):
        tcells = [c for c in used if c.task == task]
        step = grid_step or min((c.eval_every for c in tcells if c.eval_every), default=None) or _gap(tcells)
        upper = max((c.budget or 0) for c in tcells) or max(float(c.evals[RETURN][0][-1]) for c in tcells)
        grids[task], grid_steps[task] = make_grid(step, upper), int(step)
    group_keys = sorted({c.key for c in cells} | set(expected), key=lambda k: (k[0], method_rank(k[1]), k[1], k[2]))
    for key in group_keys:
        task, method, axes = key
        members = sorted((c for c in used if c.key == key), key=lambda c: c.seed)
        found_here = [c for c in cells if c.key == key]
        if not members:      # nothing ok: a row that says so, with no statistics
            summary_rows.append({"task": task, "method": method, "axes": axes, "label": group_label(method, axes),
                                 "n_seeds": 0, "n_cells": len(found_here), "n_expected": expected.get(key, math.nan),
                                 "seeds": "", "_scores": None})
            continue
        grid = grids[task]
        snap_steps = snap * grid_steps[task]
        curves = {}
        for metric in CURVE_METRICS:
            mat = np.array([interpolate(*c.evals[metric], grid, snap_steps) if metric in c.evals
                            else np.full(len(grid), np.nan) for c in members])
            curves[metric] = mat
            mean, sem, n = mean_sem(mat)
            for j in np.flatnonzero(n > 0):
                curve_rows.append((task, method, axes, float(grid[j]), metric, mean[j], sem[j], int(n[j])))
            for c, row in zip(members, mat):
                for j in np.flatnonzero(np.isfinite(row)):
                    seed_rows.append((task, method, axes, c.seed, c.rel, float(grid[j]), metric, row[j]))
        summary_rows.append(_summary_row(key, members, grid, curves, len(found_here), expected.get(key, math.nan)))
    summary = pd.DataFrame(summary_rows)
    gaps = gap_closed(summary, reps, seed, ci)
    if len(summary):
        _add_iqm(summary, reps, seed, ci)
    grid_of = {t: f"every {grid_steps[t]:,} env steps to {int(g[-1]) if len(g) else 0:,}" for t, g in grids.items()}
    grid_text = (("every task: " + next(iter(grid_of.values()))) if len(set(grid_of.values())) == 1 else
                 "; ".join(f"{t}: {text}" for t, text in grid_of.items())) if grid_of else "no ok cell"
    return Aggregate(
        experiment=experiment, cells=cells, also=[str(Path(o)) for o in also],
        curves=pd.DataFrame(curve_rows, columns=[*KEY, "env_step", "metric", "mean", "sem", "n_seeds"]),
        per_seed=pd.DataFrame(seed_rows, columns=[*KEY, "seed", "cell", "env_step", "metric", "value"]),
        summary=summary, gaps=gaps, excluded=excluded, missing=missing, grids=grids,
        alignment=ALIGNMENT.format(grid=grid_text, snap=snap, thr=SUCCESS_THRESHOLD, ci=ci * 100, reps=f"{reps:,}"))


METHOD_ORDER = ("sparse", "dense", "rl-vlm-f", "vlm-pbrs", "pbrs-truth")


def method_rank(method: str) -> int:
    return METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER)


def _gap(cells: list[CellResult]) -> int:
    gaps = [np.min(np.diff(c.evals[RETURN][0])) for c in cells if len(c.evals[RETURN][0]) > 1]
    return int(min(gaps)) if gaps else int(max(c.evals[RETURN][0][0] for c in cells))


def _summary_row(key: tuple[str, str, str], members: list[CellResult], grid: np.ndarray, curves: dict[str, np.ndarray],
                 n_cells: int, n_expected: float) -> dict:
    task, method, axes = key
    row: dict[str, Any] = {"task": task, "method": method, "axes": axes, "label": group_label(method, axes),
                           "n_seeds": len(members), "n_cells": n_cells, "n_expected": n_expected,
                           "seeds": " ".join(str(c.seed) for c in members)}
    finals = {m: [_final(c, m) for c in members if m in c.evals] for m in CURVE_METRICS}
    steps = [s for s, _ in finals[RETURN]]
    row["final_step_min"], row["final_step_max"] = min(steps), max(steps)
    per_seed: dict[str, list[float]] = {}
    for name, metric in (("final_return", RETURN), ("final_success", SUCCESS)):
        per_seed[name] = [v for _, v in finals[metric]]
    succ = [c.evals[SUCCESS] for c in members if SUCCESS in c.evals]
    per_seed["first_success"] = [first_step(s, v, 0.0, strict=True) for s, v in succ]
    per_seed["success80"] = [first_step(s, v, SUCCESS_THRESHOLD) for s, v in succ]
    everyone = np.all(np.isfinite(curves[RETURN]), axis=0)
    span = grid[everyone]
    row["auc_from"], row["auc_to"] = (float(span[0]), float(span[-1])) if len(span) else (math.nan, math.nan)
    per_seed["auc_return"] = [auc(span, r[everyone]) for r in curves[RETURN]]
    per_seed["auc_success"] = [auc(span, r[everyone]) for r in curves[SUCCESS]]
    for name, values in per_seed.items():
        mean, sem, n = mean_sem(np.array(values, float).reshape(-1, 1))
        row[f"{name}_mean"], row[f"{name}_sem"] = float(mean[0]), float(sem[0])
        if name in ("first_success", "success80"):
            row[f"{name}_never"] = len(values) - int(n[0])
    # for the IQM, a seed that never succeeded counts at its last evaluation's step (a lower bound: censored)
    per_seed["first_success_censored"] = [f if np.isfinite(f) else float(s[-1])
                                          for f, (s, _) in zip(per_seed["first_success"], succ)]
    row["_scores"] = {k: per_seed[k] for k in IQM_OF}
    return row


IQM_OF = ("final_return", "final_success", "auc_return", "auc_success", "first_success_censored")
REFERENCES = ("sparse", "pbrs-truth")      # the AUC gap another method's share of is measured between


def gap_closed(summary: pd.DataFrame, reps: int = DEFAULT_REPS, seed: int = 0, ci: float = 0.95) -> pd.DataFrame:
    """Per task, the share of the gap in AUC of success between sparse SAC and the truth potential
    (pbrs-truth) that each other group closes: (IQM_m − IQM_sparse) / (IQM_truth − IQM_sparse), IQM over each
    group's seeds; 1 is as good as the truth potential, 0 no better than sparse, < 0 worse. Its CI: a
    percentile bootstrap that resamples each of the three groups' seeds on its own (stratified), ``reps``
    times. The references are the task's groups without axes. One row per other group whose task has both
    references; none where the gap is not positive (the truth potential did no better than sparse).
    Needs the summary's ``_scores`` (before ``_add_iqm`` pops them)."""
    from rliable import metrics

    cols = ["task", "method", "axes", "label", "n_seeds", "auc_sparse", "auc_truth", "auc_method", "gap_closed",
            "gap_closed_lo", "gap_closed_hi", "seeds_sparse", "seeds_truth"]
    rows = []
    if "_scores" not in summary:
        return pd.DataFrame(columns=cols)
    scores = {k: sc for k, sc in zip(zip(summary["task"], summary["method"], summary["axes"]), summary["_scores"])
              if sc is not None}
    rng = np.random.default_rng(seed)
    for (task, method, axes), sc in scores.items():
        ref = [scores.get((task, m, "")) for m in REFERENCES]
        if method in REFERENCES or None in ref:
            continue
        groups = [np.asarray(x["auc_success"], float) for x in (*ref, sc)]
        groups = [g[np.isfinite(g)] for g in groups]
        if not all(len(g) for g in groups):
            continue
        lo_ref, hi_ref, own = (float(metrics.aggregate_iqm(g)) for g in groups)
        if not hi_ref > lo_ref:
            continue
        boot = []
        for _ in range(reps):
            a, b, m = (float(metrics.aggregate_iqm(rng.choice(g, len(g)))) for g in groups)
            if b > a:
                boot.append((m - a) / (b - a))
        q = (1 - ci) / 2
        lo, hi = (np.quantile(boot, [q, 1 - q]) if boot else (math.nan, math.nan))
        rows.append([task, method, axes, group_label(method, axes), len(groups[2]), lo_ref, hi_ref, own,
                     (own - lo_ref) / (hi_ref - lo_ref), float(lo), float(hi), len(groups[0]), len(groups[1])])
    return pd.DataFrame(rows, columns=cols)


def _add_iqm(summary: pd.DataFrame, reps: int, seed: int, ci: float) -> None:
    for name in IQM_OF:
        for col in ("", "_lo", "_hi"):
            summary[f"iqm_{name}{col}"] = math.nan
    for i, scores in summary.pop("_scores").items():
        if scores is None:
            continue
        mat = np.array([scores[k] + [math.nan] * (max(map(len, scores.values())) - len(scores[k]))
                        for k in IQM_OF], float).T
        point, lo, hi = iqm_ci(mat, reps=reps, seed=seed, ci=ci)
        for j, name in enumerate(IQM_OF):
            summary.loc[i, [f"iqm_{name}", f"iqm_{name}_lo", f"iqm_{name}_hi"]] = point[j], lo[j], hi[j]
