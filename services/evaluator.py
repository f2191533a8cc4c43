"""Evaluator: deterministic-policy episodes on the sparse reward, every ``eval.every_steps``.

Reports what the paper reports: the discounted return Σ_t γ^t r_t on the sparse ground-truth
reward, averaged over episodes, and the success rate (an episode succeeds if it reaches the
goal state at any step). No rendering: the policy acts on the state vector.
"""

from __future__ import annotations

import argparse
import logging
import threading

import numpy as np
import torch

from common import keys
from common.config import Config
from common.envs import TaskEnv
from common.runtime import fault_point, service_main
from common.sac import Actor
from common.transport import Bus, LatestWeights, weights_template

log = logging.getLogger("evaluator")


def evaluate(env: TaskEnv, pi: Actor, episodes: int, gamma: float) -> dict[str, float]:
    returns, discounted, successes = [], [], []
    for _ in range(episodes):
        obs, _, _ = env.reset()
        ret = disc = 0.0
        success, t = False, 0
        while True:
            step = env.step(pi.act(obs, deterministic=True))
            ret += step.reward
            disc += gamma ** t * step.reward
            success |= bool(step.success)
            t += 1
            obs = step.obs
            if step.terminated or step.truncated:
                break
        returns.append(ret)
        discounted.append(disc)
        successes.append(success)
    return {"eval/return_discounted": float(np.mean(discounted)), "eval/return": float(np.mean(returns)),
            "eval/success_rate": float(np.mean(successes))}


def main(cfg: Config, args: argparse.Namespace, stop: threading.Event) -> None:
    torch.set_num_threads(1)
    run = cfg.run.name
    env = TaskEnv(cfg.env.task, image_size=16, seed=cfg.run.seed + 10_007, render=False,
                  observation=cfg.env.observation)
    bus = Bus(cfg.zenoh, run, "evaluator", **cfg.bus_options())
    pi = Actor(env.obs_dim, env.act_dim, env.action_low, env.action_high, cfg.sac.hidden, cfg.sac.layers)
    source = LatestWeights(bus, keys.policy(run), "policy", weights_template(pi.state_dict()))
    source.fetch()
    next_at = cfg.eval.every_steps
    count = 0
    try:
        while not bus.should_stop(stop):
            fault_point("evaluator", "loop")
            w = source.take_new()
            if w is None or w.env_steps < next_at:
                stop.wait(0.2)
                continue
            pi.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in w.tensors.items()})
            result = evaluate(env, pi, cfg.eval.episodes, cfg.sac.gamma)
            count += 1
            result["eval/policy_version"] = float(w.version)
            result["eval/count"] = float(count)
            bus.metrics(w.env_steps, result)
            log.info("eval at %d env steps (policy v%d): discounted return %.3f, success %.2f",
                     w.env_steps, w.version, result["eval/return_discounted"], result["eval/success_rate"])
            next_at = (w.env_steps // cfg.eval.every_steps + 1) * cfg.eval.every_steps
    finally:
        env.close()
        bus.close()


if __name__ == "__main__":
    service_main("evaluator", main)
