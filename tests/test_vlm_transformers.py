"""`transformers` backend on a tiny randomly initialised Qwen3-VL, built here from a config with a
locally built tokenizer (no downloads): the real processor, the real `generate`."""

import argparse
import threading
import time

import numpy as np
import pytest

pytest.importorskip("transformers", reason="the transformers backend needs: pip install 'vlm-pbrs[transformers]'")
pytest.importorskip("PIL", reason="the transformers backend needs pillow")

from common.bus.transport import Bus  # noqa: E402
from common.config import LabelerSettings, load_config  # noqa: E402
from common.labeling.backend import PairBatch  # noqa: E402
from common.labeling.vlm.base import Query  # noqa: E402
from common.protocol import keys  # noqa: E402
from common.protocol.messages import LabelReply, LabelRequest, Metrics  # noqa: E402
from testing.tiny_model import build_tiny_qwen3_vl  # noqa: E402


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    return build_tiny_qwen3_vl(tmp_path_factory.mktemp("tiny-qwen3-vl"))


def pairs(n, task="microwave", goal="Open the microwave door.", size=48):
    rng = np.random.default_rng(0)
    return PairBatch(goal=[goal] * n, images0=rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8),
                     images1=rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8),
                     truth0=np.zeros((n, 2)), truth1=np.zeros((n, 2)), task=[task] * n, run=["r"] * n)


@pytest.mark.slow
def test_two_images_and_the_prompt_go_through_the_real_processor_and_generate(tiny_model):
    from common.labeling.vlm.transformers_backend import TransformersBackend

    path, ids = tiny_model
    be = TransformersBackend(LabelerSettings(backend="transformers", model=str(path), device="cpu", max_tokens=12,
                                             generate_batch=2, cache_path=""))
    b = pairs(3)
    inputs = be.build_inputs([Query(be.prompt_for(b, i), b.images0[i], b.images1[i]) for i in range(3)])
    assert inputs["image_grid_thw"].shape[0] == 6                       # two images per pair
    text = be.processor.tokenizer.decode(inputs["input_ids"][0], skip_special_tokens=False)
    assert text.count("<|vision_start|>") == 2
    assert text.index("<|im_start|>system\nYou are an intelligent") < text.index("Image 1:\n<|vision_start|>")
    assert text.index("Image 1:\n<|vision_start|>") < text.index("Image 2:\n<|vision_start|>")
    assert "The goal is: Open the microwave door.. What is the difference" in text
    assert text.endswith("<|im_start|>assistant\n")
    n_img_tokens = int((inputs["input_ids"][0] == ids["<|image_pad|>"]).sum())
    assert n_img_tokens == int(inputs["image_grid_thw"][:2].prod(-1).sum()) // 4   # merge 2×2

    out = be.label(b)                          # random weights: random text, no label, no crash
    assert len(out.labels) == 3 and len(out.answers) == 3
    assert out.labels == [-1, -1, -1] and out.parsed == [False] * 3 and out.failed == [False] * 3
    assert all(isinstance(a, str) for a in out.answers)


@pytest.mark.slow
def test_service_counts_the_random_models_answers_as_no_label(tiny_model, zenoh_router):
    from services import labeler

    path, _ = tiny_model
    cfg = load_config("paper", overrides=[
        f"zenoh.connect={zenoh_router.connect}", "labeler.name=tiny", "labeler.backend=transformers",
        f"labeler.model={path}", "labeler.device=cpu", "labeler.max_tokens=8", "labeler.cache_path=",
        "run.report_every_s=0.2", "run.follow_launcher=false"])
    stop = threading.Event()
    thread = threading.Thread(target=labeler.main, args=(cfg, argparse.Namespace(), stop), daemon=True)
    thread.start()
    client = Bus(zenoh_router, "tiny-run", "potential_trainer")
    metrics = []
    client.subscribe(keys.metrics("tiny-run", "labeler"), Metrics, metrics.append)
    try:
        b = pairs(2, task="button-press", goal="Press a button.", size=32)
        req = LabelRequest(run="tiny-run", request_id="t1", task="button-press", goal="Press a button.",
                           images0=b.images0, images1=b.images1, truth0=np.zeros((2, 2), np.float32),
                           truth1=np.ones((2, 2), np.float32))
        reply = None
        deadline = time.monotonic() + 60
        while reply is None and time.monotonic() < deadline and thread.is_alive():
            reply = client.request(keys.labeler_queries("tiny"), req, LabelReply, timeout_s=30.0)
            if reply is None:
                time.sleep(0.2)          # the labeler is still loading the model
        assert reply is not None and reply.backend == "transformers"
        assert reply.labels == [-1, -1] and reply.parsed == [False, False] and len(reply.answers) == 2
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not any(m.values.get("labeler/served") == 2 for m in metrics):
            time.sleep(0.05)
        last = [m.values for m in metrics if m.values.get("labeler/served") == 2][-1]
        assert last["labeler/parse_failures"] == 2 and last["labeler/no_label_fraction"] == 1.0
        assert last["labeler/no_preference_fraction"] == 0.0           # "no label" is not −1
    finally:
        stop.set()
        thread.join(10)
        client.close()


def test_presence_penalty_lowers_only_tokens_already_generated():
    import torch

    from common.labeling.vlm.transformers_backend import _presence_penalty

    proc = _presence_penalty(prompt_len=2, penalty=1.5)
    ids = torch.tensor([[5, 6, 7, 7]])          # prompt 5 6, generated 7 7
    scores = torch.zeros(1, 10)
    out = proc(ids, scores)
    assert out[0, 7] == -1.5 and out[0, 5] == 0 and out[0, 6] == 0 and (out[0, [0, 1, 8, 9]] == 0).all()
