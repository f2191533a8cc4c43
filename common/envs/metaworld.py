"""Meta-World v3 behind the backend interface (``common.envs.backend.EnvBackend``): the paper's four tasks and
any v3 task, its camera (``corner3`` turned upright), its truth rules and its scripted expert."""

from __future__ import annotations

from typing import Any

import numpy as np

from common.envs.experts import MetaWorldExpert
from common.envs.spec import RULES_BY_FAMILY, TaskSpec

# ----------------------------------------------------------------------------- Meta-World

_MW_CAMERA = "corner3"


class _MetaWorld:
    """Meta-World v3 through ``Meta-World/MT1``: each reset draws one of MT1's 50 seeded object
    positions (its RandomTaskSelectWrapper), so positions change every episode, reproducibly."""

    def __init__(self, spec: TaskSpec, seed: int, all_rules: bool = False):
        import gymnasium as gym
        import metaworld  # noqa: F401 — registers Meta-World/MT1
        import mujoco

        if spec.truth_rule not in RULES_BY_FAMILY["metaworld"]:
            raise ValueError(f"task {spec.name!r}: {spec.truth_rule!r} is not a Meta-World truth rule")
        self.rule = spec.truth_rule
        self.track_reported = all_rules or self.rule == "mw-reported"
        self.env = gym.make("Meta-World/MT1", env_name=spec.env_name, seed=seed,
                            disable_env_checker=True)
        self.u = self.env.unwrapped
        self.model, self.data = self.u.model, self.u.data
        # corner3 is defined upside down (for mujoco-py's flipped buffers): turn it 180° about
        # its optical axis, q ← q ⊗ (0, 0, 0, 1).
        cam = self.model.camera(_MW_CAMERA).id
        q = np.empty(4)
        mujoco.mju_mulQuat(q, self.model.cam_quat[cam].copy(), np.array([0.0, 0.0, 0.0, 1.0]))
        self.model.cam_quat[cam] = q
        self.camera: Any = _MW_CAMERA
        self.name = spec.name
        self.reported: float | None = None     # info["obj_to_target"] of the current state
        self.obs_dim, self.act_dim = 39, 4
        self.action_low = np.asarray(self.env.action_space.low, np.float32)
        self.action_high = np.asarray(self.env.action_space.high, np.float32)
        self._expert: MetaWorldExpert | None = None    # made on first use (some tasks have none)
        self.env_name = spec.env_name

    @property
    def expert(self) -> MetaWorldExpert:
        if self._expert is None:
            self._expert = MetaWorldExpert(self.env_name, self.action_low, self.action_high)
        return self._expert

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            # MT1's task sampler draws the object positions from the env's generator BEFORE it passes
            # the seed on: seed the generator first, so that reset(seed=s) always gives the same episode.
            from gymnasium.utils import seeding

            self.u._np_random, _ = seeding.np_random(int(seed))
        obs, _ = self.env.reset(seed=seed)
        self.reported = self._reported_now(obs) if self.track_reported else None
        return obs

    def _reported_now(self, obs: np.ndarray) -> float:
        """info["obj_to_target"] of the state just reset into, from the env's own evaluate_state (as
        a step computes it); attributes that compute_reward sets on the way are put back."""
        u = self.u
        saved = dict(vars(u))
        try:
            _, info = u.evaluate_state(np.asarray(obs, np.float64), np.zeros(self.act_dim, np.float32))
        finally:
            vars(u).clear()
            vars(u).update(saved)
        return float(info["obj_to_target"])

    def step(self, action: np.ndarray):
        obs, reward, _terminated, _truncated, info = self.env.step(action)
        if self.track_reported:
            self.reported = float(info["obj_to_target"])
        return obs, float(reward), bool(info["success"])

    def candidates(self) -> dict[str, float]:
        """obj_to_goal under every Meta-World rule, for the current state (the expert check's input)."""
        u = self.u
        obj = np.asarray(u._get_pos_objects(), np.float64)[:3]     # the first object (some tasks have two)
        target = np.asarray(u._target_pos, np.float64)[:3]
        out = {"mw-axis-x": abs(obj[0] - target[0]), "mw-axis-y": abs(target[1] - obj[1]),
               "mw-axis-z": abs(target[2] - obj[2]), "mw-distance": float(np.linalg.norm(obj - target))}
        if self.reported is not None:
            out["mw-reported"] = self.reported
        return {k: float(v) for k, v in out.items()}

    def truth(self) -> dict[str, float]:
        u = self.u
        obj = np.asarray(u._get_pos_objects(), np.float64)[:3]
        target = np.asarray(u._target_pos, np.float64)[:3]
        rule = self.rule
        if rule == "mw-axis-y":          # button-press: the button's travel along y (env's obj_to_target)
            obj_to_goal = abs(target[1] - obj[1])
        elif rule == "mw-axis-x":        # window-open, door-open: along x, as the env's success test
            obj_to_goal = abs(obj[0] - target[0])
        elif rule == "mw-axis-z":
            obj_to_goal = abs(target[2] - obj[2])
        elif rule == "mw-distance":      # drawer-open: handle to its open position
            obj_to_goal = float(np.linalg.norm(obj - target))
        elif rule == "mw-reported":
            if self.reported is None:
                raise RuntimeError("the env's reported distance is read from a reset or a step: call reset() first")
            obj_to_goal = self.reported
        else:                            # __init__ refused it already; never a guess
            raise ValueError(f"unknown Meta-World truth rule {rule!r}")
        grip_to_obj = float(np.linalg.norm(np.asarray(u.tcp_center) - obj))
        return {"obj_to_goal": float(obj_to_goal), "grip_to_obj": grip_to_obj}

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        return self.expert.action(obs)

    def close(self) -> None:
        self.env.close()


