"""Learner service: the shell around ``common.cores.learner.LearnerCore``.

It owns the Zenoh side and the loop: transition chunks from every actor into the core, the newest
potential Φ from the trainer, Credit and policy weights out, the evaluation snapshots out on their own
key (blocking: the evaluator takes every one), metrics every ``run.report_every_s``, checkpoints every
``run.checkpoint_every_steps``. The logic (replay ratio, the sync gate, evaluation steps, credit,
policy cadence) is the core's.
"""

from __future__ import annotations

import argparse
import logging
import threading

import torch

from common.bus.transport import Bus, LatestWeights
from common.config import Config
from common.cores.learner import LearnerCore, preference_model
from common.protocol import keys
from common.protocol.messages import TransitionChunk
from common.protocol.provenance import chunk_on_its_key
from common.protocol.weights import weights_template
from common.runtime import Every, drain, fault_point, service_main

log = logging.getLogger("learner")


def main(cfg: Config, args: argparse.Namespace, stop: threading.Event) -> None:
    torch.set_num_threads(cfg.sac.torch_threads)
    run = cfg.run.name
    bus = Bus(cfg.zenoh, run, "learner", stop=stop, **cfg.bus_options())
    core = LearnerCore(cfg, bus.incarnation)
    # bounded: each stream (one per actor environment) has at most max_unacked_chunks in flight (a chunk
    # dropped here is not acknowledged, so it comes again)
    chunks = bus.subscribe_queue(keys.all_transitions(run), TransitionChunk,
                                 maxsize=4 * cfg.actors.envs * cfg.actors.max_unacked_chunks + 16, check=chunk_on_its_key)
    bus.follow("actor", core.streams, name=lambda instance: instance)   # an actor's token gone: its name is free
    potential = (LatestWeights(bus, keys.potential(run), "potential", weights_template(preference_model(cfg).state_dict()),
                               producer="potential_trainer") if cfg.uses_labels else None)
    bus.serve_latest(keys.policy(run), lambda: core.policy_msg)
    bus.serve_latest(keys.eval_policy(run), lambda: core.eval_msg)
    if potential is not None:
        potential.fetch()

    def ingest(chunk: TransitionChunk) -> None:
        problem = core.ingest(chunk)
        if problem is not None:
            bus.reject(chunk.stream, problem)

    def report(info: dict[str, float], updates_per_s: float) -> None:
        bus.metrics(core.env_steps, {**core.report(info, updates_per_s), "learner/dropped_chunks": float(bus.dropped)})

    reporting, updates_report = Every(cfg.run.report_every_s), core.sac.updates
    info: dict[str, float] = {}
    log.info("learner (%s) on %s: replay %d × %dpx (%s), batch %d, %.2f updates per env step", cfg.run.method,
             core.device, cfg.sac.replay_capacity, core.buffer.image_shape[0],
             core.buffer.folder or "in memory", cfg.sac.batch_size, cfg.sac.updates_per_step)
    try:
        while not bus.should_stop():
            fault_point("learner", "loop")
            w = potential.take_new() if potential is not None else None
            if w is not None:
                core.on_potential(w)
            # take every chunk that has arrived; wait briefly only when there is nothing to do
            idle = core.idle()
            drain(chunks, ingest, timeout_s=0.05 if idle else 0.0)
            if core.buffer.relabel_pending:
                done = core.relabel_slice()
                if done is not None:      # one metrics message per relabel, so every version's is on record
                    bus.metrics(*done)
            if core.can_update():
                info = core.update()
            snapshot = core.eval_snapshot()
            if snapshot is not None:
                bus.publish(keys.eval_policy(run), snapshot, block=True)
            if core.policy_due():
                bus.publish(keys.policy(run), core.policy())
            credit = core.credit(force=idle)
            if credit is not None:
                bus.publish(keys.credit(run), credit)
            if reporting.due():
                report(info, (core.sac.updates - updates_report) / reporting.elapsed_s)
                updates_report = core.sac.updates
            if core.claim_checkpoint():
                core.checkpoint()
    finally:
        report(info, float("nan"))   # final figures, so the summary sees the last updates
        if core.env_steps:
            core.checkpoint()
        core.buffer.close()
        log.info("stopping: %d env steps, %d updates, %d relabels", core.env_steps,
                 core.sac.updates, core.buffer.relabels)
        bus.close()


if __name__ == "__main__":
    service_main("learner", main)
