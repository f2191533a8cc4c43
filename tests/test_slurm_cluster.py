"""The single-node Slurm of tests/slurm_cluster.py: it comes up, runs arrays, cancels, requeues,
fakes GPUs, and leaves nothing running.  Real slurmctld/slurmd/munged; no skipping (the helper
installs Slurm with apt when it is missing and we are root, and fails otherwise)."""

import os
import time
from pathlib import Path

import pytest

from tests.conftest import wait_for
from tests.slurm_cluster import _leftovers, single_node_slurm

pytestmark = [pytest.mark.system, pytest.mark.timeout(180)]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    with single_node_slurm(tmp_path_factory.mktemp("slurm")) as c:
        yield c


def _state(cluster, job_id: str) -> str | None:
    return next((r.state for r in cluster.jobs() if r.job_id == job_id), None)


def _pid_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    stat = Path(f"/proc/{pid}/stat").read_text()
    return stat[stat.rindex(")") + 2] == "Z"  # a zombie no one has reaped yet is gone too


def test_cluster_comes_up(cluster):
    assert cluster.node_state() == "idle"
    assert cluster.conf.is_file() and cluster.env["SLURM_CONF"] == str(cluster.conf)
    parts = cluster.run("sinfo", "--noheader", "--format=%P %a %l").stdout.split()
    assert parts == [f"{cluster.partition}*", "up", "infinite"]


def test_array_job_runs_every_task(cluster, tmp_path):
    job = cluster.submit(
        "--array=0-2", f"--output={tmp_path}/%A_%a.out",
        "--wrap", f"echo $SLURM_JOB_ID $SLURM_ARRAY_TASK_ID $SLURM_ARRAY_JOB_ID > {tmp_path}/task.$SLURM_ARRAY_TASK_ID",
    )  # fmt: skip
    rows = cluster.jobs()  # the array shows one row per task, under the id sbatch printed
    assert {r.array_task_id for r in rows if r.job_id == job} <= {"0", "1", "2"}
    cluster.wait_for_jobs([job], timeout=30)
    lines = {p.name: p.read_text().split() for p in tmp_path.glob("task.*")}
    assert sorted(lines) == ["task.0", "task.1", "task.2"]
    for name, (own_id, task, array_id) in lines.items():
        assert name == f"task.{task}" and array_id == job
    assert len({w[0] for w in lines.values()}) == 3  # each task has its own job id


def test_scancel_removes_a_running_job(cluster, tmp_path):
    pid_file = tmp_path / "pid"
    job = cluster.submit(f"--output={tmp_path}/out", "--wrap", f"echo $$ > {pid_file}; exec sleep 300")
    assert wait_for(lambda: pid_file.exists() and _state(cluster, job) == "RUNNING", timeout=20)
    pid = int(pid_file.read_text())
    t = time.monotonic()
    cluster.run("scancel", job)
    cluster.wait_for_jobs([job], timeout=20)
    assert time.monotonic() - t < 15
    assert wait_for(lambda: _pid_gone(pid), timeout=5), "the cancelled job's process is still running"
    assert cluster.node_state() == "idle"


def test_requeue_runs_a_running_job_again(cluster, tmp_path):
    # A requeued job may start again only once its job credential has expired: AuthInfo's
    # cred_expire (Slurm's default 120 s; the helper sets 10 s, Slurm's floor is 5 s).
    runs = tmp_path / "runs"
    job = cluster.submit(
        "--requeue", f"--output={tmp_path}/out", "--open-mode=append",
        "--wrap", f"echo $SLURM_JOB_ID ${{SLURM_RESTART_COUNT:-0}} >> {runs}; exec sleep 300",
    )  # fmt: skip
    assert wait_for(lambda: runs.exists() and _state(cluster, job) == "RUNNING", timeout=20)
    cluster.run("scontrol", "requeue", job)
    assert wait_for(lambda: len(runs.read_text().splitlines()) >= 2, timeout=45, every=0.25), cluster.logs()
    assert runs.read_text().splitlines() == [f"{job} 0", f"{job} 1"]
    cluster.run("scancel", job)
    cluster.wait_for_jobs([job], timeout=20)


def test_a_gpu_request_is_rejected_when_the_cluster_has_no_gpus(cluster):
    res = cluster.run("sbatch", "--gres=gpu:1", "--wrap", "true", check=False)
    assert res.returncode != 0 and "Invalid generic resource" in res.stderr


def test_fake_gpus_are_scheduled_and_exhausted(tmp_path):
    with single_node_slurm(tmp_path / "gpu-slurm", gpus=1) as c:
        first = c.submit("--gres=gpu:1", f"--output={tmp_path}/1.out", "--wrap", f"env > {tmp_path}/env; exec sleep 300")
        assert wait_for(lambda: (tmp_path / "env").exists() and _state(c, first) == "RUNNING", timeout=20)
        env = dict(ln.split("=", 1) for ln in (tmp_path / "env").read_text().splitlines() if "=" in ln)
        assert env.get("CUDA_VISIBLE_DEVICES") == "0" and env.get("SLURM_GPUS_ON_NODE") == "1"
        second = c.submit("--gres=gpu:1", f"--output={tmp_path}/2.out", "--wrap", "true")
        time.sleep(2)  # the only GPU is taken: the second job waits
        assert _state(c, second) == "PENDING"
        res = c.run("sbatch", "--gres=gpu:2", "--wrap", "true", check=False)
        assert res.returncode != 0 and "Requested node configuration is not available" in res.stderr
        c.run("scancel", first)
        c.wait_for_jobs([first, second], timeout=30)  # the second ran once the GPU was free


def test_teardown_leaves_no_daemon_and_no_job_running(tmp_path):
    pid_file = tmp_path / "pid"
    with single_node_slurm(tmp_path / "slurm") as c:
        job = c.submit(f"--output={tmp_path}/out", "--wrap", f"echo $$ > {pid_file}; exec sleep 300")
        assert wait_for(lambda: pid_file.exists() and _state(c, job) == "RUNNING", timeout=20)
        procs = dict(c.procs)
    assert all(p.poll() is not None for p in procs.values()), "a Slurm daemon outlived the context manager"
    assert wait_for(lambda: _pid_gone(int(pid_file.read_text())), timeout=5), "the job outlived the cluster"
    assert _leftovers(c.conf) == []
