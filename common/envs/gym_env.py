"""``PBRSEnv``: a task of this project as a standard ``gymnasium.Env``.

    from common.envs.gym_env import PBRSEnv
    env = PBRSEnv("metaworld-reach-v3", goal="Reach the red goal.", render_mode="rgb_array")
    obs, info = env.reset(seed=0)                  # the same seed, the same episode
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    frame = env.render()                           # (image_size, image_size, 3) uint8, markers hidden
    # or, registered on import:  gymnasium.make("PBRS/Task-v0", task="microwave", render_mode="rgb_array")

It is ``common.envs.TaskEnv`` (the services' interface) under Gymnasium's API, with the same
episode structure: the sparse reward (1 in every goal state), ``terminated`` always False,
``truncated`` at the task's ``episode_steps`` (500 Meta-World, 280 Kitchen) — so no TimeLimit
wrapper is needed. ``info`` holds ``truth`` (the oracle's privileged state), ``success``,
``dense_reward`` (the paper's dense baseline; after reset: absent), ``goal`` (the goal text, None
if not given) and, with ``image_in_info=True``, ``image`` (the render of the new state).
Seeding: ``reset(seed=s)`` gives the same episode every time, in this env and in any made with
the same arguments. (The constructor's ``seed`` picks Meta-World's set of 50 object positions,
MT1's, that the resets draw from, and seeds the first reset when ``reset()`` gets none.)
Standard wrappers apply as to any env: ``gymnasium.wrappers.RecordEpisodeStatistics``,
``AddRenderObservation`` (pixels as the observation), ``RecordVideo`` (needs ``render_mode``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from common.envs.spec import TaskSpec, task_spec
from common.envs.task_env import TaskEnv

_FPS = {"metaworld": 80, "kitchen": 10, "fetch": 25, "user": 30}    # the wrapped envs' own render_fps (user: a guess)


class PBRSEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(self, task: "str | TaskSpec", *, goal: str | None = None, render_mode: str | None = None,
                 image_size: int | None = None, observation: str = "paper", hide_markers: bool = True,
                 shadows: bool = False, image_in_info: bool = False, seed: int = 0):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}; one of None, 'rgb_array'")
        spec = task if isinstance(task, TaskSpec) else task_spec(task, goal)   # a TaskSpec: spec_of(cfg.env)
        self.render_mode = render_mode
        self.image_in_info = bool(image_in_info)
        size = spec.default_image_size if image_size is None else image_size
        draws = render_mode == "rgb_array" or self.image_in_info
        self.task = TaskEnv(task, goal=goal, image_size=size, seed=seed, render=draws,
                            hide_markers=hide_markers, shadows=shadows, observation=observation,
                            step_images=self.image_in_info)
        self.spec_task = self.task.spec
        self.metadata = {**type(self).metadata, "render_fps": _FPS[spec.family]}
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.task.obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(self.task.action_low.astype(np.float32),
                                           self.task.action_high.astype(np.float32), dtype=np.float32)

    def _info(self, truth: dict[str, float], image: np.ndarray | None, **extra: Any) -> dict[str, Any]:
        info: dict[str, Any] = {"truth": dict(truth), "goal": self.spec_task.goal, **extra}
        if self.image_in_info:
            info["image"] = image
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        obs, image, truth = self.task.reset(seed=seed)
        return obs, self._info(truth, image, success=False)

    def step(self, action):
        s = self.task.step(action)
        info = self._info(s.truth, s.image, success=s.success, dense_reward=s.dense_reward)
        return s.obs, s.reward, s.terminated, s.truncated, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("PBRSEnv.render() without render_mode: make it with render_mode='rgb_array'")
            return None
        return self.task.render()

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        """The task's scripted expert (``TaskEnv.expert_action``)."""
        return self.task.expert_action(obs)

    def close(self) -> None:
        self.task.close()
        super().close()


ENV_ID = "PBRS/Task-v0"
if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="common.envs.gym_env:PBRSEnv")
