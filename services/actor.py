"""Actor service: steps one environment with the newest policy π_θ; the shell around
``common.cores.actor.ChunkWriter``.

Algorithm 2, lines 1–6, the data-collection half: a_t ~ π_θ(·|s_t), collect s_{t+1}, the image
I_{t+1} and the sparse reward r_{t+1}. Until the learner publishes its first policy (after the
initial exploration steps) actions are uniform random. The chunking, bounded lag and re-sends are
the ChunkWriter's; this shell owns the environment, Zenoh, the waits and the metrics.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import threading
import time

import numpy as np
import torch

from common import keys
from common.config import Config, ConfigError
from common.cores.actor import ChunkWriter
from common.envs import TaskEnv
from common.messages import Credit, MessageRejected
from common.runtime import Every, drain, fault_point, service_main
from common.sac import Actor
from common.transport import Bus, LatestWeights
from common.weights import state_dict_of, weights_template

log = logging.getLogger("actor")


def join_config(run: str, router: str, credentials: str = "") -> Config:
    """The resolved config of a running run, fetched from its launcher through the router; logged in
    with this machine's ``credentials`` folder (zenoh.credentials), which the run's folder (on its
    own machine) is replaced by."""
    import tempfile

    from common.config import ZenohSettings, load_config
    from common.messages import RunInfo

    bus = Bus(ZenohSettings(connect=[router], credentials=credentials), "", "actor")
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
    if args.join:
        cfg = join_config(args.join, args.router, cfg.zenoh.credentials)
    torch.set_num_threads(cfg.actors.torch_threads)
    index = args.index
    actor_id = args.id or f"actor-{index}"
    if not actor_id.startswith("actor-"):     # its metrics key: the access control lets actors put under actor-… only
        raise ConfigError(f"--id {actor_id!r}: an actor's id starts with 'actor-'")
    run = cfg.run.name
    render = cfg.uses_labels             # sparse and dense need no images: no rendering cost
    env = TaskEnv(cfg.task_spec(), image_size=cfg.env.image_size, seed=cfg.run.seed * 1000 + index,
                  render=render, shadows=cfg.env.shadows, observation=cfg.env.observation)
    bus = Bus(cfg.zenoh, run, "actor", actor_id, stop=stop, **cfg.bus_options())
    key = keys.transitions(run, actor_id)
    a = cfg.actors
    writer = ChunkWriter(run, actor_id, bus.incarnation, a.chunk_steps, a.max_unacked_chunks, a.resend_after_s,
                         send=lambda payload: bus.put(key, payload, block=True))
    stream = f"{actor_id}/{bus.incarnation}"
    pi = Actor(env.obs_dim, env.act_dim, env.action_low, env.action_high, cfg.sac.hidden, cfg.sac.layers)
    policy_source = LatestWeights(bus, keys.policy(run), "policy", weights_template(pi.state_dict()), producer="learner")
    policy_source.fetch()
    policy_version = 0
    credit: queue.Queue[int] = queue.Queue()          # this stream's acked seq, from Zenoh's thread
    learner_up = threading.Event()
    learner = bus.follow("learner")      # one learner's Credit at a time (common/provenance.py)

    def on_credit(msg: Credit) -> None:
        problem = learner.admit("learner", msg.incarnation)
        if problem is not None:
            raise MessageRejected(f"credit: {problem}")
        credit.put(msg.acked.get(stream, -1))
        learner_up.set()

    bus.subscribe(keys.credit(run), Credit, on_credit)
    # Zenoh keeps nothing for late subscribers: a chunk put before the learner listens is lost until
    # its re-send (resend_after_s). The learner's first Credit says it listens.
    while not learner_up.wait(0.1) and not bus.should_stop():
        pass
    rng = np.random.default_rng(cfg.run.seed * 1000 + index)
    steps, waited = 0, 0.0
    obs, image, truth = env.reset()
    writer.reset(image, truth)
    reporting, steps_report = Every(cfg.run.report_every_s), 0
    log.info("%s: stepping %s (%s), images %s, publishing to %s", actor_id, cfg.env.task, cfg.run.method,
             f"{cfg.env.image_size}px" if render else "off", key)

    def wait_for_credit() -> float:
        """Block while too many chunks are unacked; re-send stale ones. Returns seconds waited."""
        t0 = time.monotonic()
        while True:
            drain(credit, writer.acked)
            if not writer.blocked or bus.should_stop():
                return time.monotonic() - t0
            for s in writer.resend_due():
                log.info("%s: chunk %d not acknowledged after %.0fs, sending again", actor_id, s, a.resend_after_s)
            time.sleep(0.002)

    try:
        while not bus.should_stop():
            fault_point("actor", "loop")
            weights = policy_source.take_new()
            if weights is not None:
                pi.load_state_dict(state_dict_of(weights))
                policy_version = weights.version
            if policy_version == 0:
                action = rng.uniform(env.action_low, env.action_high).astype(np.float32)  # initial exploration
            else:
                action = pi.act(obs, deterministic=False)                                # a_t ~ π_θ(·|s_t)
            step = env.step(action)
            full = writer.add(obs, action, step)
            steps += 1
            obs = step.obs
            if step.terminated or step.truncated:
                obs, image, truth = env.reset()
                writer.reset(image, truth)
            if full:
                writer.flush(policy_version)
                waited += wait_for_credit()
            if reporting.due():
                dt = reporting.elapsed_s
                bus.metrics(steps, {"actors/env_steps_per_s": (steps - steps_report) / dt,
                                    "actors/wait_fraction": min(1.0, waited / dt),
                                    "actors/policy_version": float(policy_version),
                                    "actors/resent_chunks": float(writer.resent)})
                steps_report, waited = steps, 0.0
    finally:
        log.info("%s: stopping after %d env steps", actor_id, steps)
        env.close()
        bus.close()


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--index", type=int, default=0, help="actor index: seeds its environment")
    parser.add_argument("--id", default=None, help="actor id, actor-… (default actor-<index>); unique within the run")
    parser.add_argument("--join", metavar="RUN", default=None,
                        help="join a running run: take its config from its launcher through --router "
                             "(logged in with zenoh.credentials=<folder> where the run uses credentials)")
    parser.add_argument("--router", default="tcp/127.0.0.1:7447", help="router endpoint for --join")


if __name__ == "__main__":
    service_main("actor", main, _args)
