"""Algorithm 1's schedule across processes: label rounds at exactly b_n = initial + n·K under
`sync` whatever the labeler's speed (collection pauses until the buffer is relabelled), the drift
of `async`, a trainer that keeps filling 𝓘 while a round waits, and bounded queues."""

import csv
import json
import os
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest

from common.algo.schedule import first_round, round_step, rounds_in_run
from common.bus.transport import Bus
from common.protocol.messages import Metrics
from tests.conftest import free_port, wait_for

ROOT = Path(__file__).resolve().parent.parent


def test_round_steps_follow_algorithm_1():
    assert [round_step(n, 400, 300) for n in range(4)] == [400, 700, 1000, 1300]
    assert first_round(0, 300) == 300                       # no exploration: nothing to label at step 0
    assert rounds_in_run(1300, 400, 300, 20_000, 20) == 3    # b_n < T: 400, 700, 1000
    assert rounds_in_run(1301, 400, 300, 20_000, 20) == 4
    assert rounds_in_run(400, 400, 300, 20_000, 20) == 0
    assert rounds_in_run(10**6, 10_000, 4000, 20_000, 20) == 248   # the paper: ⌈990k / 4k⌉ rounds ...
    assert rounds_in_run(10**6, 10_000, 4000, 2_000, 20) == 100    # ... unless N / M runs out first


def test_a_full_queue_drops_and_counts_instead_of_blocking_zenoh(zenoh_router):
    pub, sub = Bus(zenoh_router, "q", "a"), Bus(zenoh_router, "q", "b")
    try:
        q = sub.subscribe_queue("pbrs/q/flood", Metrics, maxsize=5)
        time.sleep(0.3)
        for i in range(100):
            pub.publish("pbrs/q/flood", Metrics(source="a", env_step=i, wall_time=0.0, values={}), block=True)
        assert wait_for(lambda: q.qsize() + sub.dropped == 100)
        assert q.qsize() == 5 and sub.dropped == 95
    finally:
        pub.close()
        sub.close()


def _run(tmp_path, name, *overrides):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "services.up", "--profile", "smoke", f"run.name={name}", f"run.runs_dir={tmp_path}",
           f"zenoh.connect=[{endpoint}]", f"zenoh.router_listen=[{endpoint}]", f"labeler.name={name}",
           "run.steps=1300", *overrides]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env=dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl")))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rows = defaultdict(list)
    with open(tmp_path / name / "metrics.csv") as f:
        for r in csv.DictReader(f):
            rows[(r["source"], r["metric"])].append((int(r["env_step"]), float(r["value"])))
    return rows, json.loads((tmp_path / name / "summary.json").read_text())


@pytest.mark.system
@pytest.mark.long
def test_sync_rounds_at_exactly_the_boundaries_with_a_slow_labeler_and_async_drifts(tmp_path):
    # configs/smoke.yaml: initial exploration 400, K = 300; T = 1300 → rounds at 400, 700, 1000
    initial, k, steps = 400, 300, 1300
    expected = [round_step(n, initial, k) for n in range(rounds_in_run(steps, initial, k, 20_000, 10))]
    assert expected == [400, 700, 1000]
    rows, s = _run(tmp_path, "sync", "labeler.delay_s=2")
    rounds = [int(v) for _, v in rows[("potential_trainer", "labels/round_env_step")]]
    assert rounds == expected, rounds
    assert s["potential_version"] == len(expected)
    # no transition past b_n was taken before version n + 1 was relabelled over the whole buffer
    for env_step, version in rows[("learner", "potential/relabelled_version")]:
        assert env_step <= round_step(int(version) - 1, initial, k), (env_step, version)
    waited = max(v for _, v in rows[("learner", "learner/gate_wait_s")])
    assert waited >= 2.0 * len(expected) * 0.9      # each round's 2 s labeler delay held collection

    rows, s = _run(tmp_path, "async", "labeler.delay_s=2", "potential.schedule=async")
    drifted = [int(v) for _, v in rows[("potential_trainer", "labels/round_env_step")]]
    assert drifted and drifted[0] >= initial         # (async: whenever the trainer sees the clock pass it)
    assert len(drifted) < len(expected) or any(a > b for a, b in zip(drifted, expected)), drifted
    print(f"sync rounds at {rounds} (collection held {waited:.1f}s); async rounds at {drifted}")


@pytest.mark.system
@pytest.mark.long
def test_the_trainer_keeps_filling_its_reservoir_while_a_round_waits(tmp_path):
    rows, _ = _run(tmp_path, "slow", "labeler.delay_s=10", "potential.schedule=async", "run.steps=6000")
    pending = [(t, v) for t, v in rows[("potential_trainer", "labels/round_pending")]]
    seen = [v for _, v in rows[("potential_trainer", "potential/images_seen")]]
    during = [s for (_, p), s in zip(pending, seen) if p == 1.0]
    assert len(during) >= 2, (pending, seen)
    assert during[-1] > during[0], during           # 𝓘 grew while the labels were outstanding
