"""The labeler's logic: which label queries to take, one backend call per batch, per-run statistics.

"Which of these two images better achieves the goal?" — y = 0 (image 1), 1 (image 2), −1 (no
preference). Every query pending when the backend is free goes to it as one batch (a VLM engine
batches them together). The VLM backends are given only the images, the task and the goal text:
the privileged truth arrays are blanked (NaN) before the backend sees the batch; the truth is kept
here only for the agreement metric (common/vlm/stats.py).
"""

from __future__ import annotations

import time

import numpy as np

from common import keys
from common.labeling import PairBatch
from common.messages import LabelReply, LabelRequest, MessageRejected
from common.oracle import preference, truth_mapping
from common.vlm.stats import LabelerStats


class LabelerCore:
    def __init__(self, backend, same_state_tol: float = 1e-3):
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
        """One backend call for every pair of ``requests``; a reply per request. A backend failure
        raises (the shell answers each query with the error; its trainer asks again)."""
        t0 = time.monotonic()
        truth0 = np.concatenate([r.truth0 for r in requests])
        truth1 = np.concatenate([r.truth1 for r in requests])
        if self.vlm:     # a VLM never sees the privileged state
            truth0, truth1 = np.full_like(truth0, np.nan), np.full_like(truth1, np.nan)
        per_pair = lambda field: [v for r in requests for v in [getattr(r, field)] * len(r.images0)]  # noqa: E731
        labels = self.backend.label(PairBatch(
            goal=per_pair("goal"), images0=np.concatenate([r.images0 for r in requests]),
            images1=np.concatenate([r.images1 for r in requests]), truth0=truth0, truth1=truth1,
            task=per_pair("task"), run=per_pair("run")))
        self.stats.backend_call(len(labels.labels) - sum(labels.cached or []), time.monotonic() - t0)
        replies, offset = [], 0
        for request, t_arrived in zip(requests, arrived):
            sl = slice(offset, offset + len(request.images0))
            offset = sl.stop
            ys = labels.labels[sl]
            parsed = labels.parsed[sl] if labels.parsed else []
            replies.append(LabelReply(request_id=request.request_id, labels=ys, backend=self.backend.name,
                                      answers=labels.answers[sl] if labels.answers else [],
                                      parsed=[bool(p) for p in parsed]))
            self.stats.record(request.run, ys, parsed, labels.cached[sl] if labels.cached else [],
                              labels.failed[sl] if labels.failed else [], self.truth_preferences(request),
                              time.monotonic() - t_arrived, env_step=request.env_step)
        return replies

    def truth_preferences(self, request: LabelRequest) -> list[int | None]:
        """The privileged preference of each pair, for the truth-agreement metric only."""
        out: list[int | None] = []
        for a, b in zip(request.truth0, request.truth1):
            try:
                out.append(preference(truth_mapping(a), truth_mapping(b), same_state_tol=self.same_state_tol))
            except ValueError:
                out.append(None)
        return out

    def report(self, runs: set[str], rejected: int, now: float) -> dict[str, tuple[int, dict[str, float]]]:
        """Per run: the run's env step of its latest query (the metrics' step) and its labeler metrics."""
        return {run: (self.stats.env_step(run), {**self.stats.snapshot(run, now), "messages/rejected": float(rejected),
                                                 "labeler/busy_replies": float(self.busy_replies)})
                for run in set(self.stats.runs) | runs}
