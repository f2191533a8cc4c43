"""``transformers`` backend: a local vision-language model through Hugging Face transformers.

For users without vLLM: CPU or GPU, ``labeler.model`` a hub id or a local directory. The
model's own processor builds the inputs (its chat template places the two images where the
prompt template has them), ``generate`` samples with the paper's settings; presence penalty,
which ``generate`` lacks, is applied by a small logits processor (OpenAI/vLLM semantics: minus
``presence_penalty`` on every token already generated in this answer).

Models: any ``AutoModelForImageTextToText`` whose processor has a chat template that takes
``{"type": "image"}`` parts — Qwen2-VL, Qwen2.5-VL, Qwen3-VL, Gemma 3, LLaVA-style models.
Ovis2 (custom code, its own API) is for the ``vllm``/``openai`` backends.

Without torchvision, transformers cannot build the Qwen-VL processors (their video processor
needs it); this backend then builds the same processor class with its image processor (PIL
backend), tokenizer and chat template only — images need nothing else.
"""

from __future__ import annotations

import inspect
import json
import logging
from pathlib import Path

from common.labeling.vlm.base import Answer, BackendUnavailable, Query, VLMBackend
from common.labeling.vlm.images import to_pil

log = logging.getLogger("labeler.transformers")

INSTALL_HINT = "pip install 'vlm-pbrs[transformers]' (transformers>=4.57 and pillow)"


def _import():
    try:
        import PIL  # noqa: F401
        import torch
        import transformers
    except ImportError as e:
        raise BackendUnavailable(f"the transformers backend needs transformers and pillow ({e.name} is missing): "
                                 f"{INSTALL_HINT}") from None
    return torch, transformers


def _image_only_processor(path: str, trust_remote_code: bool):
    """The model's processor class without its video processor (for a transformers without torchvision)."""
    _, transformers = _import()
    from transformers import AutoImageProcessor, AutoTokenizer

    cls_name = None
    for name in ("processor_config.json", "preprocessor_config.json", "tokenizer_config.json"):
        f = Path(path) / name
        if f.exists():
            cls_name = cls_name or json.loads(f.read_text()).get("processor_class")
    if cls_name is None:
        try:
            from huggingface_hub import hf_hub_download

            for name in ("processor_config.json", "preprocessor_config.json"):
                try:
                    cls_name = json.loads(Path(hf_hub_download(path, name)).read_text()).get("processor_class")
                except Exception:  # noqa: BLE001 — a file the repo does not have
                    continue
                if cls_name:
                    break
        except ImportError:
            pass
    base = getattr(transformers, cls_name or "", None)
    params = list(inspect.signature(base.__init__).parameters)[1:4] if base is not None else []
    if params != ["image_processor", "tokenizer", "video_processor"]:
        raise BackendUnavailable(f"cannot build the processor of {path} ({cls_name}) without torchvision; "
                                 f"install a torchvision matching your torch")

    class ImageOnlyProcessor(base):  # type: ignore[misc, valid-type]
        if isinstance(getattr(base, "attributes", None), list):       # transformers 4.x lists them
            attributes = [a for a in base.attributes if a != "video_processor"]

        def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
            base.__init__(self, image_processor, tokenizer, None, chat_template=chat_template, **kwargs)

    ImageOnlyProcessor.__name__ = f"{cls_name}ImageOnly"
    tokenizer = AutoTokenizer.from_pretrained(path, trust_remote_code=trust_remote_code)
    image_processor = AutoImageProcessor.from_pretrained(path, trust_remote_code=trust_remote_code)
    template = getattr(tokenizer, "chat_template", None)
    chat_file = Path(path) / "chat_template.jinja"
    if chat_file.exists():
        template = chat_file.read_text()
    return ImageOnlyProcessor(image_processor, tokenizer, chat_template=template)


def load_processor(path: str, trust_remote_code: bool = False):
    _, transformers = _import()
    from transformers import AutoProcessor
    from transformers.utils import is_torchvision_available

    try:
        return AutoProcessor.from_pretrained(path, trust_remote_code=trust_remote_code)
    except (ImportError, ValueError, TypeError, AttributeError) as e:
        if is_torchvision_available():
            raise
        log.info("AutoProcessor needs torchvision here (%s: %s); building the image-only processor",
                 type(e).__name__, str(e).strip().splitlines()[0][:120])
        return _image_only_processor(path, trust_remote_code)


def _presence_penalty(prompt_len: int, penalty: float):
    import torch
    from transformers import LogitsProcessor

    class PresencePenalty(LogitsProcessor):
        """Subtract ``penalty`` from every token already present in the generated part."""

        def __call__(self, input_ids, scores):
            generated = input_ids[:, prompt_len:]
            if generated.shape[1] == 0:
                return scores
            seen = torch.zeros_like(scores, dtype=torch.bool)
            seen.scatter_(1, generated, True)
            return scores - penalty * seen.to(scores.dtype)

    return PresencePenalty()


class TransformersBackend(VLMBackend):
    name = "transformers"

    def __init__(self, settings):
        super().__init__(settings)
        torch, transformers = _import()
        from transformers import AutoModelForImageTextToText

        self.torch = torch
        self.device = settings.device if settings.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
        dtype = {"auto": "auto", "float32": torch.float32, "bfloat16": torch.bfloat16,
                 "float16": torch.float16}[settings.dtype]
        if dtype == "auto" and self.device == "cpu":
            dtype = torch.float32
        self.processor = load_processor(settings.model, settings.trust_remote_code)
        tok = getattr(self.processor, "tokenizer", None)
        if tok is not None:
            tok.padding_side = "left"         # batched generation continues from the right end
            if tok.pad_token is None:
                tok.pad_token = tok.eos_token
        self.model = AutoModelForImageTextToText.from_pretrained(
            settings.model, dtype=dtype, trust_remote_code=settings.trust_remote_code).to(self.device).eval()
        self._generator_seed = settings.seed
        torch.manual_seed(settings.seed)
        log.info("transformers backend: %s on %s (%s), %s", settings.model, self.device,
                 next(self.model.parameters()).dtype, type(self.processor).__name__)

    def build_inputs(self, queries: list[Query]):
        """The processor's output for these pairs: the chat-templated prompts and both images."""
        texts = [self.processor.apply_chat_template(q.prompt.hf_messages(), add_generation_prompt=True, tokenize=False)
                 for q in queries]
        images = [[to_pil(q.image1), to_pil(q.image2)] for q in queries]
        return self.processor(text=texts, images=images, padding=True, return_tensors="pt")

    def generate(self, queries: list[Query]) -> list[Answer]:
        out: list[Answer] = []
        step = self.settings.generate_batch
        for i in range(0, len(queries), step):
            part = queries[i:i + step]
            try:
                out.extend(self._generate(part))
            except Exception as e:  # an OOM or a model error fails these pairs, not the labeler
                log.exception("generate failed on %d pairs", len(part))
                out.extend(Answer(None, error=f"{type(e).__name__}: {e}") for _ in part)
        return out

    def _generate(self, queries: list[Query]) -> list[Answer]:
        s = self.settings
        inputs = self.build_inputs(queries).to(self.device)
        prompt_len = inputs["input_ids"].shape[1]
        sample = s.temperature > 0
        kwargs = dict(max_new_tokens=s.max_tokens, do_sample=sample, repetition_penalty=s.repetition_penalty)
        if sample:
            kwargs.update(temperature=s.temperature, top_p=s.top_p, top_k=s.top_k if s.top_k > 0 else None)
        if s.presence_penalty:
            from transformers import LogitsProcessorList

            kwargs["logits_processor"] = LogitsProcessorList([_presence_penalty(prompt_len, s.presence_penalty)])
        tok = getattr(self.processor, "tokenizer", self.processor)
        if tok.pad_token_id is not None:
            kwargs["pad_token_id"] = tok.pad_token_id
        with self.torch.inference_mode():
            ids = self.model.generate(**inputs, **kwargs)
        new = ids[:, prompt_len:]
        texts = self.processor.batch_decode(new, skip_special_tokens=True)
        eos = self.model.generation_config.eos_token_id
        eos = set(eos if isinstance(eos, (list, tuple)) else [eos]) - {None}
        return [Answer(t, meta={"completion_tokens": int((row != (tok.pad_token_id or -1)).sum()),
                                "finish_reason": "stop" if eos & set(row.tolist()) else "length"})
                for t, row in zip(texts, new)]
