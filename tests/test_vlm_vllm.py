"""`vllm` backend: engine/sampling arguments and prompt building without vLLM; a clear message when
vLLM is missing; the engine test itself skips (with that message) where vLLM or a GPU is absent."""

import numpy as np
import pytest

from common.config import LabelerSettings
from common.labeling import make_backend
from common.labeling.backend import PairBatch
from common.labeling.vlm.base import BackendUnavailable, Query
from common.labeling.vlm.prompts import PromptLibrary
from common.labeling.vlm.vllm_backend import (
    INSTALL_HINT,
    QWEN_IMAGE,
    build_inputs,
    engine_kwargs,
    placeholder_for,
    sampling_kwargs,
    vllm_missing_reason,
)

MISSING = vllm_missing_reason()


class ChatMLTokenizer:
    """Stands in for the model's tokenizer: ChatML like Qwen's and Ovis2's (string contents)."""

    def apply_chat_template(self, messages, tokenize=False, add_generation_prompt=False):
        assert tokenize is False
        text = "".join(f"<|im_start|>{m['role']}\n{m['content']}<|im_end|>\n" for m in messages)
        return text + ("<|im_start|>assistant\n" if add_generation_prompt else "")


def test_sampling_follows_the_papers_qwen3_vl_table():
    s = LabelerSettings(backend="vllm")
    assert sampling_kwargs(s) == dict(n=1, temperature=0.7, top_p=0.8, top_k=20, repetition_penalty=1.0,
                                      presence_penalty=1.5, max_tokens=16384)
    assert sampling_kwargs(LabelerSettings(backend="vllm", max_tokens=2048, top_k=0))["top_k"] == -1


def test_engine_takes_two_images_per_prompt_and_the_model_given():
    s = LabelerSettings(backend="vllm", model="/models/Ovis2-16B", trust_remote_code=True, max_model_len=20000)
    kw = engine_kwargs(s)
    assert kw["model"] == "/models/Ovis2-16B" and kw["trust_remote_code"] is True
    assert kw["limit_mm_per_prompt"] == {"image": 2} and kw["max_model_len"] == 20000
    assert kw["gpu_memory_utilization"] == 0.9 and kw["tensor_parallel_size"] == 1


def test_placeholders_by_model_type():
    assert placeholder_for("qwen3_vl") == QWEN_IMAGE == "<|vision_start|><|image_pad|><|vision_end|>"
    assert placeholder_for("qwen2_5_vl") == QWEN_IMAGE
    assert placeholder_for("ovis") == "<image>"
    assert placeholder_for("llava", "<image>") == "<image>"
    with pytest.raises(BackendUnavailable, match="labeler.image_placeholder"):
        placeholder_for("some_new_vlm")


@pytest.mark.parametrize("task,placeholder", [("microwave", QWEN_IMAGE), ("button-press", "<image>")])
def test_requests_put_both_images_in_place_in_the_chat_prompt(task, placeholder):
    pytest.importorskip("PIL", reason="vLLM takes PIL images (pillow comes with vLLM)")
    lib = PromptLibrary("auto")
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 255, (4, 20, 30, 3), dtype=np.uint8)
    goal = "Open the microwave door." if task == "microwave" else "Press a button."
    queries = [Query(lib.render(task, goal), imgs[0], imgs[1]), Query(lib.render(task, goal), imgs[2], imgs[3])]
    inputs = build_inputs(ChatMLTokenizer(), queries, placeholder)
    assert len(inputs) == 2
    for k, inp in enumerate(inputs):
        prompt = inp["prompt"]
        assert prompt.count(placeholder) == 2
        assert f"Image 1:\n{placeholder}\n\nImage 2:\n{placeholder}\n\n1. Describe" in prompt
        assert f"The goal is: {goal}. What is the difference" in prompt
        assert prompt.endswith("<|im_start|>assistant\n")
        assert prompt.startswith("<|im_start|>system\nYou are an intelligent") == (task == "microwave")
        a, b = inp["multi_modal_data"]["image"]
        assert np.array_equal(np.asarray(a), imgs[2 * k]) and np.array_equal(np.asarray(b), imgs[2 * k + 1])


def test_a_template_that_drops_an_image_is_refused():
    class Dropping(ChatMLTokenizer):
        def apply_chat_template(self, messages, **kw):
            return super().apply_chat_template(messages, **kw).replace("<image>", "", 1)

    lib = PromptLibrary("auto")
    img = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="1 image placeholders"):
        build_inputs(Dropping(), [Query(lib.render("button-press", "Press a button."), img, img)], "<image>")


@pytest.mark.skipif(MISSING is None, reason="vllm is installed here")
def test_missing_vllm_says_what_to_install():
    assert "pip install 'vlm-pbrs[vllm]'" in MISSING and INSTALL_HINT in MISSING
    with pytest.raises(BackendUnavailable, match=r"pip install 'vlm-pbrs\[vllm\]'"):
        make_backend(LabelerSettings(backend="vllm", cache_path=""))


@pytest.mark.skipif(MISSING is not None, reason=MISSING or "")
def test_vllm_engine_labels_a_pair():
    import torch

    if not torch.cuda.is_available():
        pytest.skip("the vllm backend needs a CUDA GPU")
    import os

    model = os.environ.get("PBRS_VLLM_TEST_MODEL")
    if not model:
        pytest.skip("set PBRS_VLLM_TEST_MODEL to a local model directory (e.g. Qwen3-VL-8B-Instruct)")
    be = make_backend(LabelerSettings(backend="vllm", model=model, max_tokens=1024, cache_path=""))
    rng = np.random.default_rng(0)
    b = PairBatch(goal=["Open the microwave door."] * 2, images0=rng.integers(0, 255, (2, 64, 64, 3), dtype=np.uint8),
                  images1=rng.integers(0, 255, (2, 64, 64, 3), dtype=np.uint8), truth0=np.zeros((2, 2)),
                  truth1=np.zeros((2, 2)), task=["microwave"] * 2, run=["r"] * 2)
    out = be.label(b)
    assert len(out.labels) == 2 and all(isinstance(a, str) and a for a in out.answers)
