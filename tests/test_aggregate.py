"""experiments.aggregate / experiments.report on hand-made run folders with known answers."""

import json
import math

import numpy as np
import pandas as pd
import pytest

from common.algo.methods import METHODS
from experiments.aggregate import RETURN, SUCCESS, aggregate, auc, first_step, interpolate, iqm_ci, make_grid, mean_sem
from experiments.report import METHOD_COLORS, main, phi_quality_lines, phi_quality_table, report

REPS = 300      # bootstrap resamples: enough for the tests, fast


def make_cell(exp, task, method, seed, evals, axes=None, status="ok", every=100, budget=400, episodes=None,
              summary=True):
    """A cell folder as the runner and launcher leave it. evals: [(env_step, return, success)];
    episodes: {env_step: [(return, success), ...]} per-episode rows."""
    axes = axes or {}
    folder = exp / task / method
    if axes:
        folder = folder / ",".join(f"{k}={v}" for k, v in axes.items())
    folder = folder / f"seed-{seed}"
    folder.mkdir(parents=True)
    (folder / "cell.json").write_text(json.dumps(
        {"experiment": exp.name, "task": task, "method": method, "seed": seed, "axes": axes, "scale": 1.0,
         "budget": budget, "run": f"{exp.name}.{task}.{method}.seed-{seed}"}))
    (folder / "config.yaml").write_text(f"run:\n  steps: {budget}\neval:\n  every_steps: {every}\n  episodes: 2\n")
    rows = ["wall_time,env_step,source,metric,value", "0.5,50,learner,learner/updates,10"]
    for i, (step, ret, succ) in enumerate(evals):
        rows += [f"{i},{step},evaluator,{RETURN},{ret}", f"{i},{step},evaluator,{SUCCESS},{succ}",
                 f"{i},{step},evaluator,eval/return,{ret}", f"{i},{step},evaluator,eval/count,{i + 1}",
                 f"{i},{step},learner,{RETURN},999"]          # another source's row of the same name: ignored
    for step, eps in (episodes or {}).items():
        for r, s in eps:
            rows += [f"9,{step},evaluator,eval/episode_return_discounted,{r}", f"9,{step},evaluator,eval/episode_success,{s}"]
    (folder / "metrics.csv").write_text("\n".join(rows) + "\n")
    if summary:
        (folder / "summary.json").write_text(json.dumps(
            {"status": status, "reason": "" if status == "ok" else "learner crashed", "env_steps": budget,
             "budget": budget, "method": method, "task": task}))
    return folder


# ------------------------------------------------------------------------------------------ the statistics

def test_mean_and_sem_of_known_numbers():
    mean, sem, n = mean_sem(np.array([[1.0, 2.0, 7.0], [3.0, 4.0, np.nan], [5.0, np.nan, np.nan]]))
    assert mean[:2] == pytest.approx([3.0, 3.0]) and mean[2] == 7.0
    assert sem[0] == pytest.approx(2.0 / math.sqrt(3))        # std(1,3,5; ddof=1) = 2
    assert sem[1] == pytest.approx(1.0)                        # std(2,4; ddof=1) = √2, / √2
    assert math.isnan(sem[2]) and list(n) == [3, 2, 1]         # one seed: no SEM
    mean, sem, n = mean_sem(np.full((2, 1), np.nan))
    assert math.isnan(mean[0]) and n[0] == 0


def test_interpolation_onto_the_grid_never_extrapolates():
    grid = make_grid(100, 400)
    assert list(grid) == [100, 200, 300, 400]
    v = interpolate(np.array([100.0, 300.0]), np.array([0.2, 0.6]), grid)
    assert v[:3] == pytest.approx([0.2, 0.4, 0.6])             # 200: the midpoint
    assert math.isnan(v[3])                                     # past the last evaluation: nothing
    v = interpolate(np.array([200.0, 400.0]), np.array([1.0, 3.0]), grid)
    assert math.isnan(v[0]) and v[1:] == pytest.approx([1.0, 2.0, 3.0])   # nor before the first


def test_evaluations_just_past_a_grid_step_snap_onto_it():
    grid = make_grid(1000, 3000)
    steps, values = np.array([1010.0, 2030.0, 2990.0]), np.array([0.0, 1.0, 2.0])
    assert list(interpolate(steps, values, grid, snap_steps=100)) == [0.0, 1.0, 2.0]
    strict = interpolate(steps, values, grid, snap_steps=0)
    assert math.isnan(strict[0]) and math.isnan(strict[2])      # pure interpolation: 1000 and 3000 not reached
    assert strict[1] == pytest.approx(0.0 + (2000 - 1010) / (2030 - 1010))
    # two evaluations snapping onto one step: the closer one stands for it
    assert interpolate(np.array([990.0, 1050.0]), np.array([5.0, 7.0]), grid, snap_steps=100)[0] == 5.0


def test_steps_to_first_success_and_to_a_threshold():
    steps, succ = np.array([100.0, 200.0, 300.0, 400.0]), np.array([0.0, 0.0, 0.2, 0.9])
    assert first_step(steps, succ, 0.0, strict=True) == 300.0
    assert first_step(steps, succ, 0.8) == 400.0
    assert math.isnan(first_step(steps, np.zeros(4), 0.0, strict=True))


def test_auc_of_a_linear_curve_is_its_mean_value():
    grid = np.arange(100.0, 1001.0, 100.0)
    assert auc(grid, grid / 1000) == pytest.approx(0.55)        # (0.1 + 1.0) / 2
    assert auc(np.array([5.0]), np.array([0.3])) == 0.3
    assert math.isnan(auc(grid[:2], np.array([1.0, np.nan])))


@pytest.mark.slow
def test_iqm_of_known_values_and_its_interval():
    point, lo, hi = iqm_ci(np.arange(1.0, 9.0).reshape(-1, 1), reps=REPS)
    assert point[0] == pytest.approx(np.mean([3, 4, 5, 6]))    # IQM of 1..8: mean of 3..6
    assert lo[0] <= point[0] <= hi[0] and lo[0] < hi[0]
    # columns with different numbers of runs (NaN dropped) are estimated separately
    point, lo, hi = iqm_ci(np.array([[1.0, 2.0], [2.0, np.nan], [3.0, 4.0], [4.0, np.nan]]), reps=REPS)
    assert point == pytest.approx([2.5, 3.0])


def test_every_method_has_its_fixed_colour():
    assert set(METHOD_COLORS) == set(METHODS)
    assert len(set(METHOD_COLORS.values())) == len(METHOD_COLORS)


# ------------------------------------------------------------------------------------ a whole experiment

@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    """sparse: 3 seeds ok (one ends early), 1 failed, 1 never finished; vlm-pbrs: 2 axis values × 2 seeds."""
    exp = tmp_path_factory.mktemp("runs") / "exp"
    exp.mkdir()
    t = "button-press"
    make_cell(exp, t, "sparse", 0, [(100, 0.0, 0.0), (200, 0.0, 0.0), (300, 0.5, 0.5), (400, 1.0, 1.0)])
    make_cell(exp, t, "sparse", 1, [(104, 0.0, 0.0), (205, 0.2, 0.0), (301, 0.4, 0.0), (402, 0.6, 0.0)])
    make_cell(exp, t, "sparse", 2, [(100, 0.0, 0.0), (300, 0.8, 0.0)],               # evaluated 100, 300 only
              episodes={300: [(0.2, 0.0), (0.4, 1.0)]})                              # its final, per episode
    make_cell(exp, t, "sparse", 3, [(100, 9.0, 1.0)], status="failed")
    make_cell(exp, t, "sparse", 4, [(100, 9.0, 1.0)], summary=False)
    for acc, base in ((0.5, 0.1), (1.0, 0.5)):
        for seed in (0, 1):
            make_cell(exp, t, "vlm-pbrs", seed, [(s, base + seed * 0.1 + s / 1000, 1.0 if s >= 200 else 0.0)
                                                  for s in (100, 200, 300, 400)], axes={"labeler.accuracy": acc})
    return exp


def _row(summary, method, axes=""):
    r = summary[(summary["method"] == method) & (summary["axes"] == axes)]
    assert len(r) == 1
    return r.iloc[0]


@pytest.mark.slow
def test_aggregate_statistics(experiment):
    agg = aggregate(experiment, reps=REPS)
    assert {c.rel for c in agg.excluded} == {"button-press/sparse/seed-3", "button-press/sparse/seed-4"}
    assert {c.status for c in agg.excluded} == {"failed", "missing"}
    s = agg.summary
    sp = _row(s, "sparse")
    assert sp["n_seeds"] == 3 and sp["n_cells"] == 5 and sp["seeds"] == "0 1 2"
    # final = each seed's last evaluation; seed 2's from its episode rows (mean 0.3), not its mean row (0.8)
    finals = [1.0, 0.6, 0.3]
    assert sp["final_return_mean"] == pytest.approx(np.mean(finals))
    assert sp["final_return_sem"] == pytest.approx(np.std(finals, ddof=1) / math.sqrt(3))
    assert sp["final_success_mean"] == pytest.approx((1.0 + 0.0 + 0.5) / 3)
    assert sp["first_success_mean"] == 300.0 and sp["first_success_never"] == 2   # only seed 0 ever succeeds
    assert sp["success80_mean"] == 400.0 and sp["success80_never"] == 2
    assert (sp["auc_from"], sp["auc_to"]) == (100.0, 300.0)     # seed 2 reached 300 only
    seed0 = auc(np.array([100.0, 200, 300]), np.array([0.0, 0.0, 0.5]))
    seed1 = auc(np.array([100.0, 200, 300]), np.array([0.0, 0.2, 0.4]))
    seed2 = auc(np.array([100.0, 200, 300]), np.array([0.0, 0.4, 0.8]))  # 200: midpoint of 100 and 300
    assert sp["auc_return_mean"] == pytest.approx(np.mean([seed0, seed1, seed2]))
    assert sp["iqm_final_return_lo"] <= sp["iqm_final_return"] <= sp["iqm_final_return_hi"]
    pb = _row(s, "vlm-pbrs", "labeler.accuracy=0.5")
    assert pb["n_seeds"] == 2 and pb["final_return_mean"] == pytest.approx(0.1 + 0.05 + 0.4)
    assert pb["first_success_mean"] == 200.0 and pb["first_success_never"] == 0
    assert _row(s, "vlm-pbrs", "labeler.accuracy=1.0")["final_success_mean"] == 1.0
    # the curve: the late grid step counts only the seeds that reached it
    c = agg.curves[(agg.curves["method"] == "sparse") & (agg.curves["metric"] == RETURN)].set_index("env_step")
    assert c.loc[200.0, "mean"] == pytest.approx((0.0 + 0.2 + 0.4) / 3) and c.loc[200.0, "n_seeds"] == 3
    assert c.loc[400.0, "n_seeds"] == 2 and c.loc[400.0, "mean"] == pytest.approx(0.8)


@pytest.mark.slow
def test_report_writes_every_output(experiment, tmp_path, capsys):
    path = report(experiment, tmp_path / "out", reps=REPS)
    out = tmp_path / "out"
    assert path == out / "report.md"
    for name in ("curves_return", "curves_success", "iqm"):
        for ext in ("png", "pdf"):
            assert (out / f"{name}.{ext}").stat().st_size > 1000
    curves = pd.read_csv(out / "curves.csv")
    assert list(curves.columns) == ["task", "method", "axes", "env_step", "metric", "mean", "sem", "n_seeds"]
    # 3 groups × 2 metrics = 6 curves on grid 100..400, every one with 4 points
    assert curves.groupby(["task", "method", "axes", "metric"], dropna=False).ngroups == 6
    assert len(curves) == 6 * 4
    per_seed = pd.read_csv(out / "per_seed.csv")
    # 7 counted seeds × 2 metrics × 4 grid steps, less seed 2 of sparse at 400 (never evaluated there)
    assert len(per_seed) == 7 * 2 * 4 - 2
    summary = pd.read_csv(out / "summary.csv")
    assert len(summary) == 3 and "iqm_auc_return_hi" in summary.columns
    md = path.read_text()
    for needed in ("curves_return.png", "curves_success.png", "iqm.png", "button-press/sparse/seed-3",
                   "failed", "button-press/sparse/seed-4", "missing", "standard error", "interpolated",
                   "vlm-pbrs labeler.accuracy=0.5", "3 ok / 5 found"):
        assert needed in md, needed
    printed = capsys.readouterr().out
    assert "sparse" in printed and "left out: 2 cell(s)" in printed


@pytest.mark.slow
def test_cli_default_out_is_the_experiment_analysis_folder(tmp_path):
    exp = tmp_path / "runs" / "tiny"
    make_cell(exp, "door-open", "dense", 0, [(100, 0.1, 0.0), (200, 0.3, 1.0)], budget=200)
    (exp / "spec.yaml").write_text("name: tiny\nbudget: 200\ntasks: [door-open]\nmethods: [dense, sparse]\nseeds: 1\n")
    assert main([str(exp), "--reps", str(REPS)]) == 0
    md = (exp / "analysis" / "report.md").read_text()
    assert "door-open/sparse/seed-0" in md and "1 ok / 1 found / 1 in spec" in md   # the spec's cell with no folder
    curves = pd.read_csv(exp / "analysis" / "curves.csv")
    assert len(curves) == 2 * 2 and curves["sem"].isna().all()     # one seed: no SEM
    assert (exp / "analysis" / "report.md").exists()
    assert aggregate(exp, reps=REPS).excluded == []                # the analysis folder is no cell


def test_an_experiment_with_nothing_ok_says_so(tmp_path, capsys):
    exp = tmp_path / "bad"
    make_cell(exp, "door-open", "sparse", 0, [(100, 0.1, 0.0)], status="interrupted")
    (exp / "door-open" / "sparse" / "seed-1").mkdir()                     # made, never started
    md = report(exp, reps=REPS).read_text()
    assert "0 finished ok" in md and "interrupted" in md and "no cell.json" in md
    assert not (exp / "analysis" / "curves_return.png").exists()
    assert len(pd.read_csv(exp / "analysis" / "curves.csv")) == 0
    assert "no cell finished ok" in capsys.readouterr().out


@pytest.mark.slow
def test_report_draws_phi_quality_from_the_trainers_rows(tmp_path):
    """phi_quality.csv holds each ok cell's ρ per version as its metrics.csv has it, and phi_quality.png is drawn."""
    exp = tmp_path / "phi"
    exp.mkdir()
    for seed in (0, 1):
        folder = make_cell(exp, "button-press", "vlm-pbrs", seed, [(100, 0.0, 0.0), (200, 0.0, 0.0)])
        extra = ["1,0,potential_trainer,potential/progress_spearman_ceiling,0.9"]
        for step, rho in ((100, -0.5 + seed), (200, 0.25 + seed / 2)):
            extra += [f"2,{step},potential_trainer,potential/progress_spearman,{rho}",
                      f"2,{step},potential_trainer,potential/truth_spearman,{rho / 2}",
                      f"2,{step},learner,potential/progress_spearman,7"]        # another source's: ignored
        with open(folder / "metrics.csv", "a") as f:
            f.write("\n".join(extra) + "\n")
    out = tmp_path / "out"
    report(exp, out, reps=REPS, quiet=True)
    phi = pd.read_csv(out / "phi_quality.csv").sort_values(["seed", "env_step"])
    assert phi.rho.tolist() == [-0.5, 0.25, 0.5, 0.75] and phi.truth_spearman.tolist() == [-0.25, 0.125, 0.25, 0.375]
    assert (phi.ceiling == 0.9).all() and (out / "phi_quality.png").stat().st_size > 0
    table = pd.read_csv(out / "phi_table.csv").sort_values("seed")
    assert table.rho_last.tolist() == pytest.approx([-0.125, 0.625]) and table.versions.tolist() == [2, 2]
    assert "## Φ quality per seed" in (out / "report.md").read_text()


def _phi_rows(task, seeds_rhos, ceiling=0.8):
    return pd.DataFrame([{"task": task, "method": "vlm-pbrs", "axes": "", "seed": seed, "env_step": 100 * (i + 1),
                          "ceiling": ceiling, "rho": rho, "truth_spearman": rho / 2, "flat_step_share": 0.25,
                          "rho_approach": 0.9, "rho_object": -0.5}
                         for seed, rhos in seeds_rhos.items() for i, rho in enumerate(rhos)])


def test_the_phi_table_reads_each_seeds_last_five_versions_against_the_ceiling_and_the_target():
    """Known ρ per version (ceiling 0.8): seed 0 peaks at 0.9 then holds 0.5 (last 5: 0.5, ÷ 0.8 = 0.625,
    best 1.125 at 200, fall 0.5); seed 1 holds 0.72 (0.9); seed 2 holds 0.32 (0.4, under the 0.5 floor).
    Mean 0.642 with a seed at 0.4: missed; two seeds: not read; three good seeds: met."""
    rows = _phi_rows("door-open", {0: [0.1, 0.9, 0.5, 0.5, 0.5, 0.5, 0.5], 1: [0.72] * 6, 2: [0.32] * 6})
    table = phi_quality_table(rows).set_index("seed")
    assert table.loc[0, "rho_last"] == pytest.approx(0.5) and table.loc[0, "rho_last_of_ceiling"] == pytest.approx(0.625)
    assert table.loc[0, "best_of_ceiling"] == pytest.approx(1.125) and table.loc[0, "best_env_step"] == 200
    assert table.loc[0, "fall_from_best"] == pytest.approx(0.5) and table.loc[0, "versions"] == 7
    assert table.loc[1, "rho_last_of_ceiling"] == pytest.approx(0.9) and table.loc[1, "fall_from_best"] == pytest.approx(0)
    assert table.loc[2, "rho_object_end"] == -0.5 and table.loc[2, "truth_spearman_end"] == pytest.approx(0.16)
    md = "\n".join(phi_quality_lines(phi_quality_table(rows)))
    assert "**+0.64**" in md and "target missed (worst seed +0.40)" in md
    two = "\n".join(phi_quality_lines(phi_quality_table(rows[rows.seed < 2])))
    assert "target not read: 2 seeds of 3" in two
    good = _phi_rows("window-open", {s: [0.72] * 5 for s in range(3)})
    assert "target met (worst seed +0.90)" in "\n".join(phi_quality_lines(phi_quality_table(good)))
    assert phi_quality_lines(phi_quality_table(rows.iloc[:0])) == []


@pytest.mark.slow
def test_the_share_of_the_auc_gap_between_sparse_and_the_truth_potential(tmp_path):
    """Known AUCs of success (a constant curve's AUC is its value): sparse 0.1, pbrs-truth 0.5 and VLM-PBRS
    0.3 on every seed close half the gap; the report says so with its CI and writes gap_closed.csv. A task
    without pbrs-truth gets no row. The first success's IQM counts a seed that never succeeded at its last step."""
    exp = tmp_path / "exp"
    exp.mkdir()
    steps = (100, 200, 300, 400)
    for seed in range(3):
        for method, value in (("sparse", 0.1), ("pbrs-truth", 0.5), ("vlm-pbrs", 0.3 + 0.02 * (seed - 1))):
            make_cell(exp, "button-press", method, seed, [(s, value, value) for s in steps])
        make_cell(exp, "door-open", "sparse", seed, [(s, 0.0, 0.0) for s in steps])
        make_cell(exp, "door-open", "vlm-pbrs", seed, [(s, 0.0, 1.0 if s == 400 and seed else 0.0) for s in steps])
    agg = aggregate(exp, reps=REPS)
    assert len(agg.gaps) == 1
    g = agg.gaps.iloc[0]
    assert (g.task, g.method, g.n_seeds) == ("button-press", "vlm-pbrs", 3)
    assert (g.auc_sparse, g.auc_truth, g.auc_method) == pytest.approx((0.1, 0.5, 0.3))
    assert g.gap_closed == pytest.approx(0.5)
    assert 0.4 < g.gap_closed_lo <= 0.5 <= g.gap_closed_hi < 0.6           # seeds 0.28, 0.30, 0.32
    door = _row(agg.summary[agg.summary["task"] == "door-open"], "vlm-pbrs")
    assert door["iqm_auc_success"] == pytest.approx(np.mean([0.0, 1 / 6, 1 / 6]))   # IQM of 3 is their mean
    assert door["iqm_first_success_censored"] == pytest.approx(400.0)              # never (at 400), 400, 400
    path = report(exp, tmp_path / "out", reps=REPS, quiet=True)
    md = path.read_text()
    assert "## Share of the AUC gap closed" in md and "| button-press | vlm-pbrs | 0.1 (n=3) | 0.5 (n=3) | 0.3 (n=3) | 0.5 [" in md, md
    assert pd.read_csv(tmp_path / "out" / "gap_closed.csv")["gap_closed"].tolist() == pytest.approx([0.5])
