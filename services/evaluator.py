"""Evaluator service: deterministic-policy episodes on the sparse reward, every ``eval.every_steps``.

The shell around ``common.cores.evaluator``: it takes the learner's evaluation snapshots — a policy
at exactly each multiple of ``eval.every_steps`` and at the budget (``pbrs/<run>/weights/eval``) —
from a bounded queue, every one in order, evaluates each and reports what the paper reports
(discounted sparse return and success rate, and each episode's) at the snapshot's env step.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading

import torch

from common.algo.sac_nets import Actor
from common.bus.transport import Bus
from common.config import Config
from common.cores.evaluator import EVAL_SEED_OFFSET, EvalSchedule, eval_steps, evaluate
from common.cores.video import record_video
from common.durable import save_atomic
from common.envs import TaskEnv
from common.protocol import keys
from common.protocol.messages import Weights
from common.protocol.weights import check_weights, state_dict_of, weights_template
from common.runtime import fault_point, service_main

log = logging.getLogger("evaluator")


def video_due(settings, env_steps: int, final: bool) -> bool:
    """``eval.video``: a video at the final evaluation; with ``eval.video_every`` also at its multiples."""
    if not settings.video:
        return False
    every = settings.video_every
    return final or (every is not None and env_steps % every == 0)


def main(cfg: Config, args: argparse.Namespace, stop: threading.Event) -> None:
    torch.set_num_threads(1)
    run = cfg.run.name
    env = TaskEnv(cfg.task_spec(), image_size=16, seed=cfg.run.seed + EVAL_SEED_OFFSET, render=False,
                  observation=cfg.env.observation)
    bus = Bus(cfg.zenoh, run, "evaluator", stop=stop, **cfg.bus_options())
    pi = Actor(env.obs_dim, env.act_dim, env.action_low, env.action_high, cfg.sac.hidden, cfg.sac.layers)
    template = weights_template(pi.state_dict())
    key = keys.eval_policy(run)
    # room for every snapshot of the run (and a restarted learner's repeats): none is dropped
    snapshots: queue.Queue[Weights] = bus.subscribe_queue(
        key, Weights, maxsize=len(eval_steps(cfg.eval.every_steps, cfg.run.steps)) + 8)
    learner = bus.follow("learner")      # snapshots of one learner at a time (common/protocol/provenance.py)
    newest = bus.request(key, None, Weights, timeout_s=2.0)     # a restarted evaluator: the one it may have missed
    schedule = EvalSchedule()

    def run_eval(w: Weights) -> None:
        problem = check_weights(w, "policy", template) or learner.admit("learner", w.incarnation)
        if problem is not None:
            bus.reject(key, problem)
            return
        if not schedule.due(w.env_steps):      # evaluated already
            return
        pi.load_state_dict(state_dict_of(w))
        result, episodes = evaluate(env, pi, cfg.eval.episodes, cfg.sac.gamma, cfg.run.seed)
        schedule.done(w.env_steps)
        final = w.env_steps >= cfg.run.steps
        if final:              # the final snapshot, for `make eval` (the learner may train on after it)
            save_atomic({"policy": pi.state_dict(), "env_steps": w.env_steps, "version": w.version,
                         "result": result}, cfg.files.final_policy)
        for values in episodes:                # one row per episode in metrics.csv, at the snapshot's step
            bus.metrics(w.env_steps, values, block=True, with_rejected=False)
        # the final video before the final figures: the launcher waits for those (up to eval.final_wait_s) and
        # then stops the run, and a video still being drawn would outlast the services' stop grace; the
        # others after, so that no evaluation's figures wait on a video
        if final:
            video(w)
        result["eval/policy_version"] = float(w.meta.get("policy_version", w.version))
        result["eval/updates"] = float(w.meta.get("updates", 0))
        result["eval/count"] = float(schedule.count)
        result["eval/snapshots_dropped"] = float(bus.dropped)
        bus.metrics(w.env_steps, result, block=True)
        log.info("eval at %d env steps (%s updates): discounted return %.3f, success %.2f", w.env_steps,
                 w.meta.get("updates", "?"), result["eval/return_discounted"], result["eval/success_rate"])
        if not final:
            video(w)

    def video(w: Weights) -> None:
        if not video_due(cfg.eval, w.env_steps, w.env_steps >= cfg.run.steps):
            return
        try:
            path, frames, _ = record_video(cfg, pi, cfg.files.videos / f"eval-{w.env_steps:08d}",
                                           tensorboard=cfg.files.tensorboard_videos, step=w.env_steps)
            log.info("video of evaluation episode 0 at %d env steps: %s (%d frames)", w.env_steps, path, frames)
        except Exception as e:  # noqa: BLE001 — a video is a view of the run: its failure is logged, not fatal
            log.error("no video at %d env steps: %s: %s", w.env_steps, type(e).__name__, e)

    try:
        if newest is not None:
            run_eval(newest)
        while not bus.should_stop():
            fault_point("evaluator", "loop")
            try:
                w = snapshots.get(timeout=0.2)
            except queue.Empty:
                continue
            run_eval(w)
    finally:
        env.close()
        bus.close()


if __name__ == "__main__":
    service_main("evaluator", main)
