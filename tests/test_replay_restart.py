"""A learner killed with SIGKILL mid-run (disk-backed replay): the restarted learner reopens its
replay with at least every transition it had acknowledged and trains on them."""

import csv
import json
import math
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from common.protocol import keys
from common.protocol.messages import Credit, decode
from tests.conftest import free_port, raw_client, wait_for
from tests.conftest import metric_values as _metric
from tests.conftest import run_pids as _pids

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.system


@pytest.mark.long          # ~70 s: a run whose learner is killed and resumed (make test-long)
def test_sigkilled_learner_resumes_with_every_acknowledged_transition(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run, chunk_steps = "replay-restart", 25                     # configs/smoke.yaml: actors.chunk_steps
    cmd = [sys.executable, "-m", "services.up", "--profile", "smoke", f"run.name={run}", f"run.runs_dir={tmp_path}",
           "run.steps=2000", "sac.replay_storage=disk", "sac.replay_capacity=4000",   # no wrap: size ≥ acked is exact
           f"zenoh.connect=[{endpoint}]", f"zenoh.router_listen=[{endpoint}]", "labeler.name=replay-restart-test",
           "actors.resend_after_s=3", "zenoh.auth=none"]            # the test listens with a raw session
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    run_dir = tmp_path / run
    metrics = run_dir / "metrics.csv"
    acked: dict[str, dict[str, int]] = {}            # learner incarnation -> its newest acknowledgements
    lock = threading.Lock()

    def on_credit(sample):
        c = decode(sample.payload.to_bytes(), Credit)
        with lock:
            mine = acked.setdefault(c.incarnation, {})
            for stream, seq in c.acked.items():
                mine[stream] = max(mine.get(stream, -1), seq)

    def acked_steps() -> int:
        with lock:
            return max((sum(s + 1 for s in a.values()) * chunk_steps for a in acked.values()), default=0)

    listener = None
    try:
        assert wait_for(lambda: (run_dir / "pids").exists(), 60, every=0.5)
        listener = raw_client(endpoint, timeout_ms=10_000)
        sub = listener.declare_subscriber(keys.credit(run), on_credit)
        # past the initial exploration (400), with updates and at least one relabel behind it
        assert wait_for(lambda: acked_steps() >= 800 and any(
            v >= 1 for v in _metric(metrics, "learner", "potential/relabelled_version")), 300, every=0.5), \
            "the learner acknowledged too little before the kill"
        os.kill(_pids(run_dir)["learner"], signal.SIGKILL)
        acked_before = acked_steps()
        out, _ = proc.communicate(timeout=480)
        sub.undeclare()
    finally:
        if listener is not None:
            listener.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out[-4000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["reason"] == "budget reached" and "learner" in summary["restarts"], summary
    # ended ok: the replay's files are gone (sac.keep_replay=false), and the summary says so
    assert summary["replay"].startswith("deleted") and not (run_dir / "replay").exists(), summary["replay"]
    restored = [v for v in _metric(metrics, "learner", "replay/restored") if v > 0]
    assert restored and restored[0] >= acked_before, (restored[:1], acked_before)
    # the restarted learner trains on transitions from before the kill (episode ids it reopened)
    shares = [v for v in _metric(metrics, "learner", "replay/sampled_restored") if not math.isnan(v)]
    assert shares and max(shares) > 0, shares
    # the replay ratio held across the kill (the updates lost with the process were owed again), and the
    # evaluation curve went on at every step: configs/smoke.yaml's 400 exploration steps, 0.5 updates per step
    assert max(_metric(metrics, "learner", "learner/updates")) >= 0.5 * (2000 - 400) - 1
    with open(metrics) as f:
        evaluated = {int(r["env_step"]) for r in csv.DictReader(f)
                     if r["source"] == "evaluator" and r["metric"] == "eval/return_discounted"}
    assert evaluated >= {500, 1000, 1500, 2000}, evaluated
    sizes = _metric(metrics, "learner", "replay/size")
    assert max(sizes) >= 2000 * 0.9, sizes[-3:]
    assert "replay reopened" in (run_dir / "logs" / "learner.log").read_text(errors="replace")
    print(f"acknowledged before the kill: {acked_before}; reopened: {restored[0]:.0f}; "
          f"sampled from before it: {shares[:3]} …; final size {max(sizes):.0f}")
