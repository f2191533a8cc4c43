"""An experiment's report: its curves, statistics and figures, from the folder alone.

    python -m experiments.report runs/<experiment> [--out DIR]     # default DIR: runs/<experiment>/analysis/

Writes into DIR
  curves.csv        every aggregated curve point: task, method, axes, env_step, metric, mean, sem, n_seeds
  per_seed.csv      each seed's interpolated value at every grid step it reached
  summary.csv       per (task, method, axes): final return / success, steps to first success and to
                    success >= 0.8, AUC of return and of success, IQM [95 % CI] of each, seeds used, cells found
  gap_closed.csv    per task, each method's share of the AUC-of-success gap between sparse and pbrs-truth
  curves_return.png/.pdf, curves_success.png/.pdf   one panel per task, mean ± SEM per method (and axis value)
  iqm.png/.pdf      IQM and its bootstrap CI of final return, final success and both AUCs, per task
  report.md         the figures, a table per task, the gap closed, how the curves were aligned, the cells left out
and prints a short table. ``report(experiment_dir)`` does the same from Python (the sweep runner calls it
at the end of an experiment) and returns the report.md path.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import matplotlib

from common.run_dir import RunDir

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.colors import to_rgb  # noqa: E402

from experiments.aggregate import (  # noqa: E402
    DEFAULT_REPS,
    DEFAULT_SNAP,
    METHOD_ORDER,
    RETURN,
    SUCCESS,
    SUCCESS_THRESHOLD,
    Aggregate,
    aggregate,
)

# One colour per method in every figure (the paper draws VLM-PBRS in green); other methods take the rest.
METHOD_COLORS = {"sparse": "#1f77b4", "dense": "#ff7f0e", "rl-vlm-f": "#d62728", "vlm-pbrs": "#2ca02c",
                 "pbrs-truth": "#000000"}       # the truth potential's upper bound: black
_SPARE_COLORS = ("#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")
_LINESTYLES = ("-", "--", ":", "-.")
assert tuple(METHOD_COLORS) == METHOD_ORDER

FIGURES = ("curves_return", "curves_success", "iqm")


def method_color(method: str, methods: list[str]) -> str:
    """The method's colour: fixed for the paper's four and pbrs-truth, the spare ones in order of the others' names."""
    if method in METHOD_COLORS:
        return METHOD_COLORS[method]
    others = sorted(m for m in set(methods) if m not in METHOD_COLORS)
    return _SPARE_COLORS[others.index(method) % len(_SPARE_COLORS)] if method in others else _SPARE_COLORS[0]


def line_styles(summary: pd.DataFrame) -> dict[tuple[str, str], tuple[tuple[float, float, float], str]]:
    """(method, axes) → (colour, linestyle): the method's colour, lighter and dashed for each further axis value."""
    methods = list(summary["method"].unique()) if len(summary) else []
    styles = {}
    for method in methods:
        variants = sorted(set(summary.loc[summary["method"] == method, "axes"]), key=_axes_sort_key)
        base = np.array(to_rgb(method_color(method, methods)))
        for i, axes in enumerate(variants):
            light = 0.55 * i / max(len(variants) - 1, 1)
            styles[(method, axes)] = (tuple(base + (1 - base) * light), _LINESTYLES[i % len(_LINESTYLES)])
    return styles


def _axes_sort_key(axes: str) -> tuple:
    """No axes first, then by value (numbers numerically)."""
    out = []
    for item in axes.split(",") if axes else []:
        _, _, v = item.partition("=")
        try:
            out.append((0, float(v), ""))
        except ValueError:
            out.append((1, 0.0, v))
    return tuple(out)


def _task_grid(n: int) -> tuple[int, int]:
    cols = min(n, 3)
    return max(1, math.ceil(n / max(cols, 1))), max(cols, 1)


def _save(fig, out: Path, name: str) -> None:
    fig.savefig(out / f"{name}.png", dpi=130, bbox_inches="tight")
    fig.savefig(out / f"{name}.pdf", bbox_inches="tight")
    plt.close(fig)


def plot_curves(agg: Aggregate, metric: str, out: Path, name: str) -> None:
    tasks = sorted(agg.grids)
    rows, cols = _task_grid(len(tasks))
    fig, axs = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.4 * rows), squeeze=False)
    styles = line_styles(agg.summary)
    curves = agg.curves[agg.curves["metric"] == metric]
    for ax, task in zip(axs.flat, tasks):
        rows_t = agg.summary[(agg.summary["task"] == task) & (agg.summary["n_seeds"] > 0)]
        for _, g in rows_t.iterrows():
            c = curves[(curves["task"] == task) & (curves["method"] == g["method"]) & (curves["axes"] == g["axes"])]
            c = c.sort_values("env_step")
            color, ls = styles[(g["method"], g["axes"])]
            ax.plot(c["env_step"], c["mean"], color=color, ls=ls, lw=1.6, label=f"{g['label']} (n={g['n_seeds']})")
            sem = c["sem"].fillna(0.0)
            ax.fill_between(c["env_step"], c["mean"] - sem, c["mean"] + sem, color=color, alpha=0.2, lw=0)
        ax.set_title(task)
        ax.set_xlabel("env steps")
        ax.set_ylabel("discounted return (sparse)" if metric == RETURN else "success rate")
        if metric == SUCCESS:
            ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    for ax in list(axs.flat)[len(tasks):]:
        ax.set_visible(False)
    fig.suptitle(f"{agg.experiment}: mean ± SEM over seeds", fontsize=10)
    fig.tight_layout()
    _save(fig, out, name)


def plot_iqm(agg: Aggregate, out: Path) -> None:
    tasks = sorted(agg.grids)
    panels = (("final_return", "IQM final return"), ("final_success", "IQM final success rate"),
              ("auc_return", "IQM AUC (return)"), ("auc_success", "IQM AUC (success)"))
    fig, axs = plt.subplots(len(panels), max(len(tasks), 1), squeeze=False,
                            figsize=(4.2 * max(len(tasks), 1), 1.2 + 0.45 * _max_groups(agg) * len(panels)))
    styles = line_styles(agg.summary)
    labels_of = lambda t: [f"{lab} (n={n})" for lab, n in agg.summary.loc[   # noqa: E731
        (agg.summary["task"] == t) & (agg.summary["n_seeds"] > 0), ["label", "n_seeds"]].itertuples(index=False)]
    same = all(labels_of(t) == labels_of(tasks[0]) for t in tasks)
    for j, task in enumerate(tasks):
        rows_t = agg.summary[(agg.summary["task"] == task) & (agg.summary["n_seeds"] > 0)].reset_index(drop=True)
        for i, (col, title) in enumerate(panels):
            ax = axs[i, j]
            for k, g in rows_t.iterrows():
                p, lo, hi = g[f"iqm_{col}"], g[f"iqm_{col}_lo"], g[f"iqm_{col}_hi"]
                color = styles[(g["method"], g["axes"])][0]
                ax.errorbar([p], [k], xerr=[[p - lo], [hi - p]], fmt="o", color=color, capsize=3)
            ax.set_yticks(range(len(rows_t)))
            ax.set_yticklabels(labels_of(task) if j == 0 or not same else [], fontsize=7)
            ax.set_ylim(-0.6, len(rows_t) - 0.4)
            ax.invert_yaxis()
            ax.grid(axis="x", alpha=0.3)
            ax.set_title(f"{task}: {title}", fontsize=9)
    fig.suptitle(f"{agg.experiment}: interquartile mean, 95 % stratified-bootstrap CI (rliable)", fontsize=10)
    fig.tight_layout()
    _save(fig, out, "iqm")


def _max_groups(agg: Aggregate) -> int:
    ok = agg.summary[agg.summary["n_seeds"] > 0] if len(agg.summary) else agg.summary
    return max([int((ok["task"] == t).sum()) for t in agg.grids] or [1])


# ------------------------------------------------------------------------------------------------- text

def _num(v: float, digits: int = 3) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}g}"


def _pm(mean: float, sem: float, digits: int = 3) -> str:
    if mean is None or not np.isfinite(mean):
        return "–"
    if np.isfinite(sem) and sem < 1e-12 * max(1.0, abs(mean)):
        sem = 0.0                     # seeds that agree up to rounding
    return f"{_num(mean, digits)} ± {_num(sem, 2)}" if np.isfinite(sem) else _num(mean, digits)


def _steps(mean: float, sem: float, never: float, n: int) -> str:
    never = int(never) if np.isfinite(never) else 0
    text = "never" if not np.isfinite(mean) else (f"{mean:,.0f}" + (f" ± {sem:,.0f}" if np.isfinite(sem) else ""))
    return f"{text} (never: {never}/{n})" if never and np.isfinite(mean) else text


def _ci(p: float, lo: float, hi: float, digits: int = 3) -> str:
    return "–" if not np.isfinite(p) else f"{_num(p, digits)} [{_num(lo, digits)}, {_num(hi, digits)}]"


def table_rows(agg: Aggregate, task: str) -> list[list[str]]:
    rows = []
    for _, g in agg.summary[agg.summary["task"] == task].iterrows():
        n = int(g["n_seeds"])
        found = f"{n} ok / {int(g['n_cells'])} found" + (
            f" / {int(g['n_expected'])} in spec" if np.isfinite(g.get("n_expected", math.nan)) else "")
        if not n:
            rows.append([g["label"], *["–"] * (len(HEADER) - 2), found])
            continue
        iqm = lambda name, digits=3: _ci(*(g[f"iqm_{name}{c}"] for c in ("", "_lo", "_hi")), digits)  # noqa: E731
        rows.append([g["label"], _pm(g["final_return_mean"], g["final_return_sem"]),
                     _pm(g["final_success_mean"], g["final_success_sem"]),
                     _steps(g["first_success_mean"], g["first_success_sem"], g["first_success_never"], n),
                     _steps(g["success80_mean"], g["success80_sem"], g["success80_never"], n),
                     _pm(g["auc_return_mean"], g["auc_return_sem"]), _pm(g["auc_success_mean"], g["auc_success_sem"]),
                     iqm("final_success"), iqm("auc_success"), iqm("first_success_censored", 6), iqm("final_return"),
                     iqm("auc_return"), found])
    return rows


HEADER = ["method", "final return", "final success", "steps to first success",
          f"steps to success ≥ {SUCCESS_THRESHOLD:g}", "AUC (return)", "AUC (success)",
          "IQM final success [95 % CI]", "IQM AUC (success) [95 % CI]", "IQM first success [95 % CI]",
          "IQM final return [95 % CI]", "IQM AUC (return) [95 % CI]", "seeds"]


def gap_lines(agg: Aggregate) -> list[str]:
    """The report's section on each method's share of the AUC gap between sparse and pbrs-truth."""
    lines = ["## Share of the AUC gap closed", "",
             "AUC of success, IQM over seeds: (method − sparse) ÷ (pbrs-truth − sparse). 1: as good as the truth "
             "potential; 0: no better than sparse SAC. 95 % CI from resampling each group's seeds.", ""]
    if not len(agg.gaps):
        return [*lines, "Not measured: no task has sparse, pbrs-truth (with a larger AUC than sparse's) and "
                        "another method, each with a finished cell.", ""]
    rows = [[g.task, g.label, f"{g.auc_sparse:.3g} (n={g.seeds_sparse})", f"{g.auc_truth:.3g} (n={g.seeds_truth})",
             f"{g.auc_method:.3g} (n={g.n_seeds})", _ci(g.gap_closed, g.gap_closed_lo, g.gap_closed_hi)]
            for g in agg.gaps.itertuples()]
    return [*lines, *_md_table(["task", "method", "sparse", "pbrs-truth", "method's", "share closed [95 % CI]"],
                               rows), ""]


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    esc = lambda s: str(s).replace("|", "\\|")   # noqa: E731
    return ["| " + " | ".join(map(esc, header)) + " |", "|" + "---|" * len(header),
            *("| " + " | ".join(map(esc, r)) + " |" for r in rows)]


def markdown(agg: Aggregate, phi_table: pd.DataFrame | None = None) -> str:
    n_ok = len(agg.used)
    lines = [f"# Experiment {agg.experiment}", "",
             f"{len(agg.cells)} cells found, {n_ok} finished ok and counted, {len(agg.excluded)} left out"
             + (f", {len(agg.missing)} in the spec with no folder" if agg.missing else "") + ".", "",
             *([f"With the cells of {', '.join(agg.also)} (each cell's cell.json names its experiment).", ""]
               if agg.also else []),
             "## How the curves were aligned and what is shown", "", agg.alignment, ""]
    if n_ok:
        lines += ["## Figures", "", "Discounted return on the sparse reward (the paper's y-axis):", "",
                  "![discounted return](curves_return.png)", "", "Success rate:", "",
                  "![success rate](curves_success.png)", "",
                  "IQM with 95 % stratified-bootstrap confidence intervals:", "", "![IQM](iqm.png)", ""]
    lines += ["## Results per task", "",
              "Mean ± SEM over the counted seeds; steps are env steps; 'never' counts the seeds that never got "
              "there (the mean is over the others).", ""]
    for task in sorted(agg.summary["task"].unique()) if len(agg.summary) else []:
        span = agg.summary[(agg.summary["task"] == task) & (agg.summary["n_seeds"] > 0)]
        lines += [f"### {task}", ""]
        if len(span):
            lines += [f"AUC over env steps {span['auc_from'].min():,.0f}–{span['auc_to'].max():,.0f} "
                      "(per group: the grid steps all its seeds reached); final = each seed's last evaluation, "
                      f"at env steps {span['final_step_min'].min():,.0f}–{span['final_step_max'].max():,.0f}.", ""]
        lines += [*_md_table(HEADER, table_rows(agg, task)), ""]
    lines += gap_lines(agg)
    lines += phi_quality_lines(phi_table if phi_table is not None else pd.DataFrame())
    lines += ["## Cells left out of the statistics", ""]
    if agg.excluded:
        lines += _md_table(["cell", "status", "reason"],
                           [[c.rel, c.status, (c.reason or "")[:200]] for c in agg.excluded])
    else:
        lines += ["None: every cell found finished ok."]
    lines += [""]
    if agg.missing:
        lines += ["## Cells in the spec with no folder", "", *(f"- {m}" for m in agg.missing), ""]
    lines += ["## Files", "", "- `curves.csv`: task, method, axes, env_step, metric, mean, sem, n_seeds",
              "- `per_seed.csv`: each seed's interpolated value at each grid step it reached",
              "- `summary.csv`: the statistics above, unrounded",
              "- `gap_closed.csv`: each method's share of the AUC gap between sparse and pbrs-truth, unrounded",
              *(["- `phi_quality.csv`: each cell's Φ quality per potential version; `phi_table.csv`: per seed, "
                 "unrounded"] if phi_table is not None and len(phi_table) else []), ""]
    return "\n".join(lines)


def text_table(agg: Aggregate) -> str:
    head = f"{'task':<16} {'method':<34} {'n':>3} {'final return':>16} {'final succ':>14} {'1st success':>12} {'AUC':>14}"
    out = [head, "-" * len(head)]
    for _, g in agg.summary.iterrows():
        n = int(g["n_seeds"])
        if not n:
            out.append(f"{g['task']:<16} {g['label']:<34} {0:>3}   (no cell finished ok)")
            continue
        fs = "never" if not np.isfinite(g["first_success_mean"]) else f"{g['first_success_mean']:,.0f}"
        out.append(f"{g['task']:<16} {g['label']:<34} {n:>3} {_pm(g['final_return_mean'], g['final_return_sem']):>16} "
                   f"{_pm(g['final_success_mean'], g['final_success_sem']):>14} {fs:>12} "
                   f"{_pm(g['auc_return_mean'], g['auc_return_sem']):>14}")
    if agg.excluded:
        out.append(f"left out: {len(agg.excluded)} cell(s): "
                   + ", ".join(f"{c.rel} ({c.status})" for c in agg.excluded[:10])
                   + (" …" if len(agg.excluded) > 10 else ""))
    return "\n".join(out)


PHI_METRICS = {"potential/progress_spearman": "rho", "potential/truth_spearman": "truth_spearman",
               "potential/heldout_flat_step_share": "flat_step_share",
               "potential/progress_spearman_approach": "rho_approach", "potential/progress_spearman_object": "rho_object"}
PHI_CEILING = "potential/progress_spearman_ceiling"


def phi_quality_rows(agg: Aggregate) -> pd.DataFrame:
    """Every ok cell's Φ quality per potential version, from its metrics.csv (the trainer's rows): task, method,
    axes, seed, env_step, ρ against the held-out expert's progress, its ceiling, ρ against the truth potential
    on the images seen, the held-out flat-step share. Empty for runs without a trainer."""
    rows = []
    for c in agg.used:
        m = pd.read_csv(RunDir(c.path).metrics)
        m = m[m.source == "potential_trainer"]
        ceiling = m[m.metric == PHI_CEILING].value
        wide = (m[m.metric.isin(list(PHI_METRICS))].pivot_table(index="env_step", columns="metric", values="value",
                                                                 aggfunc="last").rename(columns=PHI_METRICS))
        for step, r in wide.iterrows():
            rows.append({"task": c.task, "method": c.method, "axes": c.axes_text, "seed": c.seed, "env_step": step,
                         "ceiling": float(ceiling.iloc[0]) if len(ceiling) else float("nan"),
                         **{k: r.get(k, float("nan")) for k in PHI_METRICS.values()}})
    return pd.DataFrame(rows)


PHI_LAST = 5              # the versions a seed's final Φ quality is the mean of (one version swings)
# the project's target: a mean ≥ 0.8 × the ceiling over at least 3 seeds, and no seed below 0.5 ×
PHI_TARGET_MEAN, PHI_TARGET_MIN, PHI_TARGET_SEEDS = 0.8, 0.5, 3


def _f2(v: float, sign: str = "+") -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:{sign}.2f}"


def phi_quality_table(rows: pd.DataFrame) -> pd.DataFrame:
    """One row per cell (task, method, axes, seed) from ``phi_quality_rows``: its versions; ρ over its last
    ``PHI_LAST`` versions (mean) and that ÷ the rule's ceiling; its best ρ ÷ ceiling and the env step of it,
    and the fall from there to the last versions (a potential that rises has none; one that swings, much);
    at its last version ρ on the approach and on the object's phase, ρ with the truth potential on the images
    seen, and the held-out flat-step share."""
    out = []
    for (task, method, axes, seed), g in rows.groupby(["task", "method", "axes", "seed"], dropna=False, sort=True):
        g = g.sort_values("env_step")
        ceiling = float(g.ceiling.iloc[0])
        per_ceiling = 1.0 / ceiling if ceiling > 0 else float("nan")
        rho_last = float(g.tail(PHI_LAST).rho.mean())
        best = g.loc[g.rho.idxmax()] if g.rho.notna().any() else None
        best_rho = float(best.rho) if best is not None else float("nan")
        end = g.iloc[-1]
        out.append({"task": task, "method": method, "axes": axes if isinstance(axes, str) else "", "seed": int(seed),
                    "versions": len(g), "last_env_step": int(end.env_step), "ceiling": ceiling,
                    "rho_last": rho_last, "rho_last_of_ceiling": rho_last * per_ceiling,
                    "best_of_ceiling": best_rho * per_ceiling,
                    "best_env_step": int(best.env_step) if best is not None else -1,
                    "fall_from_best": (best_rho - rho_last) * per_ceiling,
                    "rho_approach_end": float(end.rho_approach), "rho_object_end": float(end.rho_object),
                    "truth_spearman_end": float(end.truth_spearman), "flat_step_share_end": float(end.flat_step_share)})
    return pd.DataFrame(out)


def phi_quality_lines(table: pd.DataFrame) -> list[str]:
    """The report's section: per task and method, each seed's row and the group's mean and worst seed
    against the target."""
    if not len(table):
        return []
    lines = ["## Φ quality per seed", "",
             f"ρ: Spearman's ρ between r_ψ (so Φ) and the step along the held-out expert's trajectories, as the "
             f"trainer measured it after each round; 'last {PHI_LAST}' is its mean over a seed's last {PHI_LAST} "
             "versions, ÷ ceiling that divided by the ρ of the oracle rule itself (the best a potential trained "
             "on its labels can do). Best: the seed's highest ρ ÷ ceiling and when; fall: best − last. Approach "
             "and object's phase: ρ on the frames before and after the object first moved, at the last version; "
             "truth ρ: against the truth potential on the images the trainer saw. A ratio can pass 1: the rule "
             "ties frames (the same state within its tolerance) that a potential may still order. Target: mean ≥ "
             f"{PHI_TARGET_MEAN} × ceiling over at least {PHI_TARGET_SEEDS} seeds and no seed below {PHI_TARGET_MIN} ×.",
             ""]
    header = ["task", "method", "seed", "versions", f"last {PHI_LAST} ρ", "÷ ceiling", "best ÷ ceiling (env step)",
              "fall", "approach", "object's phase", "truth ρ", "flat steps"]
    rows = []
    for (task, method, axes), g in table.groupby(["task", "method", "axes"], sort=True):
        label = method + (f" ({axes})" if axes else "")
        for _, r in g.iterrows():
            rows.append([task, label, str(r.seed), str(r.versions), _f2(r.rho_last), _f2(r.rho_last_of_ceiling),
                         f"{_f2(r.best_of_ceiling)} ({r.best_env_step:,})", _f2(r.fall_from_best, "-"),
                         _f2(r.rho_approach_end), _f2(r.rho_object_end), _f2(r.truth_spearman_end),
                         _f2(r.flat_step_share_end, "-")])
        mean, worst = g.rho_last_of_ceiling.mean(), g.rho_last_of_ceiling.min()
        met = mean >= PHI_TARGET_MEAN and worst >= PHI_TARGET_MIN
        verdict = ("met" if met else "missed") if len(g) >= PHI_TARGET_SEEDS else \
            f"not read: {len(g)} seed{'s' if len(g) != 1 else ''} of {PHI_TARGET_SEEDS}"
        rows.append([task, label, f"mean of {len(g)}", "", "", f"**{_f2(mean)}**", "", "", "", "", "",
                     f"target {verdict} (worst seed {_f2(worst)})"])
    return lines + _md_table(header, rows) + [""]


def plot_phi_quality(rows: pd.DataFrame, out: Path) -> None:
    """One panel per task: each seed's ρ(Φ, progress) per version (solid) and ρ against the truth potential
    (dotted), the rule's ceiling dashed — ``phi_quality.png``."""
    tasks = sorted(rows.task.unique())
    nrows, ncols = _task_grid(len(tasks))
    fig, axes = plt.subplots(nrows, ncols, figsize=(5 * ncols, 3.6 * nrows), squeeze=False, layout="constrained")
    for ax, task in zip(axes.flat, tasks):
        t = rows[rows.task == task]
        for k, (seed, g) in enumerate(sorted(t.groupby("seed"), key=lambda x: x[0])):
            color = plt.cm.tab10(k % 10)
            ax.plot(g.env_step, g.rho, color=color, lw=1.6, label=f"seed {seed}: held-out progress ρ")
            ax.plot(g.env_step, g.truth_spearman, color=color, lw=1.0, ls=":", label=f"seed {seed}: ρ with Φ_truth on the images seen")
        ax.axhline(t.ceiling.mean(), color="k", ls="--", lw=1, label=f"the rule's ceiling {t.ceiling.mean():.2f}")
        ax.axhline(0, color="grey", lw=0.5)
        ax.set(title=task, xlabel="env steps", ylabel="Spearman ρ", ylim=(-1.05, 1.05))
        ax.legend(fontsize=7, loc="lower right")
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    fig.suptitle("Φ quality per potential version")
    _save(fig, out, "phi_quality")


def report(experiment_dir: Path, out: Path | None = None, *, grid_step: int | None = None,
           snap: float = DEFAULT_SNAP, reps: int = DEFAULT_REPS, seed: int = 0, quiet: bool = False,
           also: list[Path] = ()) -> Path:
    """Aggregate ``experiment_dir``, write every output into ``out`` (default <experiment>/analysis/) and
    return the path of report.md."""
    experiment_dir = Path(experiment_dir)
    out = Path(out) if out is not None else experiment_dir / "analysis"
    out.mkdir(parents=True, exist_ok=True)
    agg = aggregate(experiment_dir, grid_step=grid_step, snap=snap, reps=reps, seed=seed, also=also)
    agg.curves.to_csv(out / "curves.csv", index=False)
    agg.per_seed.to_csv(out / "per_seed.csv", index=False)
    agg.summary.to_csv(out / "summary.csv", index=False)
    agg.gaps.to_csv(out / "gap_closed.csv", index=False)
    table = None
    if agg.used:
        plot_curves(agg, RETURN, out, "curves_return")
        plot_curves(agg, SUCCESS, out, "curves_success")
        plot_iqm(agg, out)
        phi = phi_quality_rows(agg)
        if len(phi):
            phi.to_csv(out / "phi_quality.csv", index=False)
            plot_phi_quality(phi, out)
            table = phi_quality_table(phi)
            table.to_csv(out / "phi_table.csv", index=False)
    path = out / "report.md"
    path.write_text(markdown(agg, table))
    if not quiet:
        print(text_table(agg))
        print(f"report: {path}")
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__.split("\n\n")[0])
    ap.add_argument("experiment", type=Path, help="the experiment folder, runs/<experiment>")
    ap.add_argument("--out", type=Path, help="where to write (default: <experiment>/analysis/)")
    ap.add_argument("--with", dest="also", type=Path, action="append", default=[],
                    help="another experiment's folder whose cells join these (e.g. a third arm run elsewhere)")
    ap.add_argument("--grid-step", type=int, help="grid spacing in env steps (default: the cells' eval.every_steps)")
    ap.add_argument("--snap", type=float, default=DEFAULT_SNAP,
                    help="evaluations within this fraction of the spacing are placed on the grid step (default %(default)s)")
    ap.add_argument("--reps", type=int, default=DEFAULT_REPS, help="bootstrap resamples (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="the bootstrap's random seed")
    args = ap.parse_args(argv)
    if not args.experiment.is_dir():
        print(f"error: {args.experiment} is not a folder", file=sys.stderr)
        return 2
    report(args.experiment, args.out, grid_step=args.grid_step, snap=args.snap, reps=args.reps, seed=args.seed,
           also=args.also)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
