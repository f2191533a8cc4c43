"""Actor: steps one environment with the newest policy π_θ and publishes transitions in chunks.

Algorithm 2, lines 1–6, the data-collection half: a_t ~ π_θ(·|s_t), collect s_{t+1}, the
image I_{t+1} and the sparse reward r_{t+1}. Until the learner publishes its first policy
(after the initial exploration steps) actions are uniform random.

Bounded lag: at most ``actors.max_unacked_chunks`` chunks may be in flight before the learner
has trained on them (the learner's Credit says which); then the actor waits. Unacked chunks
are re-sent after ``actors.resend_after_s`` — the learner drops duplicates — so a learner
restart loses nothing.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

import numpy as np
import torch
import zenoh

from common import keys
from common.config import Config
from common.envs import TaskEnv
from common.messages import Credit, TransitionChunk, encode
from common.runtime import fault_point, service_main
from common.sac import Actor
from common.transport import Bus, LatestWeights, weights_template

_BLOCK = zenoh.CongestionControl.BLOCK

log = logging.getLogger("actor")


class _Rows:
    """Rows of the chunk being filled."""

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self.obs, self.action, self.reward, self.dense, self.next_obs = [], [], [], [], []
        self.terminated, self.truncated, self.success, self.episode, self.start = [], [], [], [], []
        self.next_image, self.next_truth, self.start_images, self.start_truth = [], [], [], []

    def __len__(self) -> int:
        return len(self.obs)


def _truth(t: dict[str, float]) -> list[float]:
    return [t["obj_to_goal"], t["grip_to_obj"]]


def join_config(run: str, router: str) -> Config:
    """The resolved config of a running run, fetched from its launcher through the router."""
    import tempfile

    from common.config import ZenohSettings, load_config
    from common.messages import RunInfo

    bus = Bus(ZenohSettings(connect=[router]), "", "actor")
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
    return load_config("paper", [f.name], [f"zenoh.connect=[{router}]"])


def main(cfg: Config, args: argparse.Namespace, stop: threading.Event) -> None:
    if args.join:
        cfg = join_config(args.join, args.router)
    torch.set_num_threads(cfg.actors.torch_threads)
    index = args.index
    actor_id = args.id or f"actor-{index}"
    run = cfg.run.name
    render = cfg.uses_labels             # sparse and dense need no images: no rendering cost
    env = TaskEnv(cfg.env.task, image_size=cfg.env.image_size, seed=cfg.run.seed * 1000 + index,
                  render=render, shadows=cfg.env.shadows, observation=cfg.env.observation)
    no_image = np.zeros((0, 0, 3), np.uint8)
    bus = Bus(cfg.zenoh, run, "actor", actor_id, **cfg.bus_options())
    stream = f"{actor_id}/{bus.incarnation}"
    pi = Actor(env.obs_dim, env.act_dim, env.action_low, env.action_high, cfg.sac.hidden, cfg.sac.layers)
    policy_source = LatestWeights(bus, keys.policy(run), "policy", weights_template(pi.state_dict()))
    policy_source.fetch()
    policy_version = 0
    credit = {"acked": -1}
    credit_lock = threading.Lock()

    learner_up = threading.Event()

    def on_credit(msg: Credit) -> None:
        with credit_lock:
            credit["acked"] = max(credit["acked"], msg.acked.get(stream, -1))
        learner_up.set()

    bus.subscribe(keys.credit(run), Credit, on_credit)
    # Zenoh keeps nothing for late subscribers: a chunk put before the learner listens is lost until
    # its re-send (resend_after_s). The learner's first Credit says it listens.
    while not learner_up.wait(0.1) and not bus.should_stop(stop):
        pass
    rng = np.random.default_rng(cfg.run.seed * 1000 + index)
    key = keys.transitions(run, actor_id)
    outbox: dict[int, tuple[bytes, float]] = {}    # seq -> (payload, last sent)
    rows = _Rows()
    seq, episode, steps, waited = 0, 0, 0, 0.0
    obs, image, truth = env.reset()
    starting = True     # the next row opens an episode: its s-image is the reset image
    t_report, steps_report = time.monotonic(), 0
    log.info("%s: stepping %s (%s), images %s, publishing to %s", actor_id, cfg.env.task, cfg.run.method,
             f"{cfg.env.image_size}px" if render else "off", key)

    def flush() -> None:
        nonlocal seq
        chunk = TransitionChunk(
            run=run, actor=actor_id, incarnation=bus.incarnation, seq=seq, first_unacked=min(outbox, default=seq),
            policy_version=policy_version,
            obs=np.asarray(rows.obs, np.float32), action=np.asarray(rows.action, np.float32),
            reward=np.asarray(rows.reward, np.float32), dense_reward=np.asarray(rows.dense, np.float32),
            next_obs=np.asarray(rows.next_obs, np.float32), terminated=np.asarray(rows.terminated, bool),
            truncated=np.asarray(rows.truncated, bool), success=np.asarray(rows.success, bool),
            episode=np.asarray(rows.episode, np.int64), episode_start=np.asarray(rows.start, bool),
            next_image=np.stack(rows.next_image),
            start_images=np.stack(rows.start_images) if rows.start_images
            else np.zeros((0, *rows.next_image[0].shape), np.uint8),
            next_truth=np.asarray(rows.next_truth, np.float32),
            start_truth=np.asarray(rows.start_truth, np.float32).reshape(-1, 2))
        payload = encode(chunk)
        bus.session.put(key, payload, congestion_control=_BLOCK)
        outbox[seq] = (payload, time.monotonic())
        seq += 1
        rows.clear()

    def wait_for_credit() -> float:
        """Block while too many chunks are unacked; re-send stale ones. Returns seconds waited."""
        t0 = time.monotonic()
        while not bus.should_stop(stop):
            with credit_lock:
                acked = credit["acked"]
            for s in [s for s in outbox if s <= acked]:
                del outbox[s]
            if len(outbox) < cfg.actors.max_unacked_chunks:
                break
            now = time.monotonic()
            for s, (payload, sent) in list(outbox.items()):
                if now - sent > cfg.actors.resend_after_s:
                    log.info("%s: chunk %d not acknowledged after %.0fs, sending again", actor_id, s, now - sent)
                    bus.session.put(key, payload, congestion_control=_BLOCK)
                    outbox[s] = (payload, now)
            time.sleep(0.002)
        return time.monotonic() - t0

    try:
        while not bus.should_stop(stop):
            fault_point("actor", "loop")
            weights = policy_source.take_new()
            if weights is not None:
                pi.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in weights.tensors.items()})
                policy_version = weights.version
            if policy_version == 0:
                action = rng.uniform(env.action_low, env.action_high).astype(np.float32)  # initial exploration
            else:
                action = pi.act(obs, deterministic=False)                                # a_t ~ π_θ(·|s_t)
            step = env.step(action)
            rows.obs.append(obs)
            rows.action.append(action)
            rows.reward.append(step.reward)
            rows.dense.append(step.dense_reward)
            rows.next_obs.append(step.obs)
            rows.terminated.append(step.terminated)
            rows.truncated.append(step.truncated)
            rows.success.append(step.success)
            rows.episode.append(episode)
            rows.start.append(starting)
            if starting:
                rows.start_images.append(image if render else no_image)
                rows.start_truth.append(_truth(truth))
            rows.next_image.append(step.image if render else no_image)
            rows.next_truth.append(_truth(step.truth))
            starting = False
            steps += 1
            obs = step.obs
            if step.terminated or step.truncated:
                obs, image, truth = env.reset()
                episode += 1
                starting = True
            if len(rows) >= cfg.actors.chunk_steps:
                flush()
                waited += wait_for_credit()
            now = time.monotonic()
            if now - t_report >= 5.0:
                dt = now - t_report
                bus.metrics(steps, {"actors/env_steps_per_s": (steps - steps_report) / dt,
                                    "actors/wait_fraction": min(1.0, waited / dt),
                                    "actors/policy_version": float(policy_version)})
                t_report, steps_report, waited = now, steps, 0.0
    finally:
        log.info("%s: stopping after %d env steps", actor_id, steps)
        env.close()
        bus.close()


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--index", type=int, default=0, help="actor index: seeds its environment")
    parser.add_argument("--id", default=None, help="actor id (default actor-<index>); unique within the run")
    parser.add_argument("--join", metavar="RUN", default=None,
                        help="join a running run: take its config from its launcher through --router")
    parser.add_argument("--router", default="tcp/127.0.0.1:7447", help="router endpoint for --join")


if __name__ == "__main__":
    service_main("actor", main, _args)
