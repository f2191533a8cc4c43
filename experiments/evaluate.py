"""Evaluate a run's saved policy again, with the evaluator's own code and episodes.

    python -m experiments.evaluate runs/<RUN> [--episodes N] [--checkpoint final|learner] [--video]
    make eval RUN=<RUN> [EPISODES=N] [VIDEO=1]

``final`` (the default): ``checkpoints/eval-policy-final.pt``, the snapshot the run's evaluation at its budget
evaluated — the same episodes (``common.cores.evaluator.episode_seed``) give the same return and success.
``learner``: the policy in the learner's last checkpoint (``checkpoints/learner.pt``; it may have trained past
the final evaluation). The policy acts on the state, as in the run; ``--video`` also writes one episode's
video (``eval-episode0.mp4``, or ``.gif`` where no MP4 encoder is installed) into the run's folder.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from common.algo.sac_nets import Actor
from common.config import ConfigError, load_config
from common.cores.evaluator import EVAL_SEED_OFFSET, evaluate
from common.durable import UnreadableFile, read_checked
from common.envs import TaskEnv
from common.run_dir import RunDir


def policy_state(run_dir: Path, which: str) -> tuple[dict, str]:
    """The policy's state dict from ``run_dir``'s checkpoints, and what it is (for the report)."""
    load = lambda p: torch.load(p, map_location="cpu", weights_only=False)    # noqa: E731
    if which == "final":
        path = RunDir(run_dir).final_policy
        if not path.exists():
            raise FileNotFoundError(f"{path}: no evaluation at the budget was saved (an unfinished run, or one "
                                    f"from before this file existed): --checkpoint learner takes the learner's")
        state = read_checked(path, load, "the final evaluation's policy")
        return state["policy"], f"the policy evaluated at {state['env_steps']} env steps (v{state['version']})"
    path = RunDir(run_dir).learner_checkpoint
    if not path.exists():
        raise FileNotFoundError(f"{path}: the learner saved no checkpoint in this run")
    state = read_checked(path, load, "the learner's checkpoint")
    return state["sac"]["actor"], f"the learner's checkpoint at {state['env_steps']} env steps"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.evaluate", description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="the run's folder, runs/<RUN>")
    ap.add_argument("--episodes", type=int, default=None, help="episodes (default: the run's eval.episodes)")
    ap.add_argument("--checkpoint", choices=("final", "learner"), default="final")
    ap.add_argument("--video", action="store_true", help="also write episode 0's video into the run's folder")
    a = ap.parse_args(argv)
    try:
        cfg = load_config("paper", [RunDir(a.run).run_config()])
        state, what = policy_state(a.run, a.checkpoint)
    except (ConfigError, FileNotFoundError, UnreadableFile) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    episodes = a.episodes or cfg.eval.episodes
    env = TaskEnv(cfg.task_spec(), image_size=16, seed=cfg.run.seed + EVAL_SEED_OFFSET, render=False,
                  observation=cfg.env.observation)             # as the evaluator makes it
    pi = Actor(env.obs_dim, env.act_dim, env.action_low, env.action_high, cfg.sac.hidden, cfg.sac.layers)
    pi.load_state_dict(state)
    try:
        result, _ = evaluate(env, pi, episodes, cfg.sac.gamma, cfg.run.seed)
    finally:
        env.close()
    out = {"run": cfg.run.name, "policy": what, "episodes": episodes, **result}
    if a.video:
        from common.cores.video import record_video

        path, frames, _ = record_video(cfg, pi, a.run / "eval-episode0")
        out["video"], out["video_frames"] = str(path), frames
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
