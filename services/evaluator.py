"""Evaluator service: deterministic-policy episodes on the sparse reward, every ``eval.every_steps``.

The shell around ``common.cores.evaluator``: it takes the newest policy π_θ over Zenoh, evaluates
it when the schedule says so, and reports what the paper reports (discounted sparse return and
success rate) at the policy's env step.
"""

from __future__ import annotations

import argparse
import logging
import threading

import torch

from common import keys
from common.config import Config
from common.cores.evaluator import EvalSchedule, evaluate
from common.envs import TaskEnv
from common.runtime import fault_point, service_main
from common.sac import Actor
from common.transport import Bus, LatestWeights
from common.weights import state_dict_of, weights_template

log = logging.getLogger("evaluator")


def main(cfg: Config, args: argparse.Namespace, stop: threading.Event) -> None:
    torch.set_num_threads(1)
    run = cfg.run.name
    env = TaskEnv(cfg.env.task, image_size=16, seed=cfg.run.seed + 10_007, render=False,
                  observation=cfg.env.observation)
    bus = Bus(cfg.zenoh, run, "evaluator", stop=stop, **cfg.bus_options())
    pi = Actor(env.obs_dim, env.act_dim, env.action_low, env.action_high, cfg.sac.hidden, cfg.sac.layers)
    source = LatestWeights(bus, keys.policy(run), "policy", weights_template(pi.state_dict()))
    source.fetch()
    schedule = EvalSchedule(cfg.eval.every_steps)
    try:
        while not bus.should_stop():
            fault_point("evaluator", "loop")
            w = source.take_new()
            if w is None or not schedule.due(w.env_steps):
                stop.wait(0.2)
                continue
            pi.load_state_dict(state_dict_of(w))
            result = evaluate(env, pi, cfg.eval.episodes, cfg.sac.gamma)
            schedule.done(w.env_steps)
            result["eval/policy_version"] = float(w.version)
            result["eval/count"] = float(schedule.count)
            bus.metrics(w.env_steps, result)
            log.info("eval at %d env steps (policy v%d): discounted return %.3f, success %.2f",
                     w.env_steps, w.version, result["eval/return_discounted"], result["eval/success_rate"])
    finally:
        env.close()
        bus.close()


if __name__ == "__main__":
    service_main("evaluator", main)
