"""Actor service: steps ``actors.envs_per_actor`` environments with the newest policy π_θ; the shell
around ``common.cores.actor.VecActor``.

Algorithm 2, lines 1–6, the data-collection half: a_t ~ π_θ(·|s_t), collect s_{t+1}, the image
I_{t+1} and the sparse reward r_{t+1}. Until the learner publishes its first policy (after the
initial exploration steps) actions are uniform random. The stepping (one batched policy forward for
all the environments), the chunking, bounded lag and re-sends are the core's, each environment its
own stream; this shell owns the environments, Zenoh, the waits and the metrics.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import threading
import time

import torch

from common.algo.sac_nets import Actor
from common.bus.transport import Bus, LatestWeights
from common.config import Config, ConfigError
from common.cores.actor import ChunkWriter, VecActor, env_seeds
from common.envs import TaskEnv
from common.protocol import keys
from common.protocol.messages import Credit, MessageRejected
from common.protocol.weights import state_dict_of, weights_template
from common.runtime import Every, drain, fault_point, service_main

log = logging.getLogger("actor")


def join_config(run: str, router: str, credentials: str = "", actor_id: str = "actor-0") -> Config:
    """The resolved config of a running run, fetched from its launcher through the router; logged in
    with this machine's ``credentials`` folder (zenoh.credentials), which the run's folder (on its
    own machine) is replaced by; an actor logs in as its own id (``actor_id``)."""
    import tempfile

    from common.config import ZenohSettings, load_config
    from common.protocol.messages import RunInfo

    bus = Bus(ZenohSettings(connect=[router], credentials=credentials), "", "actor", actor_id)
    try:
        for attempt in range(30):
            info = bus.request(keys.run_info(run), None, RunInfo, timeout_s=2.0)
            if info is not None:
                break
            log.info("waiting for run %r at %s (%d)...", run, router, attempt + 1)
            time.sleep(1.0)
        else:
            raise SystemExit(f"error: no run {run!r} answers at {router}")
    finally:
        bus.close()
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as f:
        f.write(info.config_yaml)
    return load_config("paper", [f.name], [f"zenoh.connect=[{router}]", f"zenoh.credentials={json.dumps(credentials)}"])


def main(cfg: Config, args: argparse.Namespace, stop: threading.Event) -> None:
    index = args.index
    actor_id = args.id or f"actor-{index}"
    if not actor_id.startswith("actor-"):     # its metrics key: the access control lets actors put under actor-… only
        raise ConfigError(f"--id {actor_id!r}: an actor's id starts with 'actor-'")
    if args.join:
        cfg = join_config(args.join, args.router, cfg.zenoh.credentials, actor_id)
    torch.set_num_threads(cfg.actors.torch_threads)
    run = cfg.run.name
    render = cfg.uses_labels             # sparse and dense need no images: no rendering cost
    a = cfg.actors
    seeds = env_seeds(cfg.run.seed, index, a.envs_per_actor)    # those of single-env actors index·n … index·n + n − 1
    envs = [TaskEnv(cfg.task_spec(), image_size=cfg.env.image_size, seed=seed, render=render,
                    shadows=cfg.env.shadows, observation=cfg.env.observation) for seed in seeds]
    bus = Bus(cfg.zenoh, run, "actor", actor_id, stop=stop, **cfg.bus_options())
    key = keys.transitions(run, actor_id)
    writers = [ChunkWriter(run, actor_id, bus.incarnation, a.chunk_steps, a.max_unacked_chunks, a.resend_after_s,
                           send=lambda payload: bus.put(key, payload, block=True), env=i) for i in range(len(envs))]
    env = envs[0]
    pi = Actor(env.obs_dim, env.act_dim, env.action_low, env.action_high, cfg.sac.hidden, cfg.sac.layers)
    core = VecActor(envs, writers, seeds, pi)
    policy_source = LatestWeights(bus, keys.policy(run), "policy", weights_template(pi.state_dict()), producer="learner")
    policy_source.fetch()
    policy_version = 0
    credit: queue.Queue[dict[str, int]] = queue.Queue()     # the learner's acks (stream -> seq), from Zenoh's thread
    learner_up = threading.Event()
    learner = bus.follow("learner")      # one learner's Credit at a time (common/protocol/provenance.py)

    def on_credit(msg: Credit) -> None:
        problem = learner.admit("learner", msg.incarnation)
        if problem is not None:
            raise MessageRejected(f"credit: {problem}")
        credit.put(msg.acked)
        learner_up.set()

    bus.subscribe(keys.credit(run), Credit, on_credit)
    # Zenoh keeps nothing for late subscribers: a chunk put before the learner listens is lost until
    # its re-send (resend_after_s). The learner's first Credit says it listens.
    while not learner_up.wait(0.1) and not bus.should_stop():
        pass
    waited = 0.0
    core.reset()
    reporting, steps_report = Every(cfg.run.report_every_s), 0
    log.info("%s: stepping %d × %s (%s, seeds %s), images %s, publishing to %s", actor_id, core.n, cfg.env.task,
             cfg.run.method, ", ".join(map(str, seeds)), f"{cfg.env.image_size}px" if render else "off", key)

    def wait_for_credit() -> float:
        """Block while a stream has too many chunks unacked; re-send stale ones. Returns seconds waited."""
        t0 = time.monotonic()
        while True:
            drain(credit, core.acked)
            if not core.blocked or bus.should_stop():
                return time.monotonic() - t0
            for stream, s in core.resend_overdue():
                log.info("%s: chunk %d of %s not acknowledged after %.0fs, sending again", actor_id, s, stream,
                         a.resend_after_s)
            time.sleep(0.002)

    try:
        while not bus.should_stop():
            fault_point("actor", "loop")
            weights = policy_source.take_new()
            if weights is not None:
                pi.load_state_dict(state_dict_of(weights))
                policy_version = weights.version
            # a_t ~ π_θ(·|s_t) for every environment (uniform random before the first policy), one step each
            if core.step(policy_version):
                core.flush(policy_version)
                waited += wait_for_credit()
            if reporting.due():
                dt = reporting.elapsed_s
                bus.metrics(core.steps, {"actors/env_steps_per_s": (core.steps - steps_report) / dt,
                                         "actors/wait_fraction": min(1.0, waited / dt),
                                         "actors/policy_version": float(policy_version),
                                         "actors/resent_chunks": float(core.resent)})
                steps_report, waited = core.steps, 0.0
    finally:
        log.info("%s: stopping after %d env steps", actor_id, core.steps)
        for e in envs:
            e.close()
        bus.close()


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--index", type=int, default=0,
                        help="actor index: seeds its environments (with actors.envs_per_actor = n, those of the "
                             "single-env actors index·n … index·n + n − 1)")
    parser.add_argument("--id", default=None, help="actor id, actor-… (default actor-<index>); unique within the run; "
                                                   "with credentials it is the login, actor-<i> (actor-<i>.json)")
    parser.add_argument("--join", metavar="RUN", default=None,
                        help="join a running run: take its config from its launcher through --router "
                             "(logged in with zenoh.credentials=<folder> where the run uses credentials)")
    parser.add_argument("--router", default="tcp/127.0.0.1:7447", help="router endpoint for --join")


if __name__ == "__main__":
    service_main("actor", main, _args)
