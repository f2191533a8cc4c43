"""Hooks and a tiny pure-numpy env for tests/test_user_env.py (imported by module:function paths)."""

import gymnasium as gym
import numpy as np


def truth_raises(env, obs, info):
    raise ZeroDivisionError("the hook's own bug")


def success_raises(env, obs, info):
    raise KeyError("no such thing")


def truth_wrong_type(env, obs, info):
    return {"obj_to_goal": 1.0}          # a dict, not (obj_to_goal, grip_to_obj)


def truth_negative(env, obs, info):
    return (-1.0, 0.0)


def success_wrong_type(env, obs, info):
    return 1.0                           # a float, not a bool


NOT_CALLABLE = 3


class LineEnv(gym.Env):
    """A dot on a line that moves by the action; the goal is x = 0.8. Draws itself (no MuJoCo)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode=None, width=40):
        self.render_mode, self.width = render_mode, width
        self.observation_space = gym.spaces.Dict({"x": gym.spaces.Box(-1, 1, (1,), np.float32),
                                                  "goal": gym.spaces.Box(-1, 1, (1,), np.float32)})
        self.action_space = gym.spaces.Box(-0.1, 0.1, (1,), np.float32)
        self.x = 0.0

    def _obs(self):
        return {"x": np.array([self.x], np.float32), "goal": np.array([0.8], np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-0.5, 0.5))
        return self._obs(), {}

    def step(self, action):
        self.x = float(np.clip(self.x + float(action[0]), -1, 1))
        return self._obs(), -abs(self.x - 0.8), False, False, {"is_success": abs(self.x - 0.8) < 0.05}

    def render(self):
        image = np.full((20, self.width, 3), 255, np.uint8)
        image[:, int((self.x + 1) / 2 * (self.width - 1))] = (0, 0, 255)
        return image


def line_truth(env, obs, info):
    return abs(float(obs["x"][0]) - 0.8), 0.0


class EndsEarly(LineEnv):
    def step(self, action):
        obs, r, _, _, info = super().step(action)
        return obs, r, True, False, info
