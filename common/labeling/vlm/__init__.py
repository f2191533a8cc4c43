"""VLM labeling: prompts, label extraction, the label cache and the model backends.

Backends (``labeler.backend``), all behind ``common.labeling.backend.LabelBackend``:

  * ``vllm``         — the in-process vLLM engine (Qwen3-VL-8B-Instruct, Ovis2-16B, …) on a GPU;
                       every pending pair from every run goes to the engine in one ``generate``;
  * ``openai``       — any OpenAI-compatible chat-completions server (``vllm serve``, SGLang,
                       llama.cpp's server, a hosted API), images as base64 PNG data URLs;
  * ``transformers`` — a local model through Hugging Face transformers, CPU or GPU.

Each sees only the two images and the prompt filled with the goal text.
"""

from __future__ import annotations

from common.labeling.vlm.base import Answer, BackendUnavailable, Query, VLMBackend
from common.labeling.vlm.parse import ParseResult, parse_label
from common.labeling.vlm.prompts import Prompt, PromptLibrary, Template, TemplateError, load_template

__all__ = ["Answer", "BackendUnavailable", "Query", "VLMBackend", "ParseResult", "parse_label", "Prompt",
           "PromptLibrary", "Template", "TemplateError", "load_template", "make_vlm_backend"]


def make_vlm_backend(settings, cached: bool = True):
    """The backend ``settings.backend`` names, behind the label cache unless ``cached=False``."""
    if settings.backend == "openai":
        from common.labeling.vlm.openai_backend import OpenAIBackend as cls
    elif settings.backend == "transformers":
        from common.labeling.vlm.transformers_backend import TransformersBackend as cls
    elif settings.backend == "vllm":
        from common.labeling.vlm.vllm_backend import VLLMBackend as cls
    else:
        raise ValueError(f"unknown labeler backend {settings.backend!r}; known: oracle, vllm, openai, transformers")
    backend = cls(settings)
    if not cached:
        return backend
    from common.labeling.vlm.cache import CachedBackend, LabelCache

    return CachedBackend(backend, LabelCache(settings.cache_path))
