"""The whole system: every service its own process over Zenoh on loopback, a few thousand env steps."""

import csv
import hashlib
import io
import json
import os
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest

from tests.conftest import free_port

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.system


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "services.up", "--profile", "smoke", "run.name=system", f"run.runs_dir={runs}",
           f"zenoh.connect=[{endpoint}]", f"zenoh.router_listen=[{endpoint}]", "labeler.name=system-test",
           "eval.video_every=1000"]
    # PBRS_WIRING: every service writes the keys it declared (the topology test)
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PBRS_WIRING=str(runs / "wiring"))
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    run_dir = runs / "system"
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted((run_dir / "logs").glob("*.log")))
    assert proc.returncode == 0, f"launcher failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}\n{logs}"
    rows = defaultdict(list)
    with open(run_dir / "metrics.csv") as f:
        for r in csv.DictReader(f):
            rows[(r["source"], r["metric"])].append((int(r["env_step"]), float(r["value"])))
    return run_dir, rows, proc.stdout


def values(rows, source, metric):
    return [v for _, v in rows[(source, metric)]]


def test_run_reached_budget_and_wrote_its_folder(smoke_run):
    run_dir, rows, stdout = smoke_run
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["reason"] == "budget reached" and summary["env_steps"] >= 2000
    assert (run_dir / "config.yaml").exists()
    assert list((run_dir / "tensorboard").glob("events.out.tfevents.*"))
    assert (run_dir / "checkpoints" / "learner.pt").exists() and (run_dir / "checkpoints" / "potential.pt").exists()
    assert "env steps" in stdout and "labels" in stdout          # progress was shown
    # every file and folder the run left is one RunDir names (one owner of the run folder's names)
    from common.run_dir import RunDir

    files = RunDir(run_dir)
    named = {getattr(files, k).name for k, v in vars(RunDir).items() if isinstance(v, property)
             and getattr(files, k).parent == run_dir}
    assert {p.name for p in run_dir.iterdir()} <= named, sorted({p.name for p in run_dir.iterdir()} - named)
    assert files.learner_checkpoint.exists() and files.potential_checkpoint.exists() and files.final_policy.exists()
    assert files.log("learner").exists() and list(files.preferences.glob("round-*.npz"))


def test_at_least_two_potential_versions_and_labels_persisted(smoke_run):
    run_dir, rows, _ = smoke_run
    assert max(values(rows, "potential_trainer", "potential/version")) >= 2
    rounds = sorted((run_dir / "preferences").glob("round-*.npz"))
    assert len(rounds) >= 2
    assert max(values(rows, "potential_trainer", "labels/count")) >= 20


def test_learner_relabelled_the_whole_buffer_after_each_version(smoke_run):
    run_dir, rows, _ = smoke_run
    published = int(max(values(rows, "potential_trainer", "potential/version")))
    relabelled = {int(v) for v in values(rows, "learner", "potential/relabelled_version")}
    # each version is relabelled (the last one may arrive after the learner stopped)
    assert set(range(1, published)) <= relabelled, (published, relabelled)
    sizes = values(rows, "learner", "potential/relabelled")
    capacity = 1500                              # configs/smoke.yaml: the ring wrapped before the end
    assert max(sizes) == capacity, sizes


def test_actors_received_increasing_policy_versions(smoke_run):
    _, rows, _ = smoke_run
    for actor in ("actor-0", "actor-1"):
        seen = values(rows, actor, "actors/policy_version")
        assert seen == sorted(seen) and max(seen) >= 2, (actor, seen)


def test_evaluator_rows_and_no_rejections(smoke_run):
    from common.config import load_config
    from common.cores.evaluator import eval_steps

    run_dir, rows, _ = smoke_run
    cfg = load_config("smoke")
    evals = rows[("evaluator", "eval/return_discounted")]
    assert len(evals) >= 1 and all(0.0 <= v <= 100.0 for _, v in evals)
    assert rows[("evaluator", "eval/success_rate")]
    assert all(v == 0 for (s, m), vs in rows.items() if m == "messages/rejected" for _, v in vs)
    # exactly at each multiple of eval.every_steps and at the budget, each once
    assert [step for step, _ in evals] == eval_steps(cfg.eval.every_steps, cfg.run.steps) == [500, 1000, 1500, 2000]
    updates = dict(rows[("evaluator", "eval/updates")])       # each after the updates owed up to its step
    assert all(updates[m] == (m - cfg.sac.initial_exploration_steps) * cfg.sac.updates_per_step for m in updates)
    for metric in ("eval/episode_return_discounted", "eval/episode_success", "eval/episode"):   # one row per episode
        assert sorted(step for step, _ in rows[("evaluator", metric)]) == sorted(
            m for m, _ in evals for _ in range(cfg.eval.episodes)), metric
    # the labeler's rows on the run's clock: at the env step of the latest label round, once there was one
    served = rows[("labeler", "labeler/served")]
    assert all(step >= cfg.sac.initial_exploration_steps for step, n in served if n > 0) and max(served)[0] > 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert (summary["method"], summary["task"], summary["seed"], summary["profile"]) == (
        "vlm-pbrs", "button-press", 0, "smoke")
    assert summary["config_hash"] == hashlib.sha256((run_dir / "config.yaml").read_bytes()).hexdigest()[:16]
    assert summary["code_version"] and summary["status"] == "ok" and summary["evaluated_at_budget"] is True


def test_topology_is_what_the_services_declare(smoke_run):
    """common/protocol/keys.py TOPOLOGY against the keys each service of a real vlm-pbrs run declared."""
    from common.protocol.keys import CONSUMING, PRODUCING, TOPOLOGY, topology_link

    run_dir, _, _ = smoke_run
    files = sorted((run_dir.parent / "wiring").glob("*.json"))
    declared = [json.loads(f.read_text()) for f in files]
    services = {d["service"] for d in declared}
    assert services == {"launcher", "router", "labeler", "potential_trainer", "learner", "evaluator", "actor"}, services
    seen: dict[tuple[str, str], set[str]] = defaultdict(set)     # (topology key, producer|consumer) -> services
    for d in declared:
        for role, key in d["declared"]:
            link = topology_link(key)
            assert link is not None, f"{d['service']} declares {role} {key}: not in TOPOLOGY"
            side = "producer" if role in PRODUCING else "consumer"
            assert role in PRODUCING + CONSUMING, role
            seen[(link.key, side)].add(d["service"])
    for link in TOPOLOGY:
        for side, named in (("producer", link.producers), ("consumer", link.consumers)):
            required = {n for n in named if not n.endswith("?")}
            allowed = required | {n.rstrip("?") for n in named}
            got = seen[(link.key, side)]
            assert required <= got, f"{link.key}: TOPOLOGY says {sorted(required - got)} {side}s it; nobody did"
            assert got <= allowed, f"{link.key}: {sorted(got - allowed)} {side} it, TOPOLOGY does not say so"


def _unlabelled_smoke_run(tmp_path, method, steps):
    """A smoke make up of a method without labels, on its own router port; (the launcher's output, run folder).
    No labeler and no trainer start."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "services.up", "--profile", "smoke", f"run.name={method}", f"run.runs_dir={tmp_path}",
           f"run.method={method}", f"run.steps={steps}", f"zenoh.connect=[{endpoint}]", f"zenoh.router_listen=[{endpoint}]"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env=dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl")))
    run_dir = tmp_path / method
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    logs = {p.stem for p in (run_dir / "logs").glob("*.log")}
    assert logs == {"router", "learner", "evaluator", "actor-0", "actor-1"}, logs
    return proc.stdout, run_dir


def test_dense_method_runs_without_labeler_trainer_or_images(tmp_path):
    # a budget that is no multiple of eval.every_steps (500) nor of the chunk (25): evaluated at it too
    _, run_dir = _unlabelled_smoke_run(tmp_path, "dense", 1010)
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    assert "learner (dense)" in learner_log and "× 0px" in learner_log
    assert "images off" in (run_dir / "logs" / "actor-0.log").read_text()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["updates"] > 0 and summary["labels"] == 0
    assert summary["env_steps"] == 1010 and summary["evaluated_at_budget"] is True
    with open(run_dir / "metrics.csv") as f:
        steps = [int(r["env_step"]) for r in csv.DictReader(f)
                 if r["source"] == "evaluator" and r["metric"] == "eval/return_discounted"]
    assert steps == [500, 1000, 1010], steps


def test_pbrs_truth_runs_shaped_by_the_truth_potential_without_labeler_trainer_or_images(tmp_path):
    """The upper bound end to end: no labeler, no trainer, no images; the launcher measured the truth scale
    into the run's config; the learner's Φ is version 1 from the start and shapes SAC's batches."""
    import yaml

    out, run_dir = _unlabelled_smoke_run(tmp_path, "pbrs-truth", 1000)
    assert "truth potential: Φ = 0.9·p(s)" in out and "no labeler" in out
    scale = yaml.safe_load((run_dir / "config.yaml").read_text())["potential"]["truth_scale"]
    assert len(scale) == 2 and min(scale) > 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["labels"] == 0 and summary["updates"] > 0
    rows = defaultdict(list)
    with open(run_dir / "metrics.csv") as f:
        for r in csv.DictReader(f):
            rows[(r["source"], r["metric"])].append((int(r["env_step"]), float(r["value"])))
    assert set(values(rows, "learner", "potential/version")) == {1.0}
    assert values(rows, "learner", "shaping/abs_f_mean") and max(values(rows, "learner", "shaping/abs_f_mean")) > 0
    assert 0 < max(values(rows, "learner", "shaping/phi_mean")) <= 0.9


def test_one_actor_process_with_two_environments_is_two_streams(tmp_path):
    """actors.envs_per_actor=2: one actor process, two streams of one name. The run can reach its budget only
    if the learner takes and acknowledges both (the process waits while either has max_unacked_chunks in
    flight), and the launcher's budget clock accepts Credits over both."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "services.up", "--profile", "smoke", "run.name=vec", f"run.runs_dir={tmp_path}",
           "run.method=dense", "run.steps=1000", "run.seed=2", "actors.count=1", "actors.envs_per_actor=2",
           f"zenoh.connect=[{endpoint}]", f"zenoh.router_listen=[{endpoint}]"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env=dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl")))
    run_dir = tmp_path / "vec"
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert {p.stem for p in (run_dir / "logs").glob("*.log")} == {"router", "learner", "evaluator", "actor-0"}
    assert "1 actors × 2 envs" in proc.stdout
    actor_log = (run_dir / "logs" / "actor-0.log").read_text()
    assert "stepping 2 × button-press" in actor_log and "seeds 2000, 2001" in actor_log     # run.seed · 1000 + 0, 1
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["env_steps"] == 1000 and summary["refused_credits"] == 0 and summary["updates"] > 0
    with open(run_dir / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["source"] == "learner" and r["metric"] == "learner/refused_impostor"]
    assert rows and all(float(r["value"]) == 0 for r in rows)


# ----------------------------------------------------------------------------- new task families, end to end


WORKED_EXAMPLE = ["env.entry_point=examples.point_reach:PointReachEnv", "env.episode_steps=100", "env.camera=top",
                  "env.goal=Move the blue ball onto the green pad.", "env.success=examples.point_reach:success",
                  "env.truth=examples.point_reach:truth"]


@pytest.mark.parametrize("name, task_args", [
    ("fetch", ["env.task=fetch-push-v4", "env.goal=Push the black block to the goal on the table."]),
    ("example", WORKED_EXAMPLE),                  # docs/tasks.md "Bring your own task": examples/point_reach.py
])
def test_new_family_runs_a_smoke_make_up_with_the_oracle(tmp_path, name, task_args):
    """A Fetch task and the worked example of a user's own env: a smoke-sized run, every service, the
    oracle labeler; it ends ok, labels agree with the truth, Φ is trained and adopted, it is evaluated."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "services.up", "--profile", "smoke", f"run.name={name}", f"run.runs_dir={tmp_path}",
           "run.steps=1000", f"zenoh.connect=[{endpoint}]", f"zenoh.router_listen=[{endpoint}]",
           f"labeler.name=system-{name}", *task_args]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env=dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl")))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((tmp_path / name / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["env_steps"] == 1000, summary
    assert summary["labels"] > 0 and summary["labels_truth_agreement"] == 1.0, summary
    assert summary["relabelled_version"] >= 1 and summary["evaluations"] > 0, summary
    if name == "example":      # the launcher measured the user env's sizes and wrote them into the run's config
        import yaml

        env = yaml.safe_load((tmp_path / name / "config.yaml").read_text())["env"]
        assert (env["task"], env["observation_dim"], env["action_dim"]) == ("user", 6, 2)
        assert "user env env.entry_point=examples.point_reach:PointReachEnv: observation 6, action 2" in proc.stdout


# ----------------------------------------------------------------------------- looking at the run (issue #26)
def _metric(metrics_csv: Path, name: str) -> list[tuple[int, float]]:
    import csv

    with open(metrics_csv) as f:
        return [(int(r["env_step"]), float(r["value"])) for r in csv.DictReader(f)
                if r["source"] == "evaluator" and r["metric"] == name]


def test_the_run_leaves_its_videos_and_make_eval_repeats_its_final_evaluation(smoke_run):
    """Evaluation videos (eval.video_every=1000 and the final one) and `make eval` of the run's saved policy:
    the same episodes and policy give the run's own figures at the budget."""
    run_dir, _, stdout = smoke_run
    assert "demonstration budget" in stdout                            # the closing line says what to expect
    budget = json.loads((run_dir / "summary.json").read_text())["budget"]
    videos = sorted((run_dir / "videos").glob("eval-*"))
    assert [v.stem for v in videos] == [f"eval-{s:08d}" for s in range(1000, budget, 1000)] + [f"eval-{budget:08d}"]
    frames = imageio.mimread(videos[-1], memtest=False)
    from common.config import load_config

    steps = load_config("paper", [run_dir / "config.yaml"]).task_spec().episode_steps
    assert frames and frames[0].ndim == 3 and len({f.shape for f in frames}) == 1
    assert len(frames) == steps == 500                                  # one frame per env step of the episode
    chart = np.asarray(frames[-1])[:, -100:]                           # Φ (green) is drawn beside the frame
    assert ((chart[..., 1] > 120) & (chart[..., 0] < 90) & (chart[..., 2] < 90)).any()
    # TensorBoard plays each video too: an animated GIF per video, at its evaluation's env step
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from common.cores.video import TB_EVERY, TB_TAG

    tb = EventAccumulator(str(run_dir / "tensorboard" / "videos"), size_guidance={"images": 0})
    tb.Reload()
    shown = tb.Images(TB_TAG)
    assert [im.step for im in shown] == list(range(1000, budget, 1000)) + [budget]
    from PIL import Image

    gif = Image.open(io.BytesIO(shown[-1].encoded_image_string))
    assert gif.format == "GIF" and 1 < gif.n_frames <= -(-steps // TB_EVERY)      # identical frames may merge

    ev = subprocess.run([sys.executable, "-m", "experiments.evaluate", str(run_dir)], cwd=ROOT, capture_output=True,
                        text=True, timeout=300)
    assert ev.returncode == 0, ev.stderr[-2000:]
    again = json.loads(ev.stdout)
    final = dict(_metric(run_dir / "metrics.csv", "eval/return_dense"))[budget]
    assert again["eval/return_dense"] == pytest.approx(final, rel=1e-6, abs=1e-6)   # the same episodes, the same policy
    assert again["eval/success_rate"] == dict(_metric(run_dir / "metrics.csv", "eval/success_rate"))[budget]
    assert f"{budget} env steps" in again["policy"]
    ev = subprocess.run([sys.executable, "-m", "experiments.evaluate", str(run_dir), "--episodes", "2", "--video",
                         "--checkpoint", "learner"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert ev.returncode == 0, ev.stderr[-2000:]
    out = json.loads(ev.stdout)
    assert out["episodes"] == 2 and Path(out["video"]).exists() and out["video_frames"] == len(frames)


def test_make_plot_on_the_run_draws_exactly_its_metrics(smoke_run):
    from experiments.run_plot import PANELS, plot_run

    run_dir, _, _ = smoke_run
    png, out = plot_run(run_dir)
    import pandas as pd

    drawn, rows = pd.read_csv(out), pd.read_csv(run_dir / "metrics.csv")
    wanted = {(s, m) for p in PANELS for s, m, _ in p.series}
    expect = rows[[(s, m) in wanted or ("*", m) in wanted for s, m in zip(rows["source"], rows["metric"])]]
    assert png.stat().st_size > 10_000 and len(drawn) == len(expect) > 50
    pd.testing.assert_frame_equal(drawn.reset_index(drop=True),      # the same rows, values to float precision
                                  expect[["env_step", "source", "metric", "value"]].reset_index(drop=True),
                                  check_exact=False, rtol=1e-12, check_dtype=False)
