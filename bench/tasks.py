"""Env steps/s (no render) and render fps (84 px and 300 px) of tasks, as the actors run them.

    python bench/tasks.py                          # the five tasks below
    python bench/tasks.py --tasks fetch-slide-v4 metaworld-hammer-v3 --steps 1000 --frames 100

Each task is a ``TaskEnv`` as an actor builds it (markers hidden, shadows and antialiasing off,
MUJOCO_GL=egl unless set): ``steps`` random-action ``env.step`` calls without images (resets at each
episode end not counted), then ``frames`` renders of the current state at each size (one renderer
per size, after a few warm-up frames). The worked example (``user``) is docs/tasks.md's
examples/point_reach.py, built through the config as ``make up`` builds it. One process, one core;
on a shared machine the figures move with the load, so run it twice.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

from common.config import load_config  # noqa: E402
from common.envs import TaskEnv  # noqa: E402

DEFAULT_TASKS = ("metaworld-hammer-v3", "metaworld-sweep-into-v3", "fetch-reach-v4", "fetch-push-v4", "user")
USER_EXAMPLE = ["env.entry_point=examples.point_reach:PointReachEnv", "env.episode_steps=100", "env.camera=top",
                "env.goal=Move the blue ball onto the green pad.", "env.success=examples.point_reach:success",
                "env.truth=examples.point_reach:truth"]


def spec_for(task: str):
    args = USER_EXAMPLE if task == "user" else [f"env.task={task}", "env.goal=(bench)"]
    return load_config("paper", overrides=args).task_spec()


def steps_per_s(task: str, steps: int) -> float:
    with TaskEnv(spec_for(task), image_size=16, seed=0, render=False) as env:
        rng = np.random.default_rng(0)
        env.reset(seed=0)
        elapsed, done = 0.0, 0
        while done < steps:
            t0 = time.perf_counter()
            s = env.step(rng.uniform(-1, 1, env.act_dim).astype(np.float32))
            elapsed += time.perf_counter() - t0
            done += 1
            if s.truncated:
                env.reset()
    return steps / elapsed


def render_fps(task: str, size: int, frames: int) -> float:
    with TaskEnv(spec_for(task), image_size=size, seed=0, render=True, step_images=False) as env:
        env.reset(seed=0)
        for _ in range(3):
            env.render()
        t0 = time.perf_counter()
        for _ in range(frames):
            env.render()
        return frames / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--frames", type=int, default=60)
    args = ap.parse_args(argv)
    print(f"{'task':26} {'env steps/s':>12} {'render fps 84px':>16} {'render fps 300px':>17}", flush=True)
    for task in args.tasks:
        sps = steps_per_s(task, args.steps)
        f84 = render_fps(task, 84, args.frames)
        f300 = render_fps(task, 300, args.frames)
        label = "user (examples.point_reach)" if task == "user" else task
        print(f"{label:26} {sps:12.0f} {f84:16.1f} {f300:17.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
