"""Franka Kitchen (Gymnasium-Robotics) behind the backend interface: microwave, light-switch, top-burner, with
the phase-machine expert of ``common.envs.experts``."""

from __future__ import annotations

from typing import Any

import numpy as np

from common.envs.experts import KitchenExpert
from common.envs.spec import TaskSpec

# ----------------------------------------------------------------------------- Franka Kitchen

# task -> (gymnasium_robotics task name, qpos indices, goal, handle/knob site, driven joint)
_KITCHEN = {
    "microwave": ("microwave", [22], [-0.75], "microhandle_site", "microwave"),
    "light-switch": ("light switch", [17, 18], [-0.69, -0.05], "light_site", "light_switch"),
    "top-burner": ("top burner", [15, 16], [-0.92, -0.01], "knob4_site", "knob_Joint_4"),
}
_KITCHEN_DONE_BELOW = 0.3   # gymnasium_robotics BONUS_THRESH: done when ||q − goal|| < 0.3


class _Kitchen:
    """FrankaKitchen-v1 with one task. Its own termination is switched off
    (``terminate_on_tasks_completed=False``); the goal test is recomputed here from ``qpos``."""

    def __init__(self, spec: TaskSpec, seed: int, all_rules: bool = False):
        del all_rules     # one rule only
        try:
            import gymnasium as gym
            import gymnasium_robotics
            from gymnasium_robotics.envs.franka_kitchen import franka_env, kitchen_env
        except ImportError as e:  # pragma: no cover — depends on the install
            raise ImportError("Franka Kitchen tasks need gymnasium-robotics: "
                              "reinstall the project (make install)") from e
        import mujoco

        gym.register_envs(gymnasium_robotics)
        if spec.name not in _KITCHEN or spec.truth_rule != "kitchen-joints":
            raise ValueError(f"no Franka Kitchen task {spec.name!r} with rule {spec.truth_rule!r}; "
                             f"Kitchen tasks: {', '.join(_KITCHEN)} (rule kitchen-joints)")
        rk_name, idx, goal, site, _joint = _KITCHEN[spec.name]
        # The paper's goal values must be the ones gymnasium_robotics tests against.
        assert np.allclose(kitchen_env.OBS_ELEMENT_INDICES[rk_name], idx)
        assert np.allclose(kitchen_env.OBS_ELEMENT_GOALS[rk_name], goal)
        assert kitchen_env.BONUS_THRESH == _KITCHEN_DONE_BELOW
        self.env = gym.make("FrankaKitchen-v1", tasks_to_complete=[rk_name],
                            max_episode_steps=spec.episode_steps,
                            terminate_on_tasks_completed=False, disable_env_checker=True)
        self.u = self.env.unwrapped
        self.model, self.data = self.u.model, self.u.data
        self.idx, self.goal = np.asarray(idx), np.asarray(goal, np.float64)
        self.site = self.model.site(site).id
        self.ee = self.model.site("end_effector").id
        self.expert = KitchenExpert(self.model, self.data, spec.name)
        cam = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(self.model, cam)
        cfg = franka_env.DEFAULT_CAMERA_CONFIG
        cam.distance, cam.azimuth, cam.elevation = cfg["distance"], cfg["azimuth"], cfg["elevation"]
        cam.lookat[:] = cfg["lookat"]
        self.camera: Any = cam
        self.seed: int | None = seed
        self.obs_dim, self.act_dim = 59, 9
        self.action_low = np.asarray(self.env.action_space.low, np.float32)
        self.action_high = np.asarray(self.env.action_space.high, np.float32)

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self.seed = int(seed)
        obs, _ = self.env.reset(seed=self.seed)   # seeds the observation noise once (per seed given)
        self.seed = None
        self.expert.reset()
        return obs["observation"]

    def _obj_to_goal(self) -> float:
        return float(np.linalg.norm(self.data.qpos[self.idx] - self.goal))

    def step(self, action: np.ndarray):
        obs, _reward, _terminated, _truncated, _info = self.env.step(np.asarray(action, np.float64))
        t = self.truth()
        dense = -t["grip_to_obj"] - t["obj_to_goal"]
        return obs["observation"], dense, t["obj_to_goal"] < _KITCHEN_DONE_BELOW

    def truth(self) -> dict[str, float]:
        grip = float(np.linalg.norm(self.data.site_xpos[self.ee] - self.data.site_xpos[self.site]))
        return {"obj_to_goal": self._obj_to_goal(), "grip_to_obj": grip}

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        del obs  # the scripted controller reads the simulator state
        return self.expert.action()

    def candidates(self) -> dict[str, float]:
        return {"kitchen-joints": self._obj_to_goal()}

    def close(self) -> None:
        self.env.close()


