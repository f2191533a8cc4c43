"""The one interface every family's backend implements: what ``TaskEnv`` asks of Meta-World, Kitchen, Fetch
and a user's env. ``TaskEnv`` owns the episode structure (the sparse reward, truncation, images); a backend
only steps its simulator and reports the privileged truth."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np


class EnvBackend(Protocol):
    """Made as ``Backend(spec, seed, all_rules=False)`` (``common.envs.task_env._BACKENDS``)."""

    act_dim: int
    obs_dim: int
    action_low: np.ndarray
    action_high: np.ndarray
    model: Any                 # the MuJoCo model, or None for a user's env that draws itself
    data: Any                  # the MuJoCo data the renderer draws
    camera: Any                # the camera the renderer uses (a name or a mujoco.MjvCamera)

    def reset(self, seed: int | None = None) -> np.ndarray: ...
    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]: ...   # obs, dense reward, success
    def truth(self) -> dict[str, float]: ...                                       # obj_to_goal, grip_to_obj
    def candidates(self) -> dict[str, float]: ...                                  # obj_to_goal under every rule
    def expert_action(self, obs: np.ndarray) -> np.ndarray: ...
    def close(self) -> None: ...
