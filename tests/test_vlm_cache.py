"""The label cache in front of a VLM backend, and the labeler service's handling of VLM batches."""

import sqlite3
import threading

import numpy as np
import pytest

from common.config import LabelerSettings, load_config
from common.labeling.backend import PairBatch
from common.labeling.vlm.base import Answer, VLMBackend
from common.labeling.vlm.cache import CachedBackend, LabelCache
from common.labeling.vlm.stats import LabelerStats
from common.protocol.messages import LabelReply, LabelRequest, MessageRejected, decode, encode


class Scripted(VLMBackend):
    """A VLM backend that answers from a script and counts what reaches it."""

    name = "scripted"

    def __init__(self, settings, answer=lambda q: "Image 2 is better, the answer is 1."):
        super().__init__(settings)
        self.answer = answer
        self.seen: list = []

    def generate(self, queries):
        self.seen.extend(queries)
        out = []
        for q in queries:
            a = self.answer(q)
            out.append(a if isinstance(a, Answer) else Answer(a))
        return out


def settings(**kw):
    return LabelerSettings(backend="openai", base_url=kw.pop("base_url", "http://vlm:8000/v1"), model=kw.pop("model", "m1"), **kw)


def pairs(n, seed=0, goal="Open a drawer.", task="drawer-open"):
    rng = np.random.default_rng(seed)
    return PairBatch(goal=[goal] * n, images0=rng.integers(0, 255, (n, 8, 8, 3), dtype=np.uint8),
                     images1=rng.integers(0, 255, (n, 8, 8, 3), dtype=np.uint8),
                     truth0=np.zeros((n, 2), np.float32), truth1=np.ones((n, 2), np.float32),
                     task=[task] * n, run=["r"] * n)


def test_repeated_query_does_not_reach_the_backend(tmp_path):
    inner = Scripted(settings())
    be = CachedBackend(inner, LabelCache(tmp_path / "c.sqlite"))
    b = pairs(3)
    first = be.label(b)
    assert len(inner.seen) == 3 and first.labels == [1, 1, 1] and first.cached == [False] * 3
    again = be.label(b)
    assert len(inner.seen) == 3 and again.cached == [True] * 3
    assert again.labels == first.labels and again.answers == first.answers


def test_cache_survives_a_restart_and_keeps_the_full_answer(tmp_path):
    path = tmp_path / "c.sqlite"
    b = pairs(2)
    be = CachedBackend(Scripted(settings()), LabelCache(path))
    be.label(b)
    be.close()
    inner2 = Scripted(settings(), answer=lambda q: pytest.fail("a cached pair reached the backend"))
    out = CachedBackend(inner2, LabelCache(path)).label(b)
    assert inner2.seen == [] and out.labels == [1, 1] and out.cached == [True, True]
    rows = sqlite3.connect(path).execute("SELECT label, answer, goal, model, task FROM labels").fetchall()
    assert len(rows) == 2
    assert rows[0] == (1, "Image 2 is better, the answer is 1.", "Open a drawer.", "m1", "drawer-open")
    prompts = sqlite3.connect(path).execute("SELECT name, user FROM prompts").fetchall()
    assert prompts[0][0] == "metaworld" and "{image1}" in prompts[0][1]


def test_key_is_images_in_order_goal_prompt_and_model(tmp_path):
    cache = LabelCache(tmp_path / "c.sqlite")
    b = pairs(1)
    inner = Scripted(settings())
    CachedBackend(inner, cache).label(b)
    swapped = PairBatch(goal=b.goal, images0=b.images1, images1=b.images0, truth0=b.truth0, truth1=b.truth1,
                        task=b.task, run=b.run)
    CachedBackend(inner, cache).label(swapped)                             # order
    CachedBackend(inner, cache).label(pairs(1, goal="Open a door with a revolving joint."))  # goal
    CachedBackend(inner, cache).label(pairs(1, task="microwave"))          # prompt (kitchen template)
    CachedBackend(Scripted(settings(model="m2")), cache).label(b)          # model (its own counter)
    assert len(inner.seen) == 4
    CachedBackend(inner, cache).label(pairs(1, task="window-open"))       # same template, same goal: cached
    assert len(inner.seen) == 4
    assert len(cache) == 5


def test_duplicates_in_one_batch_are_asked_once(tmp_path):
    inner = Scripted(settings())
    b = pairs(1)
    dup = PairBatch(goal=b.goal * 3, images0=np.repeat(b.images0, 3, 0), images1=np.repeat(b.images1, 3, 0),
                    truth0=np.zeros((3, 2)), truth1=np.zeros((3, 2)), task=b.task * 3, run=["a", "b", "c"])
    out = CachedBackend(inner, LabelCache("")).label(dup)
    assert len(inner.seen) == 1 and out.labels == [1, 1, 1] and out.cached == [False, True, True]


def test_no_label_answers_are_cached_failures_are_not(tmp_path):
    def answer(q):
        return Answer(None, error="HTTP 500") if q.image1[0, 0, 0] % 2 else "I am not sure."

    inner = Scripted(settings(), answer=answer)
    be = CachedBackend(inner, LabelCache(tmp_path / "c.sqlite"))
    b = pairs(6, seed=4)
    odd = [bool(b.images0[i, 0, 0, 0] % 2) for i in range(6)]
    assert any(odd) and not all(odd)
    out = be.label(b)
    assert out.failed == odd and out.parsed == [False] * 6 and out.labels == [-1] * 6
    n = len(inner.seen)
    again = be.label(b)
    assert len(inner.seen) == n + sum(odd)                # only the failed ones are asked again
    assert again.cached == [not o for o in odd]


def test_labeler_blinds_the_truth_and_fills_task_and_run():
    from common.cores.labeler import LabelerCore

    got = {}

    class Spy:
        name, uses_truth = "spy", False

        def label(self, batch):
            got["batch"] = batch
            from common.labeling.backend import Labels

            n = len(batch.goal)
            return Labels([0] * n, ["the answer is 0"] * n, parsed=[True] * n, cached=[False] * n, failed=[False] * n)

    def req(run, task, n):
        rng = np.random.default_rng(0)
        img = rng.integers(0, 255, (n, 4, 4, 3), dtype=np.uint8)
        return LabelRequest(run=run, request_id=run, task=task, goal="g", images0=img, images1=img,
                            truth0=np.full((n, 2), 0.1, np.float32), truth1=np.full((n, 2), 0.9, np.float32))

    core = LabelerCore(Spy())
    r1, r2 = core.answer([req("a", "button-press", 2), req("b", "microwave", 1)], [0.0, 0.0])
    b = got["batch"]
    assert np.isnan(b.truth0).all() and np.isnan(b.truth1).all()      # the VLM never sees the state
    assert b.task == ["button-press", "button-press", "microwave"] and b.run == ["a", "a", "b"]
    r1 = decode(encode(r1), LabelReply)
    assert r1.labels == [0, 0] and r1.parsed == [True, True] and r1.answers == ["the answer is 0"] * 2
    assert r2.request_id == "b" and r2.labels == [0]
    snap = core.stats.snapshot("a")
    assert snap["labeler/truth_agreement"] == 1.0          # computed outside the backend
    assert snap["labeler/served"] == 2
    with pytest.raises(MessageRejected, match="empty goal"):
        core.admit(req("a", "button-press", 1).model_copy(update={"goal": " "}))
    with pytest.raises(MessageRejected, match="run"):
        core.admit(req("a/b", "button-press", 1))


def test_stats_distribution_order_bias_and_failures():
    s = LabelerStats()
    s.record("r", [1, 1, 1, 0, -1, -1], [True, True, True, True, True, False], [False, True, False, False, False, False],
             [False, False, False, False, False, True], [1, 0, None, 0, 1, 0], latency_s=2.0)
    s.record("r", [1], [True], [False], [False], [1], latency_s=4.0)
    m = s.snapshot("r", now=None)
    assert m["labeler/served"] == 7
    assert m["labeler/image2_fraction"] == pytest.approx(4 / 7) and m["labeler/image1_fraction"] == pytest.approx(1 / 7)
    assert m["labeler/no_preference_fraction"] == pytest.approx(1 / 7)
    assert m["labeler/no_label_fraction"] == pytest.approx(1 / 7)
    assert m["labeler/parse_failures"] == 1 and m["labeler/backend_errors"] == 1 and m["labeler/cache_hits"] == 1
    assert m["labeler/order_bias"] == pytest.approx(2 * 4 / 5 - 1)
    assert m["labeler/truth_agreement"] == pytest.approx(3 / 4)     # (1,1) (1,0) (0,0) (1,1)
    assert m["labeler/latency_max_s"] == 4.0 and m["labeler/latency_mean_s"] == 3.0
    assert "labeler/latency_mean_s" not in s.snapshot("r")           # a new window


def test_external_labeler_idles_until_stopped():
    from services import labeler

    cfg = load_config("paper", overrides=["labeler.external=true", "zenoh.connect=[tcp/127.0.0.1:1]"])
    assert cfg.labeler.timeout_s == 900.0
    stop = threading.Event()
    t = threading.Thread(target=labeler.main, args=(cfg, None, stop), daemon=True)
    t.start()
    t.join(0.3)
    assert t.is_alive()
    stop.set()
    t.join(2)
    assert not t.is_alive()
