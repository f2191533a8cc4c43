"""The tiny experiment through the Slurm executor, on a real single-node Slurm this test starts:
the cells run as an array job, the labeler as its own job that serves them; a cell whose job gets
the time-limit warning (USR1, what ``--signal=B:USR1@<grace>`` sends before the limit) stops, requeues
itself and resumes from its checkpoints in the same sweep; and a cell whose job is scancel'd resumes
when the same command runs again."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from experiments.spec import load_spec
from tests.conftest import wait_for
from tests.slurm_cluster import single_node_slurm

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "configs" / "experiments" / "tiny.yaml"
pytestmark = pytest.mark.system


def _runner(cluster, runs, spec):
    return subprocess.Popen([sys.executable, "-m", "experiments.run", str(spec), "--executor", "slurm",
                             "--runs-dir", str(runs), "--every", "10", "--no-report"],
                            cwd=ROOT, env=dict(cluster.env, MUJOCO_GL="egl"), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _info(folder):
    return json.loads((folder / "cell.json").read_text())


@pytest.mark.long
def test_tiny_experiment_on_slurm_scancel_and_resume(tmp_path):
    runs = tmp_path / "runs"
    exp = runs / "tiny"
    # the tiny spec, with a labeler slow enough (sync schedule: collection waits at each round) that
    # a vlm-pbrs cell is caught mid-run, after its first checkpoint
    raw = yaml.safe_load(TINY.read_text())
    raw["labeler"] = {**raw["labeler"], "delay_s": 4.0}
    spec = tmp_path / "tiny.yaml"
    spec.write_text(yaml.safe_dump(raw))
    folders = [exp / c.path for c in load_spec(spec).cells()]
    pbrs = [f for f in folders if "vlm-pbrs" in str(f)]
    with single_node_slurm(tmp_path / "slurm") as cluster:
        first = _runner(cluster, runs, spec)
        # a vlm-pbrs cell with a checkpoint: cancel its job, mid-run
        def midway():
            return [f for f in pbrs if (f / "checkpoints" / "learner.pt").exists() and not (f / "summary.json").exists()]

        ok = wait_for(lambda: bool(midway()), 400)
        assert ok, first.communicate(timeout=60)[0][-3000:] if first.poll() is not None else "no checkpoint in time"
        victim = midway()[0]
        attempt = _info(victim)["attempts"][-1]
        cluster.run("scancel", f"{attempt['slurm_array_job_id']}_{attempt['slurm_array_task_id']}")
        # the other vlm-pbrs cell (the two run at once: parallel 2) gets the time-limit warning instead
        ok = wait_for(lambda: any(f != victim for f in midway()), 200)
        assert ok, "the second vlm-pbrs cell was not caught mid-run"
        warned = next(f for f in midway() if f != victim)
        attempt = _info(warned)["attempts"][-1]
        cluster.run("scancel", "--signal=USR1", "--batch",
                    f"{attempt['slurm_array_job_id']}_{attempt['slurm_array_task_id']}")
        out1, _ = first.communicate(timeout=600)
        assert first.returncode == 1, out1[-3000:]               # a cell is not done: the run says so
        assert "not done" in out1 and str(victim.relative_to(exp)) in out1
        second = _runner(cluster, runs, spec)
        out2, _ = second.communicate(timeout=600)
        assert second.returncode == 0, out2[-3000:]
        assert wait_for(lambda: not cluster.jobs(), 60), cluster.jobs()     # the labeler job was stopped at the end
    for f in folders:
        s = json.loads((f / "summary.json").read_text())
        assert s["status"] == "ok" and s["env_steps"] == 600, (f, s)
        attempts = _info(f)["attempts"]
        assert all(a.get("slurm_job_id") for a in attempts), attempts        # every attempt ran under Slurm
    warned_attempts = _info(warned)["attempts"]     # requeued by its own trap, resumed in the first sweep
    assert len(warned_attempts) == 2, warned_attempts
    assert warned_attempts[0]["exit_code"] != 0 and warned_attempts[1]["exit_code"] == 0, warned_attempts
    assert warned_attempts[0]["slurm_job_id"] == warned_attempts[1]["slurm_job_id"]      # requeued: the same job
    assert warned_attempts[1].get("slurm_restart_count") == "1", warned_attempts
    assert "resumed from" in (warned / "logs" / "learner.log").read_text()
    victim_attempts = _info(victim)["attempts"]
    assert len(victim_attempts) == 2 and victim_attempts[0]["slurm_job_id"] != victim_attempts[1]["slurm_job_id"]
    assert "resumed from" in (victim / "logs" / "learner.log").read_text()
    others = [f for f in folders if f not in (victim, warned)]
    assert all(len(_info(f)["attempts"]) == 1 for f in others)            # finished cells are not run again
    for f in pbrs:          # the labeler job served the cell jobs: no labeler of their own, labels all the same
        assert _info(f)["shared_labeler"] and not (f / "logs" / "labeler.log").exists()
        assert json.loads((f / "summary.json").read_text())["labels"] > 0
    labeler_out = "".join(p.read_text() for p in (exp / "slurm").glob("labeler-*.out"))
    assert "answering on pbrs/labeler/tiny-labeler/pairs" in labeler_out
