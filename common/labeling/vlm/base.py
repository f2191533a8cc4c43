"""What every VLM backend shares: prompt per pair, one generate call for the whole batch, parsing.

A backend implements ``generate(queries) -> answers``: one ``Query`` per pair (the rendered
prompt and the two images — nothing else), one ``Answer`` back (the text, or the error that kept
it from being answered). ``VLMBackend.label`` turns those into ``Labels``:

  * an answer whose text holds a label → that label, ``parsed=True``;
  * an answer whose text holds none → −1 on the wire, ``parsed=False`` ("no label", counted);
  * a pair the backend could not answer (HTTP error after retries, a failed generate) → also
    "no label", ``failed=True``, and it is NOT cached; if EVERY pair of the batch failed, the
    backend is taken as down: ``BackendUnavailable`` is raised, the labeler answers an error and
    the asking trainer retries the same pairs later (unless the cache answered some pairs of the
    batch: then those are answered and the rest are "no label").
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from common.labeling.backend import Labels, PairBatch
from common.labeling.vlm.images import check_rgb
from common.labeling.vlm.parse import parse_label
from common.labeling.vlm.prompts import Prompt, PromptLibrary

log = logging.getLogger("labeler.vlm")


class BackendUnavailable(RuntimeError):
    """The backend cannot answer at all (not installed, server down, every request failed)."""


@dataclass
class Query:
    prompt: Prompt
    image1: np.ndarray          # (H, W, 3) uint8, "Image 1"
    image2: np.ndarray          # (H, W, 3) uint8, "Image 2"
    hashes: tuple[str, str] | None = None   # the two images' image_hash, where the caller has them already


@dataclass
class Answer:
    text: str | None            # None: no answer was obtained
    error: str | None = None
    meta: dict = field(default_factory=dict)   # e.g. finish_reason, tokens


def take(batch: PairBatch, idx: list[int]) -> PairBatch:
    """The pairs ``idx`` of a batch, as a batch."""
    sel = np.asarray(idx, dtype=np.int64)

    def pick(xs: list) -> list:
        return [xs[i] for i in idx] if xs else []

    return PairBatch(goal=[batch.goal[i] for i in idx], images0=batch.images0[sel], images1=batch.images1[sel],
                     truth0=batch.truth0[sel], truth1=batch.truth1[sel], task=pick(batch.task), run=pick(batch.run))


class VLMBackend:
    """Base of the ``vllm``, ``openai`` and ``transformers`` backends."""

    name = "vlm"
    uses_truth = False          # never sees the privileged state: the labeler blinds it anyway

    def __init__(self, settings):
        self.settings = settings
        self.model_id = settings.model
        self.prompts = PromptLibrary(settings.prompt_template)

    # ------------------------------------------------------------------ to override
    def generate(self, queries: list[Query]) -> list[Answer]:
        raise NotImplementedError

    def close(self) -> None:
        pass

    # ------------------------------------------------------------------ shared
    def prompt_for(self, batch: PairBatch, i: int) -> Prompt:
        task = batch.task[i] if batch.task else ""
        return self.prompts.render(task, batch.goal[i])

    def cache_identity(self, batch: PairBatch, i: int) -> tuple[str, str, str]:
        """(goal, prompt digest, model): with the two image hashes, a pair's cache key."""
        prompt = self.prompt_for(batch, i)
        return batch.goal[i], prompt.digest, self.model_id

    def label(self, batch: PairBatch, hashes: list[tuple[str, str]] | None = None) -> Labels:
        """``hashes``: each pair's two image hashes, where the caller (the label cache) has computed them."""
        n = len(batch.goal)
        if n == 0:
            return Labels([], [], parsed=[], cached=[], failed=[])
        queries = [Query(self.prompt_for(batch, i), check_rgb(batch.images0[i]), check_rgb(batch.images1[i]),
                         hashes[i] if hashes is not None else None) for i in range(n)]
        t0 = time.monotonic()
        answers = self.generate(queries)
        if len(answers) != n:
            raise RuntimeError(f"{self.name} backend returned {len(answers)} answers for {n} pairs")
        failed = [a.text is None for a in answers]
        if all(failed):
            where = getattr(self, "url", None)
            raise BackendUnavailable(f"{self.name}{f' at {where}' if where else ''}: no pair of {n} could be "
                                     f"answered; first error: "
                                     f"{answers[0].error}")
        labels, texts, parsed, reasons = [], [], [], []
        for a in answers:
            r = parse_label(a.text) if a.text is not None else None
            ok = r is not None and r.parsed
            labels.append(r.label if ok else -1)
            parsed.append(ok)
            texts.append(a.text if a.text is not None else f"[no answer: {a.error}]")
            reasons.append(r.reason if r is not None else f"backend error: {a.error}")
        bad = [i for i, ok in enumerate(parsed) if not ok]
        if bad:
            log.warning("%s: %d of %d answers hold no label (%d backend errors); e.g. %s: …%r",
                        self.name, len(bad), n, sum(failed), reasons[bad[0]], texts[bad[0]][-160:])
        log.debug("%s: %d pairs in %.2fs", self.name, n, time.monotonic() - t0)
        return Labels(labels, texts, parsed=parsed, cached=[False] * n, failed=failed)
