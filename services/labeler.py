"""Labeler: a Zenoh queryable answering batches of image-pair preference queries.

"Which of these two images better achieves the goal?" — y = 0 (image 1), 1 (image 2),
−1 (no preference). It lives outside any run's namespace (``pbrs/labeler/<name>/pairs``) so
several runs can share it; every query pending when the backend is free goes to it as one
batch (a VLM engine batches them together). Malformed queries get an error reply and are
counted; a failing backend answers an error, and the asking trainer retries.

Backends (``labeler.backend``): ``oracle`` (privileged state), and the VLM backends ``vllm``,
``openai``, ``transformers`` (common/labeling/vlm/), which sit behind the persistent label cache — a
cached pair never reaches them — and are given only the images, the task and the goal text: the
privileged truth arrays are blanked (NaN) before the backend sees the batch. Per-run metrics
(labels/s, latency, parse failures, label distribution, order bias): common/labeling/vlm/stats.py.

Standalone (``make labeler``): ``--router`` also runs the Zenoh router in this process on
``zenoh.router_listen`` (unless one already listens there), so runs on this machine connect to
it with ``zenoh.start_router=false labeler.external=true labeler.name=<name>``.
"""

from __future__ import annotations

import argparse
import logging
import queue
import socket
import threading
import time
from pathlib import Path

from common.bus import credentials
from common.bus.transport import Bus, Responder
from common.config import Config
from common.cores.labeler import LabelerCore
from common.durable import write_atomic
from common.labeling import make_backend
from common.labeling.vlm.base import BackendUnavailable
from common.labeling.vlm.prompts import TemplateError
from common.protocol import keys
from common.protocol.messages import LabelRequest, Metrics
from common.runtime import EXIT_CONFIG, Every, endpoint_free, fault_point, service_main

log = logging.getLogger("labeler")
MAX_PENDING = 1024     # label queries waiting for the backend (each up to M image pairs)


def main(cfg: Config, args: argparse.Namespace, stop: threading.Event) -> None:
    standalone = getattr(args, "router", False)
    if cfg.labeler.external:
        log.info("labeler.external=true: this run uses the standalone labeler %r; idle", cfg.labeler.name)
        stop.wait()      # (the launcher starts no labeler for such a run)
        return
    if standalone:       # secure by default: the checkout's credentials, made here if this process starts the router
        credentials.log_login(log, credentials.default_login(cfg.zenoh, cfg.run.runs_dir, starts_router=not _busy(cfg)))
    router = _maybe_router(cfg) if standalone else None
    try:
        backend = make_backend(cfg.labeler)
    except (BackendUnavailable, TemplateError) as e:   # e.g. vllm not installed: say what to do, no traceback
        log.error("labeler backend %r cannot start: %s", cfg.labeler.backend, e)
        if router is not None:
            router.close()
        raise SystemExit(EXIT_CONFIG) from None
    core = LabelerCore(backend, same_state_tol=cfg.labeler.same_state)
    # a labeler started by a run's launcher ends with that run; a standalone one serves any run
    bus = Bus(cfg.zenoh, "", "labeler", stop=stop, **({} if standalone else cfg.bus_options()))
    bus.declare_token(keys.labeler_alive(cfg.labeler.name, bus.incarnation))
    # bounded: past MAX_PENDING queries a new one is answered "busy" at once (its trainer retries)
    pending: queue.Queue[tuple[Responder, LabelRequest, float]] = queue.Queue(MAX_PENDING)

    def accept(request: LabelRequest, responder: Responder) -> None:
        core.admit(request)
        try:
            pending.put_nowait((responder, request, time.monotonic()))
        except queue.Full:
            core.busy_replies += 1
            responder.error(f"labeler busy: {MAX_PENDING} queries already waiting; ask again")

    key = keys.labeler_queries(cfg.labeler.name)
    bus.serve(key, LabelRequest, accept)
    reporting = Every(cfg.run.report_every_s)
    own_runs = set() if standalone else {cfg.run.name}

    def report() -> None:
        for run, (env_step, values) in core.report(own_runs, bus.rejected, time.monotonic()).items():
            bus.publish(keys.metrics(run, "labeler"),
                        Metrics(source="labeler", env_step=env_step, wall_time=time.time(), values=values,
                                incarnation=bus.incarnation), block=True)

    log.info("labeler %r (%s backend%s) answering on %s", cfg.labeler.name, backend.name,
             f", model {cfg.labeler.model}" if core.vlm else "", key)
    if getattr(args, "endpoint_file", None):     # for runs that find this labeler by a file (experiments)
        _write_endpoint(Path(args.endpoint_file), cfg.zenoh.router_listen if router is not None else cfg.zenoh.connect)
    try:
        while not bus.should_stop():
            fault_point("labeler", "loop")
            batch = _next_batch(pending, cfg.labeler.max_batch_pairs)
            if batch:
                if cfg.labeler.delay_s:          # a slow VLM, simulated
                    stop.wait(cfg.labeler.delay_s)
                _answer(core, batch)
                # Drop the answered queries now: Zenoh sends a query's final response when its Query
                # object goes away, and the asker's get() (default consolidation) returns only then.
                batch.clear()
            if reporting.due():
                report()
    finally:
        report()      # last word: the final counts reach every run's summary
        bus.close()
        close = getattr(backend, "close", None)
        if close:
            close()
        if router is not None:
            router.close()


def _next_batch(pending: queue.Queue, max_pairs: int) -> list[tuple[Responder, LabelRequest, float]]:
    """The queries waiting now (waiting briefly for a first one), up to ``max_pairs`` image pairs."""
    batch: list[tuple[Responder, LabelRequest, float]] = []
    pairs = 0
    while pairs < max_pairs:
        try:
            item = pending.get(timeout=0.1) if not batch else pending.get_nowait()
        except queue.Empty:
            break
        batch.append(item)
        pairs += len(item[1].images0)
    return batch


def _answer(core: LabelerCore, batch: list[tuple[Responder, LabelRequest, float]]) -> None:
    try:
        replies = core.answer([r for _, r, _ in batch], [t for _, _, t in batch])
    except Exception as e:  # a backend failure is answered, never fatal
        log.exception("backend %s failed on %d queries", core.backend.name, len(batch))
        for responder, _, _ in batch:
            responder.error(f"labeler backend failed: {type(e).__name__}: {e}")
        return
    for (responder, _, _), reply in zip(batch, replies):
        responder.reply(reply)


def _busy(cfg: Config) -> list[str]:
    return [e for e in cfg.zenoh.router_listen if not endpoint_free(e)]


def _maybe_router(cfg: Config) -> Bus | None:
    """A Zenoh router in this process on zenoh.router_listen, unless something listens there already."""
    busy = _busy(cfg)
    if busy:
        log.info("a router already listens on %s: connecting to it", ", ".join(busy))
        return None
    # the routers of the runs that use this labeler may link to it (an experiment's cells): with credentials it
    # takes the link identity their access control trusts (common/bus/credentials.py router_settings)
    zs = cfg.zenoh.model_copy(update={"serve_links": bool(cfg.zenoh.credentials)})
    router = Bus(zs, "", "router", mode="router", listen=cfg.zenoh.router_listen)
    router.declare_token(keys.router_owner("standalone", router.zid))     # shared: runs on it are not warned
    log.info("zenoh router listening on %s", ", ".join(cfg.zenoh.router_listen))
    return router


def _write_endpoint(path: Path, endpoints: list[str]) -> None:
    """The endpoint another machine's router connects to: a wildcard host is replaced by this host's name."""
    proto, _, addr = endpoints[0].partition("/")
    host, _, port = addr.rpartition(":")
    if host in ("0.0.0.0", "[::]", ""):
        host = socket.getfqdn()
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, f"{proto}/{host}:{port}\n")
    log.info("endpoint %s/%s:%s written to %s", proto, host, port, path)


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--router", action="store_true",
                        help="also run the Zenoh router here (standalone labeler shared by several runs)")
    parser.add_argument("--endpoint-file", default=None,
                        help="once answering, write the endpoint runs connect to into this file (experiments)")


if __name__ == "__main__":
    service_main("labeler", main, _args)
