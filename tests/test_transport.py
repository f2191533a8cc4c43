"""In-process Zenoh on loopback: typed pub/sub, rejections counted, newest weights, labeler round trip."""

import argparse
import threading
import time

import numpy as np
import pytest

from common.bus.transport import Bus, LatestWeights
from common.config import load_config
from common.protocol import keys
from common.protocol.messages import LabelReply, LabelRequest, Metrics, Weights, encode
from tests.conftest import wait_for

# Waits on Zenoh and timeouts more than it computes: `make test-fast` runs these modules on a worker of their
# own (xdist group "net"), beside the workers that compute, so the waits overlap the work.
pytestmark = pytest.mark.xdist_group("net")


def test_malformed_messages_are_counted_not_fatal(zenoh_router):
    a = Bus(zenoh_router, "t", "a")
    b = Bus(zenoh_router, "t", "b")
    try:
        got = []
        b.subscribe("pbrs/t/x", Metrics, got.append)
        time.sleep(0.3)
        good = Metrics(source="a", env_step=1, wall_time=0.0, values={"v": 1.0})
        a.session.put("pbrs/t/x", b"\x00garbage")
        a.session.put("pbrs/t/x", encode(Weights(kind="policy", version=1, tensors={})))   # wrong type
        a.publish("pbrs/t/x", good)
        assert wait_for(lambda: len(got) == 1 and b.rejected == 2)
        assert got[0] == good
        assert b.rejected == 2
    finally:
        a.close()
        b.close()


def test_latest_weights_keeps_newest_and_serves_late_joiners(zenoh_router):
    server = Bus(zenoh_router, "t", "learner")
    late = None
    try:
        newest = {"msg": None}
        server.serve_latest(keys.policy("t"), lambda: newest["msg"])
        for v in (1, 3, 2):  # out of order: 3 must win
            w = Weights(kind="policy", version=v, tensors={"w": np.full(2, v, np.float32)})
            if newest["msg"] is None or v > newest["msg"].version:
                newest["msg"] = w
        late = Bus(zenoh_router, "t", "actor")
        source = LatestWeights(late, keys.policy("t"), "policy")
        source.fetch()
        w = source.take_new()
        assert w is not None and w.version == 3 and float(w.tensors["w"][0]) == 3.0
        assert source.take_new() is None                  # nothing newer
        server.publish(keys.policy("t"), Weights(kind="policy", version=2, tensors={}))
        server.publish(keys.policy("t"), Weights(kind="policy", version=4, tensors={}))
        assert wait_for(lambda: source._latest.version == 4)
        assert source.take_new().version == 4
    finally:
        server.close()
        if late:
            late.close()


def test_liveliness_shows_services_come_and_go(zenoh_router):
    watcher = Bus(zenoh_router, "t", "launcher")
    events = []
    sub = watcher.session.liveliness().declare_subscriber(
        keys.all_alive("t"), lambda s: events.append((str(s.key_expr), str(s.kind))))
    try:
        other = Bus(zenoh_router, "t", "learner")
        assert wait_for(lambda: any(k.endswith("alive/learner/learner") and "PUT" in kind for k, kind in events))
        other.close()
        assert wait_for(lambda: any(k.endswith("alive/learner/learner") and "DELETE" in kind for k, kind in events))
    finally:
        del sub
        watcher.close()


def _start_labeler(labeler, cfg):
    """The labeler service in a thread of this process; set the returned event to stop it."""
    stop = threading.Event()
    thread = threading.Thread(target=labeler.main, args=(cfg, argparse.Namespace(), stop), daemon=True)
    thread.start()
    return stop, thread


def _label_request(n: int, size: int = 8) -> LabelRequest:
    rng = np.random.default_rng(1)
    t0 = rng.random((n, 2)).astype(np.float32)
    t1 = rng.random((n, 2)).astype(np.float32)
    imgs = np.zeros((n, size, size, 3), np.uint8)
    return LabelRequest(run="t", request_id="r1", task="button-press", goal="Press a button.",
                        images0=imgs, images1=imgs, truth0=t0, truth1=t1)


def test_labeler_service_answers_oracle_labels_and_rejects_garbage(zenoh_router):
    from services import labeler

    cfg = load_config("paper", overrides=[f"zenoh.connect={zenoh_router.connect}", "labeler.name=t",
                                          "run.follow_launcher=false"])
    stop, thread = _start_labeler(labeler, cfg)
    client = Bus(zenoh_router, "t", "potential_trainer")
    try:
        key = keys.labeler_queries("t")
        req = _label_request(50)
        reply = None
        for _ in range(50):
            reply = client.request(key, req, LabelReply, timeout_s=2.0)
            if reply is not None:
                break
            time.sleep(0.1)
        assert reply is not None and reply.request_id == "r1" and reply.backend == "oracle"
        # a = 1: smaller object-to-goal distance wins (all distances differ here)
        expected = [0 if a[0] < b[0] else 1 for a, b in zip(req.truth0, req.truth1)]
        assert reply.labels == expected
        # garbage gets an error reply (None here), and the labeler keeps serving
        assert client.request(key, Metrics(source="x", env_step=0, wall_time=0, values={}), LabelReply, 2.0) is None
        again = client.request(key, req, LabelReply, timeout_s=2.0)
        assert again is not None and again.labels == expected
    finally:
        stop.set()
        thread.join(5)
        client.close()


def test_one_labeler_serves_several_runs_at_once(zenoh_router):
    from services import labeler

    cfg = load_config("paper", overrides=[f"zenoh.connect={zenoh_router.connect}", "labeler.name=shared",
                                          "run.report_every_s=0.2", "run.follow_launcher=false"])
    stop, thread = _start_labeler(labeler, cfg)
    runs = ("seed-0", "seed-1", "window-open")
    clients = {run: Bus(zenoh_router, run, "potential_trainer") for run in runs}
    metrics = {run: [] for run in runs}
    for run, c in clients.items():
        c.subscribe(keys.metrics(run, "labeler"), Metrics, metrics[run].append)
    try:
        key = keys.labeler_queries("shared")
        assert wait_for(lambda: clients["seed-0"].request(key, _label_request(2), LabelReply, 1.0) is not None, 10)
        replies: dict[str, list] = {run: [] for run in runs}

        def ask(run: str, n: int) -> None:
            req = LabelRequest(**{**_label_request(n).__dict__, "run": run, "request_id": run})
            for _ in range(5):
                replies[run].append(clients[run].request(key, req, LabelReply, 5.0))

        threads = [threading.Thread(target=ask, args=(run, 10 + 5 * i)) for i, run in enumerate(runs)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        for i, run in enumerate(runs):
            assert all(r is not None and r.request_id == run and len(r.labels) == 10 + 5 * i for r in replies[run])
        # each run's own metrics namespace counts only its own pairs
        assert wait_for(lambda: all(m and m[-1].values.get("labeler/served", 0) >= 5 * (10 + 5 * i)
                                    for i, m in enumerate(metrics.values())), 10)
        served = {run: metrics[run][-1].values["labeler/served"] for run in runs}
        assert served["seed-1"] == 5 * 15 and served["window-open"] == 5 * 20, served
    finally:
        stop.set()
        thread.join(5)
        for c in clients.values():
            c.close()


def test_a_full_labeler_answers_busy_at_once_instead_of_queueing_without_bound(zenoh_router, monkeypatch):
    from services import labeler

    monkeypatch.setattr(labeler, "MAX_PENDING", 1)
    cfg = load_config("paper", overrides=[f"zenoh.connect={zenoh_router.connect}", "labeler.name=busy",
                                          "run.follow_launcher=false", "labeler.delay_s=0.6"])
    stop, thread = _start_labeler(labeler, cfg)
    client = Bus(zenoh_router, "t", "potential_trainer")
    try:
        key = keys.labeler_queries("busy")
        assert wait_for(lambda: client.request(key, _label_request(1), LabelReply, 5.0) is not None, 15)
        answers = []

        def ask():
            answers.append([r.ok is None and b"busy" in r.err.payload.to_bytes()
                            for r in client.session.get(key, payload=encode(_label_request(2)), timeout=10.0)])

        threads = [threading.Thread(target=ask) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(20)
        assert any(any(a) for a in answers), answers     # at least one was told "busy" ...
        assert any(a and not any(a) for a in answers), answers   # ... and the others were answered
    finally:
        stop.set()
        thread.join(5)
        client.close()
