"""Labeler: a Zenoh queryable answering batches of image-pair preference queries.

"Which of these two images better achieves the goal?" — y = 0 (image 1), 1 (image 2),
−1 (no preference). It lives outside any run's namespace (``pbrs/labeler/<name>/pairs``) so
several runs can share it; every query pending when the backend is free goes to it as one
batch (a VLM engine batches them together). Malformed queries get an error reply and are
counted; a failing backend answers an error, and the asking trainer retries.

Backends (``labeler.backend``): ``oracle`` (privileged state), and the VLM backends ``vllm``,
``openai``, ``transformers`` (common/vlm/), which sit behind the persistent label cache — a
cached pair never reaches them — and are given only the images, the task and the goal text: the
privileged truth arrays are blanked (NaN) before the backend sees the batch. Per-run metrics
(labels/s, latency, parse failures, label distribution, order bias): common/vlm/stats.py.

Standalone (``make labeler``): ``--router`` also runs the Zenoh router in this process on
``zenoh.router_listen`` (unless one already listens there), so runs on this machine connect to
it with ``zenoh.start_router=false labeler.external=true labeler.name=<name>``.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time

import numpy as np
import zenoh

from common import keys
from common.config import Config
from common.labeling import PairBatch, make_backend
from common.messages import LabelReply, LabelRequest, MessageRejected, Metrics, decode, encode
from common.oracle import preference
from common.runtime import EXIT_CONFIG, ServiceFailure, fault_point, service_main
from common.transport import Bus, endpoint_free, zenoh_config
from common.vlm.base import BackendUnavailable
from common.vlm.prompts import TemplateError
from common.vlm.stats import LabelerStats

log = logging.getLogger("labeler")
MAX_PENDING = 1024     # label queries waiting for the backend (each up to M image pairs)


def main(cfg: Config, args: argparse.Namespace, stop: threading.Event) -> None:
    standalone = getattr(args, "router", False)
    if cfg.labeler.external:
        log.info("labeler.external=true: this run uses the standalone labeler %r; idle", cfg.labeler.name)
        stop.wait()      # (the launcher starts no labeler for such a run)
        return
    router = _maybe_router(cfg) if standalone else None
    try:
        backend = make_backend(cfg.labeler)
    except (BackendUnavailable, TemplateError) as e:   # e.g. vllm not installed: say what to do, no traceback
        log.error("labeler backend %r cannot start: %s", cfg.labeler.backend, e)
        if router is not None:
            router.close()
        raise SystemExit(EXIT_CONFIG) from None
    # a labeler started by a run's launcher ends with that run; a standalone one serves any run
    bus = Bus(cfg.zenoh, "", "labeler", **({} if standalone else cfg.bus_options()))
    token = bus.session.liveliness().declare_token(keys.labeler_alive(cfg.labeler.name, bus.incarnation))
    # bounded: past MAX_PENDING queries a new one is answered "busy" at once (its trainer retries)
    pending: queue.Queue[tuple[zenoh.Query, LabelRequest, float]] = queue.Queue(MAX_PENDING)
    busy = {"count": 0}
    vlm = not getattr(backend, "uses_truth", False)

    def on_query(query: zenoh.Query) -> None:
        arrived = time.monotonic()
        try:
            if query.payload is None:
                raise MessageRejected("query without payload")
            request = decode(query.payload.to_bytes(), LabelRequest)
            try:
                keys.metrics(request.run, "labeler")      # its metrics go to the run's namespace
            except ValueError as e:
                raise MessageRejected(f"label_request: run: {e}") from None
            if vlm:
                _check_for_vlm(request)
            try:
                pending.put_nowait((query, request, arrived))
            except queue.Full:
                busy["count"] += 1
                query.reply_err(f"labeler busy: {MAX_PENDING} queries already waiting; ask again".encode())
        except MessageRejected as e:
            bus.reject(str(query.key_expr), str(e))
            query.reply_err(str(e).encode())
        except Exception as e:  # noqa: BLE001 — a bug here breaks the labeler: answer, then fail loudly
            log.exception("labeler: handling a query failed")
            query.reply_err(f"labeler failed: {type(e).__name__}: {e}".encode())
            bus.fail(ServiceFailure(f"query handler failed: {type(e).__name__}: {e}"))

    key = keys.labeler_queries(cfg.labeler.name)
    queryable = bus.session.declare_queryable(key, on_query)
    stats = LabelerStats()
    t_report = time.monotonic()

    def report(now: float) -> None:
        runs = set(stats.runs) | ({cfg.run.name} if not standalone else set())
        for run in runs:
            values = {**stats.snapshot(run, now), "messages/rejected": float(bus.rejected),
                      "labeler/busy_replies": float(busy["count"])}
            bus.publish(keys.metrics(run, "labeler"),
                        Metrics(source="labeler", env_step=0, wall_time=time.time(), values=values), block=True)

    log.info("labeler %r (%s backend%s) answering on %s", cfg.labeler.name, backend.name,
             f", model {cfg.labeler.model}" if vlm else "", key)
    try:
        while not bus.should_stop(stop):
            fault_point("labeler", "loop")
            try:
                batch = [pending.get(timeout=0.1)]
            except queue.Empty:
                batch = []
            pairs = sum(len(r.images0) for _, r, _ in batch)
            while batch and pairs < cfg.labeler.max_batch_pairs:
                try:
                    batch.append(pending.get_nowait())
                except queue.Empty:
                    break
                pairs += len(batch[-1][1].images0)
            if batch:
                if cfg.labeler.delay_s:          # a slow VLM, simulated
                    stop.wait(cfg.labeler.delay_s)
                _answer(backend, batch, stats, bus, same_state_tol=cfg.labeler.same_state_tol)
                # Drop the answered queries now: Zenoh sends a query's final response when its Query
                # object goes away, and the asker's get() (default consolidation) returns only then.
                batch.clear()
            now = time.monotonic()
            if now - t_report >= cfg.labeler.metrics_every_s:
                report(now)
                t_report = now
    finally:
        report(time.monotonic())      # last word: the final counts reach every run's summary
        del queryable, token
        bus.close()
        close = getattr(backend, "close", None)
        if close:
            close()
        if router is not None:
            router.close()


def _check_for_vlm(request: LabelRequest) -> None:
    """What a VLM needs of a request: a goal text and RGB images (malformed → counted rejection)."""
    if not request.goal.strip():
        raise MessageRejected("label_request: empty goal (a VLM labeler needs the goal description)")
    if request.images0.ndim != 4 or request.images0.shape[-1] != 3:
        raise MessageRejected(f"label_request: images must be (m, H, W, 3), got {request.images0.shape}")


def _truth_preferences(request: LabelRequest, tol: float) -> list[int | None]:
    """The privileged preference of each pair, for the truth-agreement metric only."""
    out: list[int | None] = []
    for a, b in zip(request.truth0, request.truth1):
        try:
            out.append(preference({"obj_to_goal": a[0], "grip_to_obj": a[1]},
                                  {"obj_to_goal": b[0], "grip_to_obj": b[1]}, same_state_tol=tol))
        except ValueError:
            out.append(None)
    return out


def _answer(backend, batch, stats: LabelerStats, bus, same_state_tol: float = 1e-3) -> None:
    requests = [r for _, r, _ in batch]
    t0 = time.monotonic()
    truth0 = np.concatenate([r.truth0 for r in requests])
    truth1 = np.concatenate([r.truth1 for r in requests])
    if not getattr(backend, "uses_truth", False):     # a VLM never sees the privileged state
        truth0, truth1 = np.full_like(truth0, np.nan), np.full_like(truth1, np.nan)
    try:
        labels = backend.label(PairBatch(
            goal=[g for r in requests for g in [r.goal] * len(r.images0)],
            images0=np.concatenate([r.images0 for r in requests]),
            images1=np.concatenate([r.images1 for r in requests]),
            truth0=truth0, truth1=truth1,
            task=[t for r in requests for t in [r.task] * len(r.images0)],
            run=[u for r in requests for u in [r.run] * len(r.images0)]))
    except Exception as e:  # a backend failure is answered, never fatal
        log.exception("backend %s failed on %d queries", backend.name, len(batch))
        for query, _, _ in batch:
            query.reply_err(f"labeler backend failed: {type(e).__name__}: {e}".encode())
        return
    elapsed = time.monotonic() - t0
    stats.backend_call(len(labels.labels) - sum(labels.cached or []), elapsed)
    offset = 0
    for query, request, arrived in batch:
        m = len(request.images0)
        sl = slice(offset, offset + m)
        ys = labels.labels[sl]
        answers = labels.answers[sl] if labels.answers else []
        parsed = labels.parsed[sl] if labels.parsed else []
        offset += m
        query.reply(query.key_expr, encode(LabelReply(request_id=request.request_id, labels=ys,
                                                      backend=backend.name, answers=answers,
                                                      parsed=[bool(p) for p in parsed])))
        stats.record(request.run, ys, parsed, labels.cached[sl] if labels.cached else [],
                     labels.failed[sl] if labels.failed else [], _truth_preferences(request, same_state_tol),
                     time.monotonic() - arrived)
    log.debug("labelled %d pairs for %d queries in %.3fs", offset, len(batch), elapsed)


def _maybe_router(cfg: Config):
    """A Zenoh router in this process on zenoh.router_listen, unless something listens there already."""
    busy = [e for e in cfg.zenoh.router_listen if not endpoint_free(e)]
    if busy:
        log.info("a router already listens on %s: connecting to it", ", ".join(busy))
        return None
    session = zenoh.open(zenoh_config(cfg.zenoh, mode="router", listen=cfg.zenoh.router_listen))
    log.info("zenoh router listening on %s", ", ".join(cfg.zenoh.router_listen))
    return session


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--router", action="store_true",
                        help="also run the Zenoh router here (standalone labeler shared by several runs)")


if __name__ == "__main__":
    service_main("labeler", main, _args)
