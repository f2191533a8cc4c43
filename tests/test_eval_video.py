"""A run's policy seen and evaluated again: the evaluator's video of episode 0 (one frame per step, Φ and r
beside it) and `make eval`, which gives the run's own final evaluation figures for the same seeds."""

import json
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest

from tests.conftest import free_port

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.system


def _metric(metrics_csv: Path, name: str) -> list[tuple[int, float]]:
    import csv

    with open(metrics_csv) as f:
        return [(int(r["env_step"]), float(r["value"])) for r in csv.DictReader(f)
                if r["source"] == "evaluator" and r["metric"] == name]


def test_a_smoke_run_leaves_its_final_video_and_make_eval_repeats_its_final_evaluation(tmp_path):
    port = free_port()
    run = subprocess.run([sys.executable, "-m", "services.up", "--profile", "smoke", "run.name=vid",
                          f"run.runs_dir={tmp_path}", "run.method=pbrs-truth", "run.steps=1500",
                          "eval.video_every=1000", f"zenoh.router_listen=[tcp/127.0.0.1:{port}]"],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    run_dir = tmp_path / "vid"
    assert "demonstration budget" in run.stdout                        # the closing line says what to expect
    videos = sorted((run_dir / "videos").glob("eval-*"))
    assert [v.stem for v in videos] == ["eval-00001000", "eval-00001500"]     # video_every, and the final one
    frames = imageio.mimread(videos[-1], memtest=False)
    from common.config import load_config

    steps = load_config("paper", [run_dir / "config.yaml"]).task_spec().episode_steps
    assert frames and frames[0].ndim == 3 and len({f.shape for f in frames}) == 1
    assert len(frames) == steps == 500                                  # one frame per env step of the episode
    chart = np.asarray(frames[-1])[:, -100:]                           # Φ (green) is drawn beside the frame
    assert ((chart[..., 1] > 120) & (chart[..., 0] < 90) & (chart[..., 2] < 90)).any()

    ev = subprocess.run([sys.executable, "-m", "experiments.evaluate", str(run_dir)], cwd=ROOT, capture_output=True,
                        text=True, timeout=300)
    assert ev.returncode == 0, ev.stderr[-2000:]
    again = json.loads(ev.stdout)
    final = dict(_metric(run_dir / "metrics.csv", "eval/return_dense"))[1500]
    assert again["eval/return_dense"] == pytest.approx(final, rel=1e-6, abs=1e-6)   # the same episodes, the same policy
    assert again["eval/success_rate"] == dict(_metric(run_dir / "metrics.csv", "eval/success_rate"))[1500]
    assert "1500 env steps" in again["policy"]
    ev = subprocess.run([sys.executable, "-m", "experiments.evaluate", str(run_dir), "--episodes", "2", "--video",
                         "--checkpoint", "learner"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert ev.returncode == 0, ev.stderr[-2000:]
    out = json.loads(ev.stdout)
    assert out["episodes"] == 2 and Path(out["video"]).exists() and out["video_frames"] == len(frames)
