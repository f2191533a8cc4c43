"""Potential trainer service: the shell around ``common.cores.potential.TrainerCore``.

It owns the Zenoh side and the loop: chunks' images into the core's reservoir 𝓘, the learner's
Credit as the run's clock, label rounds sent to the labeler and retried until answered (no label
is lost), the new potential versions published and served to late joiners. The label request
waits on a worker thread, so the loop keeps filling 𝓘 while a slow VLM answers; under ``sync`` the
learner holds collection at the round's env step meanwhile (common/cores/learner.py).

At start it renders the held-out expert trajectory once (common/algo/phi_quality.py): every potential
version is scored on it, and ``potential/progress_spearman`` and ``potential/heldout_accuracy`` go
out with the round's metrics at the round's env step.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor

import torch

from common.algo.phi_quality import CEILING, DemoPool, PhiQuality
from common.bus.transport import Bus
from common.config import Config, ConfigError
from common.cores.potential import TrainerCore
from common.envs.experts import NoExpert
from common.labeling.label_log import RoundLog
from common.protocol import keys
from common.protocol.messages import Credit, LabelReply, LabelRequest, TransitionChunk
from common.protocol.provenance import chunk_on_its_key
from common.runtime import EXIT_CONFIG, EXIT_SILENT, Every, ServiceFailure, drain, fault_point, service_main

log = logging.getLogger("potential_trainer")
REFUSED = "label_request:"     # how the labeler's refusal of a malformed request begins (common/cores/labeler.py)
MAX_REFUSED = 3


class LabelFailures:
    """The label requests of this run that came back with no labels (an error, or no reply in time):
    ``labels/failed_requests``, which the launcher's progress line shows beside the last error."""

    def __init__(self) -> None:
        self.count = 0
        self.last: str | None = None


def query_labels(bus: Bus, cfg: Config, request: LabelRequest, labelers: set[str],
                 failures: LabelFailures | None = None) -> LabelReply | None:
    """Ask the labeler for the request's labels; retry (same pairs) until answered or stopping.
    Runs on a worker thread: the service loop keeps taking chunks meanwhile. ``labelers``: the
    liveliness tokens of the labelers of that name that are up (to say so when none is). No labels
    for ``labeler.max_silence_s`` fails the service, naming the labeler's last error."""
    key = keys.labeler_queries(cfg.labeler.name)
    delay, refused = 0.5, 0
    failures = failures if failures is not None else LabelFailures()
    t0 = time.monotonic()
    while not bus.should_stop():
        reply = bus.request(key, request, LabelReply, cfg.labeler.timeout_s)
        if reply is not None:
            problem = TrainerCore.reply_problem(request, reply)
            if problem is None:
                return reply
            bus.reject(key, problem)
        # a labeler that refuses the request itself (not busy, not failing) will refuse it again:
        # e.g. a labeler of another version. Waiting would hold the run at the sync gate forever.
        refused = refused + 1 if (bus.last_error or "").startswith(REFUSED) else 0
        if refused >= MAX_REFUSED:
            raise ServiceFailure(f"the labeler {cfg.labeler.name!r} refuses this run's label requests "
                                 f"({refused} times): {bus.last_error}", EXIT_CONFIG)
        failures.count += 1
        unanswered = f"no reply within labeler.timeout_s={cfg.labeler.timeout_s:g}s"
        error = bus.last_error if bus.last_error not in (None, "Timeout") else unanswered
        failures.last = error + ("" if labelers else f" (no labeler {cfg.labeler.name!r} is up)")
        silent = time.monotonic() - t0
        if silent > cfg.labeler.max_silence_s:
            server = f" (its server {cfg.labeler.base_url})" if cfg.labeler.base_url else ""
            raise ServiceFailure(f"no labels from the {cfg.labeler.backend} labeler {cfg.labeler.name!r}{server} for "
                                 f"{silent:.0f}s (labeler.max_silence_s={cfg.labeler.max_silence_s:.0f}); "
                                 f"last error: {failures.last}", EXIT_SILENT)
        log.warning("no labels from %s yet (%s); retrying in %.1fs", key, failures.last, delay)
        bus.stop.wait(delay)
        delay = min(delay * 2, 10.0)
    return None


def main(cfg: Config, args: argparse.Namespace, stop: threading.Event) -> None:
    torch.set_num_threads(cfg.potential.torch_threads)
    run = cfg.run.name
    bus = Bus(cfg.zenoh, run, "potential_trainer", stop=stop, **cfg.bus_options())
    core = TrainerCore(cfg, bus.incarnation)
    # bounded: a full queue drops the chunk, counted (𝓘 is a uniform sample anyway; the clock is the learner's)
    chunks = bus.subscribe_queue(keys.all_transitions(run), TransitionChunk, maxsize=64, check=chunk_on_its_key)
    bus.follow("actor", core.streams, name=lambda instance: instance)   # an actor's token gone: its name is free
    bus.follow("learner", core.learner)                                  # the learner's gone: its successor's Credit
    bus.subscribe(keys.credit(run), Credit, core.on_credit)
    bus.serve_latest(keys.potential(run), lambda: core.weights)
    labelers: set[str] = set()
    most = [0]       # the most labelers up at once under this run's labeler name: > 1 is a second responder

    def on_labeler(key: str, alive: bool) -> None:
        labelers.add(key) if alive else labelers.discard(key)
        if len(labelers) > most[0]:
            most[0] = len(labelers)
            if most[0] > 1:
                log.error("%d labelers answer under the name %r at once: %s", most[0], cfg.labeler.name,
                          ", ".join(sorted(labelers)))

    bus.watch_presence(keys.labeler_alive(cfg.labeler.name, "*"), on_labeler)
    reporting = Every(cfg.run.report_every_s)
    log.info("potential trainer: K=%d, M=%d, N=%d, reservoir %d, labeler %r, %s schedule",
             cfg.potential.label_every_steps, cfg.potential.queries_per_round, cfg.potential.query_budget,
             cfg.potential.reservoir_size, cfg.labeler.name, cfg.potential.schedule)
    # The held-out expert trajectory Φ is scored on, rendered once (it logs how long that took); after
    # subscribing, so the chunks of those seconds wait in the queue rather than being missed.
    try:
        core.phi_quality = PhiQuality.from_config(cfg)
    except NoExpert as e:      # a user's own env: no scripted expert to score Φ on
        log.info("no Φ-quality metrics this run: %s", e)
    except Exception as e:  # noqa: BLE001 — a diagnostic that cannot render must not stop training
        log.error("no Φ-quality metrics this run: rendering the held-out expert trajectory of %s failed: %s: %s",
                  cfg.env.task, type(e).__name__, e)
    if cfg.potential.demo_episodes:      # ours: the demo pool a share of every round's frames comes from
        try:
            core.demos = DemoPool.from_config(cfg)
        except NoExpert as e:
            raise ConfigError(f"potential.demo_episodes={cfg.potential.demo_episodes} needs the task's scripted "
                              f"expert: {e}") from None
        d = core.demos
        log.info("demo pool: %d noisy expert episodes (action noise %.2f), %d frames, %d reached the goal; "
                 "%.0f %% of each round's frames and %.0f %% of its pairs drawn from it (labels only%s); rendered in "
                 "%.1fs", d.episodes, cfg.potential.demo_noise, len(d.images), d.reached_goal,
                 100 * cfg.potential.demo_share, 100 * cfg.potential.demo_pair_share,
                 f"; a pair's frames within {cfg.potential.demo_pair_window} steps of one episode"
                 if cfg.potential.demo_pair_window else "", d.render_s)
    if cfg.has_truth and not cfg.potential.truth_scale:    # the truth potential r_ψ is compared with
        try:
            from common.envs import measure_truth_scale

            cfg.potential.truth_scale = measure_truth_scale(cfg.task_spec(), cfg.run.seed)
        except Exception as e:  # noqa: BLE001 — a diagnostic: without it only the pair agreement is reported
            log.error("no potential/truth_spearman this run: measuring the truth potential's scale failed: %s: %s",
                      type(e).__name__, e)
    if core.phi_quality is not None:
        start = {"potential/heldout_render_s": core.phi_quality.trajectory.render_s}
        if math.isfinite(core.phi_quality.ceiling):
            start[CEILING] = core.phi_quality.ceiling      # the ρ the oracle's rule itself reaches on it
        bus.metrics(core.env_steps, start)
        if core.version > 0:             # resumed: the restored r_ψ's quality, before its next round
            bus.metrics(core.env_steps, core.score_quality())
    asking = ThreadPoolExecutor(1, thread_name_prefix="label-round")
    failures = LabelFailures()
    rounds = RoundLog(cfg.files.label_rounds, cfg.labeler.same_state)
    pending: tuple[Future, LabelRequest, float, int] | None = None    # the round waiting for its labels

    def ingest(chunk: TransitionChunk) -> None:
        problem = core.ingest(chunk)
        if problem is not None:
            bus.reject(chunk.stream, problem)

    def report() -> None:
        bus.metrics(core.env_steps, {**core.report(), "potential/dropped_chunks": float(bus.dropped),
                                     "labels/round_pending": float(pending is not None),
                                     "labels/labeler_up": float(bool(labelers)),
                                     "labels/labelers_most": float(most[0]),
                                     "labels/failed_requests": float(failures.count)})

    try:
        while not bus.should_stop():
            fault_point("potential_trainer", "loop")
            drain(chunks, ingest, timeout_s=0.1)       # 𝓘 keeps filling while a round waits
            if pending is None and core.due():
                request = core.make_request()
                pending = (asking.submit(query_labels, bus, cfg, request, labelers, failures), request, time.monotonic(), core.env_steps)
                bus.metrics(core.env_steps, {"labels/round_started": float(core.version)})
            if pending is not None and pending[0].done():
                future, request, t0, at = pending
                pending = None
                reply = future.result()          # a failure in the round is the service's failure
                if reply is None:
                    break
                t1 = time.monotonic()
                bus.publish(keys.potential(run), core.complete_round(request, reply))
                rounds.write(request, reply, at)          # the round's pairs and answers, to TensorBoard
                train_s = time.monotonic() - t1 - core.quality.get("potential/heldout_score_s", 0.0)
                # this version's training and quality (progress ρ, held-out accuracy, truth agreement), once,
                # at the round's env step
                bus.metrics(at, {"labels/round_env_step": float(at), "labels/round_wait_s": t1 - t0,
                                 "potential/train_s": train_s, **core.version_metrics()})
                log.info("potential v%d at env step %d: %d labels, loss %.3f, train acc %.2f (label %.2fs, "
                         "train %.2fs)", core.version, at, core.dataset.count,
                         core.stats.get("potential/loss", float("nan")),
                         core.stats.get("potential/train_accuracy", float("nan")), t1 - t0, train_s)
                reporting.now()
            if reporting.due():
                report()
    finally:
        asking.shutdown(wait=False, cancel_futures=True)
        rounds.close()
        report()
        bus.close()


if __name__ == "__main__":
    service_main("potential_trainer", main)
