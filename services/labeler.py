"""Labeler: a Zenoh queryable answering batches of image-pair preference queries.

"Which of these two images better achieves the goal?" — y = 0 (image 1), 1 (image 2),
−1 (no preference). It lives outside any run's namespace (``pbrs/labeler/<name>/pairs``) so
several runs can share it; every query pending when the backend is free goes to it as one
batch (a VLM engine batches them together). Malformed queries get an error reply and are
counted; a failing backend answers an error, and the asking trainer retries.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from collections import Counter

import numpy as np
import zenoh

from common import keys
from common.config import Config
from common.labeling import PairBatch, make_backend
from common.messages import LabelReply, LabelRequest, MessageRejected, decode, encode
from common.runtime import service_main
from common.transport import Bus

log = logging.getLogger("labeler")


def main(cfg: Config, args: argparse.Namespace, stop: threading.Event) -> None:
    backend = make_backend(cfg.labeler)
    bus = Bus(cfg.zenoh, "", "labeler")
    token = bus.session.liveliness().declare_token(keys.labeler_alive(cfg.labeler.name, bus.incarnation))
    pending: queue.Queue[tuple[zenoh.Query, LabelRequest]] = queue.Queue()

    def on_query(query: zenoh.Query) -> None:
        try:
            if query.payload is None:
                raise MessageRejected("query without payload")
            pending.put((query, decode(query.payload.to_bytes(), LabelRequest)))
        except MessageRejected as e:
            bus.reject(str(query.key_expr), str(e))
            query.reply_err(str(e).encode())

    key = keys.labeler_queries(cfg.labeler.name)
    queryable = bus.session.declare_queryable(key, on_query)
    served: Counter[str] = Counter()
    dist: dict[str, Counter[int]] = {}
    t_report = time.monotonic()
    log.info("labeler %r (%s backend) answering on %s", cfg.labeler.name, backend.name, key)
    try:
        while not stop.is_set():
            try:
                batch = [pending.get(timeout=0.1)]
            except queue.Empty:
                batch = []
            while batch and len(batch) < cfg.labeler.max_batch_pairs:
                try:
                    batch.append(pending.get_nowait())
                except queue.Empty:
                    break
            if batch:
                _answer(backend, batch, served, dist, bus)
            now = time.monotonic()
            if now - t_report >= 5.0:
                for run, n in served.items():
                    c = dist.get(run, Counter())
                    total = max(1, sum(c.values()))
                    bus.publish(keys.metrics(run, "labeler"), _metrics(n, c, total, bus.rejected))
                t_report = now
    finally:
        del queryable, token
        bus.close()


def _answer(backend, batch, served, dist, bus) -> None:
    requests = [r for _, r in batch]
    t0 = time.monotonic()
    try:
        labels = backend.label(PairBatch(
            goal=[g for r in requests for g in [r.goal] * len(r.images0)],
            images0=np.concatenate([r.images0 for r in requests]),
            images1=np.concatenate([r.images1 for r in requests]),
            truth0=np.concatenate([r.truth0 for r in requests]),
            truth1=np.concatenate([r.truth1 for r in requests])))
    except Exception as e:  # a backend failure is answered, never fatal
        log.exception("backend %s failed on %d queries", backend.name, len(batch))
        for query, _ in batch:
            query.reply_err(f"labeler backend failed: {type(e).__name__}: {e}".encode())
        return
    offset = 0
    for query, request in batch:
        m = len(request.images0)
        ys = labels.labels[offset:offset + m]
        answers = labels.answers[offset:offset + m] if labels.answers else []
        offset += m
        query.reply(query.key_expr, encode(LabelReply(request_id=request.request_id, labels=ys,
                                                      backend=backend.name, answers=answers)))
        served[request.run] += m
        dist.setdefault(request.run, Counter()).update(ys)
    log.debug("labelled %d pairs for %d queries in %.3fs", offset, len(batch), time.monotonic() - t0)


def _metrics(n: int, c: Counter, total: int, rejected: int):
    from common.messages import Metrics

    return Metrics(source="labeler", env_step=0, wall_time=time.time(), values={
        "labeler/served": float(n), "labeler/image1_fraction": c[0] / total,
        "labeler/image2_fraction": c[1] / total, "labeler/no_preference_fraction": c[-1] / total,
        "messages/rejected": float(rejected)})


if __name__ == "__main__":
    service_main("labeler", main)
