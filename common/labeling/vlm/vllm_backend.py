"""``vllm`` backend: the in-process vLLM engine on a GPU (the paper's setup).

One ``LLM`` per labeler process; every pending pair, from every run using this labeler, goes to
``LLM.generate`` in one call, so the engine batches them (continuous batching, prefix caching
of the shared prompt text). Two images per prompt (``limit_mm_per_prompt={"image": 2}``).

Prompts: the model's own chat template (its tokenizer's ``apply_chat_template``) renders the
system and user messages, with the model's image placeholder where the template has
``{image1}``/``{image2}`` — so Image 1 and Image 2 sit exactly where the paper's prompt puts
them, for Qwen-VL models (``<|vision_start|><|image_pad|><|vision_end|>``) and Ovis2
(``<image>``) alike; ``labeler.image_placeholder`` sets it for other models. The images travel
as PIL images in ``multi_modal_data``.

Sampling: the paper's Qwen3-VL table (temperature 0.7, top_p 0.8, top_k 20, repetition penalty
1.0, presence penalty 1.5, max tokens ``labeler.max_tokens``) for Qwen3-VL; per model family from
configs/vlm/ (Ovis2: its model card's greedy settings), each field overridable.

Everything up to the engine call (engine arguments, sampling arguments, prompt building) is
plain Python, tested without vLLM.
"""

from __future__ import annotations

import logging

from common.labeling.vlm.base import Answer, BackendUnavailable, Query, VLMBackend
from common.labeling.vlm.images import to_pil

log = logging.getLogger("labeler.vllm")

INSTALL_HINT = ("the vllm backend needs vLLM (>= 0.11 for Qwen3-VL) on a CUDA machine: "
                "pip install 'vlm-pbrs[vllm]' — or use labeler.backend=openai against a `vllm serve` "
                "server, or labeler.backend=transformers")

QWEN_IMAGE = "<|vision_start|><|image_pad|><|vision_end|>"
PLACEHOLDERS = {
    "qwen2_vl": QWEN_IMAGE, "qwen2_5_vl": QWEN_IMAGE, "qwen3_vl": QWEN_IMAGE, "qwen3_vl_moe": QWEN_IMAGE,
    "ovis": "<image>", "ovis2_5": "<image>",
}


def vllm_missing_reason() -> str | None:
    """None if vLLM imports here, else what to install (the reason tests skip with)."""
    try:
        import vllm  # noqa: F401
    except ImportError:
        return INSTALL_HINT
    except Exception as e:  # noqa: BLE001 — a broken install (e.g. no CUDA libraries) is "missing" too
        return f"vllm does not import ({type(e).__name__}: {e}); {INSTALL_HINT}"
    return None


def engine_kwargs(settings) -> dict:
    return dict(model=settings.model, trust_remote_code=settings.trust_remote_code, dtype=settings.dtype,
                max_model_len=settings.max_model_len, gpu_memory_utilization=settings.gpu_memory_utilization,
                tensor_parallel_size=settings.tensor_parallel_size, limit_mm_per_prompt={"image": 2},
                seed=settings.seed)


def sampling_kwargs(settings) -> dict:
    return dict(n=1, temperature=settings.temperature, top_p=settings.top_p,
                top_k=settings.top_k if settings.top_k > 0 else -1,
                repetition_penalty=settings.repetition_penalty, presence_penalty=settings.presence_penalty,
                max_tokens=settings.max_tokens)


def placeholder_for(model_type: str, configured: str = "auto") -> str:
    if configured != "auto":
        return configured
    try:
        return PLACEHOLDERS[model_type]
    except KeyError:
        raise BackendUnavailable(f"no known image placeholder for model type {model_type!r}; set "
                                 f"labeler.image_placeholder to the text the model's chat template uses for "
                                 f"an image (known: {', '.join(sorted(PLACEHOLDERS))})") from None


def build_prompt(tokenizer, query: Query, placeholder: str, chat_template: str | None = None) -> str:
    """The model's chat template over the prompt, image placeholders in place, generation prompt added."""
    kwargs = {"chat_template": chat_template} if chat_template else {}
    return tokenizer.apply_chat_template(query.prompt.text_messages(placeholder), tokenize=False,
                                         add_generation_prompt=True, **kwargs)


def build_inputs(tokenizer, queries: list[Query], placeholder: str, chat_template: str | None = None) -> list[dict]:
    """What ``LLM.generate`` gets: one prompt per pair with its two images, Image 1 first."""
    out = []
    for q in queries:
        prompt = build_prompt(tokenizer, q, placeholder, chat_template)
        if prompt.count(placeholder) != 2:
            raise ValueError(f"the rendered prompt holds {prompt.count(placeholder)} image placeholders, not 2")
        out.append({"prompt": prompt, "multi_modal_data": {"image": [to_pil(q.image1), to_pil(q.image2)]}})
    return out


class VLLMBackend(VLMBackend):
    name = "vllm"

    def __init__(self, settings):
        super().__init__(settings)
        reason = vllm_missing_reason()
        if reason:
            raise BackendUnavailable(reason)
        import vllm

        self.llm = vllm.LLM(**engine_kwargs(settings))
        self.tokenizer = self.llm.get_tokenizer()
        self.placeholder = placeholder_for(self._model_type(), settings.image_placeholder)
        self.chat_template = None
        if not getattr(self.tokenizer, "chat_template", None):    # some repos keep it with the processor only
            from transformers import AutoProcessor

            self.chat_template = AutoProcessor.from_pretrained(
                settings.model, trust_remote_code=settings.trust_remote_code).chat_template
        self.sampling = vllm.SamplingParams(**sampling_kwargs(settings))
        log.info("vllm backend: %s, image placeholder %r, sampling %s", settings.model, self.placeholder,
                 sampling_kwargs(settings))

    def _model_type(self) -> str:
        try:
            return self.llm.llm_engine.model_config.hf_config.model_type
        except AttributeError:
            from transformers import AutoConfig

            return AutoConfig.from_pretrained(self.settings.model,
                                              trust_remote_code=self.settings.trust_remote_code).model_type

    def generate(self, queries: list[Query]) -> list[Answer]:
        inputs = build_inputs(self.tokenizer, queries, self.placeholder, self.chat_template)
        try:
            outputs = self.llm.generate(inputs, self.sampling, use_tqdm=False)
        except Exception as e:  # an engine error fails this batch (the trainer retries), not the labeler
            log.exception("vllm generate failed on %d pairs", len(queries))
            return [Answer(None, error=f"{type(e).__name__}: {e}") for _ in queries]
        answers = []
        for o in outputs:
            c = o.outputs[0]
            answers.append(Answer(c.text, meta={"finish_reason": c.finish_reason,
                                                "completion_tokens": len(c.token_ids)}))
        return answers
