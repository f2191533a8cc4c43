"""Faults: a service killed mid-run is restarted and the run goes on; no label is lost;
garbage on the run's keys is counted, never fatal; an extra actor joins a running run by name."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.bus.transport import zenoh_config
from common.config import ZenohSettings
from common.protocol import keys
from tests.conftest import free_port, wait_for
from tests.conftest import metric_values as _metric
from tests.conftest import run_pids as _pids

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.system




def _wait(pred, timeout):
    return wait_for(pred, timeout, every=0.5)


@pytest.mark.long
def test_killed_services_are_restarted_and_no_label_is_lost(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run = "faults"
    cmd = [sys.executable, "-m", "services.up", "--profile", "smoke", f"run.name={run}", f"run.runs_dir={tmp_path}",
           "run.steps=2500", f"zenoh.connect=[{endpoint}]", f"zenoh.router_listen=[{endpoint}]",
           "labeler.name=faults-test", "labeler.timeout_s=3", "actors.resend_after_s=3",
           "zenoh.auth=none"]      # the test sends garbage from a raw session
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    run_dir = tmp_path / run
    metrics = run_dir / "metrics.csv"
    garbage = joiner = None
    try:
        assert _wait(lambda: any(v >= 1 for v in _metric(metrics, "potential_trainer", "potential/version")), 300), \
            "no potential version before the faults"
        pids = _pids(run_dir)
        # garbage on the transitions key: counted by learner and trainer, never fatal
        garbage = zenoh.open(zenoh_config(ZenohSettings(connect=[endpoint])))
        for _ in range(3):
            garbage.put(keys.transitions(run, "intruder"), b"\x93garbage")
        os.kill(pids["labeler"], signal.SIGKILL)
        os.kill(pids["learner"], signal.SIGKILL)
        os.kill(pids["actor-1"], signal.SIGKILL)
        # one more actor joins the running run by name, as on another machine (deploy/join-actor.sh)
        joiner = subprocess.Popen([sys.executable, "-m", "services.actor", "--join", run, "--router", endpoint,
                                   "--index", "7", "--id", "actor-joined"], cwd=ROOT, env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        out, _ = proc.communicate(timeout=480)
    finally:
        if garbage is not None:
            garbage.close()
        if proc.poll() is None:
            proc.kill()
        if joiner is not None and proc.returncode != 0:
            joiner.kill()
    joined_out, _ = joiner.communicate(timeout=60)     # the run's stop reaches the joined actor too
    assert proc.returncode == 0, out[-4000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["reason"] == "budget reached", summary
    assert {"labeler", "learner", "actor-1"} <= set(summary["restarts"]), summary["restarts"]
    assert summary["messages_rejected"] >= 3
    # labels: every round on disk is complete, and the trainer's count is exactly what is on disk
    rounds = sorted((run_dir / "preferences").glob("round-*.npz"))
    sizes = [len(np.load(r)["labels"]) for r in rounds]
    assert sizes and all(n == 10 for n in sizes), sizes            # configs/smoke.yaml: M = 10
    assert max(_metric(metrics, "potential_trainer", "labels/count")) == sum(sizes)
    # the run kept learning after the faults: potential versions kept growing, and the
    # restarted learner relabelled with them
    versions = _metric(metrics, "potential_trainer", "potential/version")
    assert max(versions) >= 3
    assert max(_metric(metrics, "learner", "potential/relabelled_version")) >= 2
    # the joined actor took the run's config, stepped, and received policies
    assert joiner.returncode == 0, joined_out[-3000:]
    assert max(_metric(metrics, "actor-joined", "actors/policy_version")) >= 1, joined_out[-3000:]
