"""One run's page: what a researcher looks at first, from the run's own ``metrics.csv``.

    python -m experiments.run_plot --run runs/<RUN>           # make plot RUN=<RUN>
    python -m experiments.run_plot --experiment runs/<EXP>    # make plot EXP=<EXP>: experiments.report
    python -m experiments.run_plot                            # neither: an error listing what there is

Writes into the run's folder
  plot.png   one page, a panel per question: is it learning (evaluation return and success), is Φ any good
             (ρ against the held-out expert's progress, its ceiling, r_ψ against the truth potential), are the
             labels right (agreement with the truth, labels so far), how do the losses go (SAC's critic and
             actor, r_ψ's), how fast does it run (env steps/s per actor, SAC updates/s)
  plot.csv   exactly the rows drawn — ``env_step, source, metric, value`` as in metrics.csv — so a figure's
             every point can be checked against the run's record
A panel whose metrics the run has none of (a sparse run's Φ) says so instead of drawing an empty frame.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import matplotlib

from common.run_dir import RunDir

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402


@dataclass(frozen=True)
class Panel:
    title: str
    series: tuple[tuple[str, str, str], ...]      # (source, or "*" for every source, metric, label)
    ylabel: str = ""


PANELS = (
    Panel("evaluation", (("evaluator", "eval/return_discounted", "discounted return"),
                         ("evaluator", "eval/success_rate", "success rate"))),
    Panel("Φ quality (held-out expert)", (
        ("potential_trainer", "potential/progress_spearman", "ρ(Φ, expert progress)"),
        ("potential_trainer", "potential/progress_spearman_approach", "ρ before the object moves"),
        ("potential_trainer", "potential/progress_spearman_object", "ρ once the object moves"),
        ("potential_trainer", "potential/progress_spearman_ceiling", "the labelling rule's ceiling"),
        ("potential_trainer", "potential/truth_spearman", "ρ(r_ψ, truth potential)")), "Spearman ρ"),
    Panel("labels", (("potential_trainer", "labels/truth_agreement", "agreement with the truth"),
                     ("potential_trainer", "potential/train_accuracy", "r_ψ train accuracy"))),
    Panel("shaping", (("learner", "shaping/phi_mean", "mean Φ in SAC's batches"),
                      ("learner", "shaping/abs_f_mean", "mean |F|"),
                      ("learner", "shaping/flat_share", "share of F ≈ 0"))),
    Panel("losses", (("learner", "sac/critic_loss", "SAC critic"), ("learner", "sac/actor_loss", "SAC actor"),
                     ("potential_trainer", "potential/loss", "r_ψ (Eq. 3)"))),
    Panel("throughput", (("*", "actors/env_steps_per_s", "env steps/s"),
                         ("learner", "learner/updates_per_s", "SAC updates/s")), "per second"),
)


class NoMetrics(Exception):
    """The folder is not a run's (no metrics.csv), or the file holds no rows."""


def load(run_dir: Path) -> pd.DataFrame:
    path = RunDir(run_dir).metrics
    if not path.exists():
        raise NoMetrics(f"{run_dir} has no metrics.csv: not a run's folder (runs/<RUN>/, written by make up)")
    rows = pd.read_csv(path)
    if rows.empty:
        raise NoMetrics(f"{path} holds no rows yet")
    return rows


def drawn_rows(rows: pd.DataFrame) -> pd.DataFrame:
    """The rows of ``rows`` that the page draws, in file order."""
    keep = pd.Series(False, index=rows.index)
    for panel in PANELS:
        for source, metric, _ in panel.series:
            keep |= (rows["metric"] == metric) & ((rows["source"] == source) if source != "*" else True)
    return rows.loc[keep, ["env_step", "source", "metric", "value"]]


def plot_run(run_dir: Path) -> tuple[Path, Path]:
    """Write ``plot.png`` and ``plot.csv`` into ``run_dir``; their paths."""
    rows = drawn_rows(load(run_dir))
    fig, axes = plt.subplots(2, 3, figsize=(15, 8), constrained_layout=True)
    for ax, panel in zip(axes.flat, PANELS):
        drawn = 0
        for source, metric, label in panel.series:
            sel = rows[(rows["metric"] == metric) & ((rows["source"] == source) if source != "*" else True)]
            for src, part in sel.groupby("source", sort=True):
                ax.plot(part["env_step"], part["value"], marker="." if len(part) < 60 else None,
                        label=label + (f" ({src})" if source == "*" else ""))
                drawn += 1
        ax.set_title(panel.title)
        ax.set_xlabel("env steps")
        if panel.ylabel:
            ax.set_ylabel(panel.ylabel)
        if drawn:
            ax.legend(fontsize=8)
            ax.grid(alpha=0.3)
        else:
            ax.text(0.5, 0.5, "no such metrics in this run", ha="center", va="center", transform=ax.transAxes,
                    color="gray")
    fig.suptitle(f"run {run_dir.name}")
    png, csv = RunDir(run_dir).plot_png, RunDir(run_dir).plot_csv
    fig.savefig(png, dpi=110)
    plt.close(fig)
    rows.to_csv(csv, index=False)
    return png, csv


def what_exists(runs_dir: Path) -> tuple[list[str], list[str]]:
    """The experiments (folders with experiment.yaml) and the runs (folders with metrics.csv) in ``runs_dir``."""
    folders = sorted(p for p in runs_dir.iterdir() if p.is_dir() and not p.name.startswith(".")) \
        if runs_dir.is_dir() else []
    return ([p.name for p in folders if (p / "experiment.yaml").exists() or (p / "spec.yaml").exists()],
            [p.name for p in folders if RunDir(p).metrics.exists()])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.run_plot", description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, help="a run's folder, runs/<RUN>: its page")
    ap.add_argument("--experiment", type=Path, help="an experiment's folder, runs/<EXP>: its report")
    ap.add_argument("--runs-dir", type=Path, default=Path("runs"), help="where to list from when neither is given")
    a = ap.parse_args(argv)
    if a.run is None and a.experiment is None or a.run is not None and a.experiment is not None:
        experiments, runs = what_exists(a.runs_dir)
        print("error: name one run or one experiment: make plot RUN=<run> or make plot EXP=<experiment>\n"
              f"  experiments in {a.runs_dir}/: {', '.join(experiments) or '(none)'}\n"
              f"  runs in {a.runs_dir}/: {', '.join(runs) or '(none)'}", file=sys.stderr)
        return 2
    if a.experiment is not None and RunDir(a.experiment).metrics.exists() \
            and not (a.experiment / "experiment.yaml").exists():
        print(f"{a.experiment} is one run (make up), not an experiment: its page", file=sys.stderr)
        a.run = a.experiment
    elif a.experiment is not None:
        from experiments.report import main as report_main

        return report_main([str(a.experiment)])
    try:
        png, csv = plot_run(a.run)
    except NoMetrics as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{png}\n{csv}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
