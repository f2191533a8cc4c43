"""`make plot RUN=`: one run's page and the CSV it was drawn from, equal to the run's metrics.csv rows."""

import csv
import subprocess
from pathlib import Path

import pandas as pd
import pytest
from PIL import Image

from experiments.run_plot import PANELS, main, plot_run

ROOT = Path(__file__).resolve().parent.parent


def _fake_run(folder: Path) -> Path:
    """A run folder whose metrics.csv holds a labelled run's metrics and some the page does not draw."""
    folder.mkdir(parents=True)
    with open(folder / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["wall_time", "env_step", "source", "metric", "value"])
        for step in range(0, 3000, 500):
            w.writerow([step / 10, step, "evaluator", "eval/return_discounted", repr(step / 3000)])
            w.writerow([step / 10, step, "evaluator", "eval/success_rate", repr(0.1 * (step // 1000))])
            w.writerow([step / 10, step, "potential_trainer", "potential/progress_spearman", repr(step / 6000)])
            w.writerow([step / 10, step, "actor-0", "actors/env_steps_per_s", "40.0"])
            w.writerow([step / 10, step, "actor-1", "actors/env_steps_per_s", "38.5"])
            w.writerow([step / 10, step, "learner", "sac/critic_loss", repr(1.0 / (1 + step))])
            w.writerow([step / 10, step, "learner", "replay/size", repr(float(step))])          # not drawn
            w.writerow([step / 10, step, "labeler", "potential/progress_spearman", "0.99"])      # not its source
    return folder


@pytest.mark.slow
def test_a_runs_page_and_its_csv_hold_exactly_the_runs_rows(tmp_path):
    run = _fake_run(tmp_path / "bp")
    png, out = plot_run(run)
    with Image.open(png) as im:
        assert im.size[0] > 1000 and im.size[1] > 600
    drawn = pd.read_csv(out)
    rows = pd.read_csv(run / "metrics.csv")
    wanted = {(s, m) for p in PANELS for s, m, _ in p.series}
    expect = rows[[(s, m) in wanted or ("*", m) in wanted for s, m in zip(rows["source"], rows["metric"])]]
    assert len(drawn) == len(expect) == 6 * 6
    pd.testing.assert_frame_equal(drawn.reset_index(drop=True),      # the same rows, values to float precision
                                  expect[["env_step", "source", "metric", "value"]].reset_index(drop=True),
                                  check_exact=False, rtol=1e-12, check_dtype=False)
    assert "replay/size" not in set(drawn["metric"]) and "labeler" not in set(drawn["source"])


@pytest.mark.slow
def test_make_plot_with_neither_names_what_there_is_and_a_run_named_as_an_experiment_gets_its_page(tmp_path, capsys):
    _fake_run(tmp_path / "runs" / "bp")
    (tmp_path / "runs" / "sweep").mkdir()
    (tmp_path / "runs" / "sweep" / "experiment.yaml").write_text("name: sweep\n")
    assert main(["--runs-dir", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert "experiments in" in err and "sweep" in err and "runs in" in err and "bp" in err
    assert main(["--experiment", str(tmp_path / "runs" / "bp")]) == 0       # a make-up run under EXP=
    assert (tmp_path / "runs" / "bp" / "plot.png").exists()
    assert main(["--run", str(tmp_path / "nothing")]) == 2
    assert "no metrics.csv" in capsys.readouterr().err


@pytest.mark.slow
def test_make_plot_without_a_name_is_an_error():
    r = subprocess.run(["make", "-s", "plot"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "make plot RUN=<run> or make plot EXP=<experiment>" in r.stderr
