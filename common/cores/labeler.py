"""The labeler's logic: which label queries to take, one backend call per batch, per-run statistics.

"Which of these two images better achieves the goal?" — y = 0 (image 1), 1 (image 2), −1 (no
preference). Every query pending when the backend is free goes to it as one batch (a VLM engine
batches them together). The VLM backends are given only the images, the task and the goal text:
the privileged truth arrays are blanked (NaN) before the backend sees the batch; the truth is kept
here only for the agreement metric (common/labeling/vlm/stats.py).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from common.labeling.backend import PairBatch
from common.labeling.oracle import NO_PREFERENCE, pair_truth
from common.labeling.vlm.stats import LabelerStats
from common.protocol import keys
from common.protocol.messages import LabelReply, LabelRequest, MessageRejected


def mirrored(y: int) -> int:
    """A label of the reversed pair, said of the pair as asked first: image 1 ↔ image 2; −1 stays."""
    return y if y == NO_PREFERENCE else 1 - y


def both_orders(forward, reverse) -> tuple[list[int], list[bool], list[str], int]:
    """Order-debiased labels (``labeler.order=both``): a pair asked as (1, 2) and as (2, 1) keeps its label
    only when the two answers name the same image; when they contradict — the mark of an answer driven by
    position, like Ovis2's "image 2" — it becomes no preference, which the trainer does not learn from
    (the paper ignores −1 labels). So a contradiction costs the label but never teaches the bias;
    (−1 rather than a dropped pair keeps one label per pair in the reply, and the count says how many.)
    ``forward``/``reverse``: (labels, parsed, answers, …) of the two orders. Returns (labels, parsed,
    answers, contradictions)."""
    ys, parsed, answers, contradictions = [], [], [], 0
    for i, (f, r) in enumerate(zip(forward[0], reverse[0])):
        ok = bool(forward[1][i]) and bool(reverse[1][i])
        agree = ok and f == mirrored(r)
        contradictions += ok and not agree
        ys.append(f if agree else NO_PREFERENCE)
        parsed.append(ok)
        if forward[2]:
            answers.append(f"{forward[2][i]}\n[the same pair reversed] {reverse[2][i]}")
    return ys, parsed, answers, contradictions


class LabelerCore:
    def __init__(self, backend, same_state_tol: float | Sequence[float] = 1e-3):
        self.backend, self.same_state_tol = backend, same_state_tol
        self.vlm = not getattr(backend, "uses_truth", False)
        self.stats = LabelerStats()
        self.busy_replies = 0         # queries answered "busy" (the queue of waiting ones was full)

    def admit(self, request: LabelRequest) -> None:
        """Raise MessageRejected for a query this labeler cannot answer (the asker gets the reason)."""
        try:
            keys.metrics(request.run, "labeler")      # its metrics go to the run's namespace
        except ValueError as e:
            raise MessageRejected(f"label_request: run: {e}") from None
        if self.vlm:   # what a VLM needs of a request: a goal text and RGB images
            if not request.goal.strip():
                raise MessageRejected("label_request: empty goal (a VLM labeler needs the goal description)")
            if request.images0.ndim != 4 or request.images0.shape[-1] != 3:
                raise MessageRejected(f"label_request: images must be (m, H, W, 3), got {request.images0.shape}")

    def answer(self, requests: list[LabelRequest], arrived: list[float]) -> list[LabelReply]:
        """One backend call for every pair of ``requests`` (a request with ``order="both"``: each pair
        and its reverse); a reply per request. A backend failure raises (the shell answers each query
        with the error; its trainer asks again)."""
        t0 = time.monotonic()
        # what the backend is asked: each request's pairs, then (order "both") the same pairs reversed
        asked = [(r, flip) for r in requests for flip in ((False, True) if r.order == "both" else (False,))]
        side = lambda r, flip, a, b: getattr(r, b if flip else a)                 # noqa: E731
        truth0 = np.concatenate([side(r, f, "truth0", "truth1") for r, f in asked])
        truth1 = np.concatenate([side(r, f, "truth1", "truth0") for r, f in asked])
        if self.vlm:     # a VLM never sees the privileged state
            truth0, truth1 = np.full_like(truth0, np.nan), np.full_like(truth1, np.nan)
        per_pair = lambda field: [v for r, _ in asked for v in [getattr(r, field)] * len(r.images0)]  # noqa: E731
        labels = self.backend.label(PairBatch(
            goal=per_pair("goal"), images0=np.concatenate([side(r, f, "images0", "images1") for r, f in asked]),
            images1=np.concatenate([side(r, f, "images1", "images0") for r, f in asked]), truth0=truth0,
            truth1=truth1, task=per_pair("task"), run=per_pair("run")))
        self.stats.backend_call(len(labels.labels) - sum(labels.cached or []), time.monotonic() - t0)
        replies, offset = [], 0
        for request, t_arrived in zip(requests, arrived):
            m = len(request.images0)
            parts = []
            for _ in range(2 if request.order == "both" else 1):
                sl = slice(offset, offset + m)
                offset = sl.stop
                parts.append((labels.labels[sl], labels.parsed[sl] if labels.parsed else [True] * m,
                              labels.answers[sl] if labels.answers else [], labels.cached[sl] if labels.cached else [],
                              labels.failed[sl] if labels.failed else []))
            (ys, parsed, answers, cached, failed), disagree = parts[0], 0
            if len(parts) == 2:
                ys, parsed, answers, disagree = both_orders(parts[0], parts[1])
                cached = [a and b for a, b in zip(parts[0][3], parts[1][3])] if cached else []
                failed = [a or b for a, b in zip(parts[0][4], parts[1][4])] if failed else []
            replies.append(LabelReply(request_id=request.request_id, labels=ys, backend=self.backend.name,
                                      answers=answers, parsed=[bool(p) for p in parsed] if labels.parsed else []))
            self.stats.record(request.run, ys, parsed if labels.parsed else [], cached, failed,
                              self.truth_preferences(request), time.monotonic() - t_arrived, env_step=request.env_step,
                              calls=m * len(parts), both_orders=m if len(parts) == 2 else 0, disagreements=disagree)
        return replies

    def truth_preferences(self, request: LabelRequest) -> list[int | None]:
        """The privileged preference of each pair, for the truth-agreement metric only."""
        return pair_truth(request.truth0, request.truth1, self.same_state_tol)

    def report(self, runs: set[str], rejected: int, now: float) -> dict[str, tuple[int, dict[str, float]]]:
        """Per run: the run's env step of its latest query (the metrics' step) and its labeler metrics."""
        return {run: (self.stats.env_step(run), {**self.stats.snapshot(run, now), "messages/rejected": float(rejected),
                                                 "labeler/busy_replies": float(self.busy_replies)})
                for run in set(self.stats.runs) | runs}
