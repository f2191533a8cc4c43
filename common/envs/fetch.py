"""The Gymnasium-Robotics Fetch tasks behind the backend interface (reach, push, slide, pick-and-place)."""

from __future__ import annotations

from typing import Any

import numpy as np

from common.envs.spec import FETCH, FETCH_PREFIX, TaskSpec, _fetch_name

# ----------------------------------------------------------------------------- Gymnasium-Robotics Fetch


FETCH_CAMERA = {"distance": 1.1, "azimuth": 160.0, "elevation": -40.0, "lookat": (1.3, 0.75, 0.42)}


class _Fetch:
    """A Fetch GoalEnv (``FetchPush-v4`` …). Sparse reward from ``info["is_success"]`` (its own test:
    ||achieved_goal − desired_goal|| < 0.05); dense reward −||achieved_goal − desired_goal|| (the
    ``Fetch…Dense-v4`` reward). Its TimeLimit is ``episode_steps`` (50 by default, as Gymnasium-Robotics';
    ``env.episode_steps``), and it never terminates. Camera (``FETCH_CAMERA``): a free camera nearer
    than the env's own (its ``DEFAULT_CAMERA_CONFIG`` at distance 2.5 leaves the table a sixth of the
    picture): 1.1 m from the table top's centre, azimuth 160°, elevation −40° — the whole table top (every
    object and goal position), the gripper and the arm's last links. The goal marker (site ``target0``,
    red) and the object's centre site are hidden with the others."""

    def __init__(self, spec: TaskSpec, seed: int, all_rules: bool = False):
        del all_rules    # one rule per task
        import gymnasium as gym
        import gymnasium_robotics
        import mujoco

        from common.envs.experts import FetchExpert

        gym.register_envs(gymnasium_robotics)
        base = _fetch_name(spec.env_name)
        if base is None or spec.truth_rule != FETCH[base][2]:
            raise ValueError(f"no Fetch task {spec.env_name!r} with rule {spec.truth_rule!r}; Fetch tasks: "
                             + ", ".join(f"{FETCH_PREFIX}{b}-v4 ({r})" for b, (_, _, r) in FETCH.items()))
        self.rule = spec.truth_rule
        self.env = gym.make(spec.env_name, max_episode_steps=spec.episode_steps, disable_env_checker=True)
        self.u = self.env.unwrapped
        if bool(self.u.has_object) != (self.rule == "goal-distance"):
            raise ValueError(f"{spec.env_name}: rule {self.rule!r} does not fit an env with"
                             f"{'' if self.u.has_object else 'out'} an object")
        self.model, self.data = self.u.model, self.u.data
        cam = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(self.model, cam)
        cam.distance, cam.azimuth, cam.elevation = FETCH_CAMERA["distance"], FETCH_CAMERA["azimuth"], FETCH_CAMERA["elevation"]
        cam.lookat[:] = FETCH_CAMERA["lookat"]
        self.camera: Any = cam
        self.seed: int | None = seed
        self.obs_dim, self.act_dim = FETCH[base][1], 4
        self.action_low = np.asarray(self.env.action_space.low, np.float32)
        self.action_high = np.asarray(self.env.action_space.high, np.float32)
        self.expert = FetchExpert(base)
        self.goal_obs: dict[str, np.ndarray] = {}     # the env's own observation dict of the current state

    def _flat(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        self.goal_obs = obs
        return np.concatenate([obs["observation"], obs["desired_goal"]])

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self.seed = int(seed)
        obs, _ = self.env.reset(seed=self.seed)    # seeds the env's generator once (per seed given)
        self.seed = None
        self.expert.reset()
        return self._flat(obs)

    def _obj_to_goal(self) -> float:
        return float(np.linalg.norm(self.goal_obs["achieved_goal"] - self.goal_obs["desired_goal"]))

    def step(self, action: np.ndarray):
        obs, _reward, _terminated, _truncated, info = self.env.step(np.asarray(action, np.float32))
        flat = self._flat(obs)
        return flat, -self._obj_to_goal(), bool(info["is_success"])

    def truth(self) -> dict[str, float]:
        o = self.goal_obs["observation"]
        if self.rule == "goal-distance":             # observation[0:3] the gripper, [3:6] the object
            grip = float(np.linalg.norm(o[0:3] - o[3:6]))
        elif self.rule == "goal-distance-gripper":   # Reach: the gripper is the achieved goal; no object
            grip = 0.0
        else:                                        # __init__ refused it already; never a guess
            raise ValueError(f"unknown Fetch truth rule {self.rule!r}")
        return {"obj_to_goal": self._obj_to_goal(), "grip_to_obj": grip}

    def candidates(self) -> dict[str, float]:
        return {self.rule: self._obj_to_goal()}

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        del obs     # the controller reads the env's own observation dict
        return self.expert.action(self.goal_obs)

    def close(self) -> None:
        self.env.close()


