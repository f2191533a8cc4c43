"""A user's own Gymnasium environment as a task ("Bring your own task" in docs/tasks.md).

    make up ARGS='env.task=user env.entry_point=examples.point_reach:PointReachEnv env.episode_steps=100
                  env.goal="Move the blue ball onto the green pad." env.success=examples.point_reach:success
                  env.truth=examples.point_reach:truth'

The config names the env and, optionally, two hooks (``module:function``):

  * ``env.id=<registered id>`` (``gymnasium.make(id, render_mode="rgb_array", max_episode_steps=…, **env.kwargs)``;
    ``module:Id-v0`` imports the module that registers it) or ``env.entry_point=module:Class``
    (``Class(render_mode="rgb_array", **env.kwargs)``) — exactly one;
  * ``env.success``: ``success(env, obs, info) -> bool``, the goal test: the sparse reward is 1 in every
    step it is True. Without it, the env's own ``info["is_success"]`` (Gymnasium-Robotics) or
    ``info["success"]`` (Meta-World) — one of them must be there, or the run stops before it starts;
  * ``env.truth``: ``truth(env, obs, info) -> (obj_to_goal, grip_to_obj)``, two distances ≥ 0 for the
    oracle (``common.labeling.oracle.preference``: the smaller object-to-goal distance is better, the gripper
    decides when the object has not moved). Without it the task's rule is ``none``: the oracle
    backend refuses the run (config error), VLM backends still work, and the actors publish truth
    (0, 0) — "no preference", so the trainer's truth agreement is not measured.

Hooks get the env as made (wrappers and all; ``env.unwrapped`` is the raw one), the env's own
observation and ``info`` of the step (or of ``reset``). A hook that cannot be imported, raises, or
returns the wrong type stops the run naming the hook: ``check_user_task`` (the launcher calls it
before any service starts) builds the env once, resets it, takes ``CHECK_STEPS`` random steps
calling both hooks, renders once, and writes the env's observation and action sizes into the run's
resolved config (``env.observation_dim``, ``env.action_dim``: given ones must match) — so the
learner, which never builds an env, reads them there.

The episode is the paper's: it never ends early and is truncated at ``env.episode_steps`` (required).
An env that says ``terminated`` or ``truncated`` itself before then is an error (say so in its own
code, or wrap it): a goal state must be a state the policy can stay in.

Spaces: the policy's state is the observation flattened (``gymnasium.spaces.flatten``: a Box
raveled, a Dict's entries in key order), float32; its action in [-1, 1]ⁿ is mapped linearly onto the
env's Box action bounds (which must be finite).

Images: a MuJoCo env (``env.unwrapped.model``/``.data``) is drawn as the other families are — one
``mujoco.Renderer`` of ``env.image_size``, every visible site hidden (put what the VLM must see in
geoms), ``env.camera`` a camera of the model by name (empty: MuJoCo's default free camera). Any other
env is drawn by its own ``render()`` (``render_mode="rgb_array"``), resized to ``env.image_size``
(nearest pixel); ``env.camera`` must then be empty.
"""

from __future__ import annotations

import importlib
import math
from typing import Any, Callable

import numpy as np

from common.envs.spec import UserEnv, UserEnvError

CHECK_STEPS = 3            # random steps the launcher's check takes (each calls both hooks)


# ----------------------------------------------------------------------------- hooks


def load_hook(path: str, setting: str) -> Callable:
    """The function ``module:function`` (or a class ``module:Class``); errors name the setting."""
    module_name, _, attr = path.partition(":")
    try:
        module = importlib.import_module(module_name)
    except Exception as e:  # noqa: BLE001 — any import failure is the hook's, said so
        raise UserEnvError(f"{setting}={path}: cannot import module {module_name!r}: {type(e).__name__}: {e}") from None
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise UserEnvError(f"{setting}={path}: module {module_name!r} has no {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise UserEnvError(f"{setting}={path}: {attr!r} is a {type(obj).__name__}, not callable")
    return obj


def _call(hook: Callable, setting: str, path: str, env, obs, info):
    try:
        return hook(env, obs, info)
    except Exception as e:  # noqa: BLE001 — the user's code: say whose it is
        raise UserEnvError(f"{setting}={path} raised {type(e).__name__}: {e}") from e


def success_value(value: Any, what: str) -> bool:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise UserEnvError(f"{what} must return a bool, got {type(value).__name__} {value!r}")


def truth_value(value: Any, what: str) -> dict[str, float]:
    ok = isinstance(value, (tuple, list, np.ndarray)) and len(value) == 2
    if ok:
        try:
            obj, grip = (float(v) for v in value)
        except (TypeError, ValueError):
            ok = False
        else:
            ok = (not any(isinstance(v, (bool, np.bool_)) for v in value)
                  and all(math.isfinite(v) and v >= 0 for v in (obj, grip)))
    if not ok:
        raise UserEnvError(f"{what} must return (obj_to_goal, grip_to_obj): two finite distances >= 0, "
                           f"got {type(value).__name__} {value!r}")
    return {"obj_to_goal": obj, "grip_to_obj": grip}


def _info_success(info: Any, what: str) -> bool:
    for key in ("is_success", "success"):
        if isinstance(info, dict) and key in info:
            v = info[key]
            if isinstance(v, (bool, np.bool_)) or (isinstance(v, (int, float, np.number)) and float(v) in (0.0, 1.0)):
                return bool(v)
            raise UserEnvError(f"{what}: info[{key!r}] is {v!r}, not a bool or 0/1")
    raise UserEnvError(f"{what}: the env's info has neither 'is_success' nor 'success': give the goal test, "
                       "env.success=module:function (success(env, obs, info) -> bool)")


# ----------------------------------------------------------------------------- the backend


def _nearest_resize(image: np.ndarray, size: int) -> np.ndarray:
    h, w = image.shape[:2]
    rows = (np.arange(size) * h // size).astype(np.int64)
    cols = (np.arange(size) * w // size).astype(np.int64)
    return np.ascontiguousarray(image[rows][:, cols])


class UserBackend:
    """``common.envs.TaskEnv``'s backend for a user's env (the same interface as ``_MetaWorld``)."""

    def __init__(self, spec, seed: int, all_rules: bool = False):
        del all_rules
        import gymnasium as gym

        u: UserEnv = spec.user
        self.what = u.what
        self.success_path, self.truth_path = u.success, u.truth
        self.success_hook = load_hook(u.success, "env.success") if u.success else None
        self.truth_hook = load_hook(u.truth, "env.truth") if u.truth else None
        kwargs = {"render_mode": "rgb_array", **u.kwargs}
        try:
            if u.id:
                self.env = gym.make(u.id, max_episode_steps=spec.episode_steps, disable_env_checker=True, **kwargs)
            else:
                self.env = load_hook(u.entry_point, "env.entry_point")(**kwargs)
        except UserEnvError:
            raise
        except Exception as e:  # noqa: BLE001 — the user's env: say which
            raise UserEnvError(f"{self.what}: making the env failed: {type(e).__name__}: {e}") from e
        if not isinstance(self.env, gym.Env):
            raise UserEnvError(f"{self.what}: made a {type(self.env).__name__}, not a gymnasium.Env")
        self.episode_steps, self.t = spec.episode_steps, 0
        self.obs_space = self.env.observation_space
        try:
            self.obs_dim = int(gym.spaces.flatdim(self.obs_space))
        except Exception as e:  # noqa: BLE001
            raise UserEnvError(f"{self.what}: its observation space {self.obs_space} cannot be flattened: {e}") from None
        space = self.env.action_space
        if not isinstance(space, gym.spaces.Box) or not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise UserEnvError(f"{self.what}: its action space must be a Box with finite bounds, got {space}")
        self.act_shape = space.shape
        self.act_dim = int(np.prod(space.shape))
        self.env_low = np.asarray(space.low, np.float64).reshape(-1)
        self.env_high = np.asarray(space.high, np.float64).reshape(-1)
        self.action_low = -np.ones(self.act_dim, np.float32)     # the policy's; mapped onto the env's in step()
        self.action_high = np.ones(self.act_dim, np.float32)
        self.seed: int | None = seed
        self.camera: Any = None
        self.model = self.data = None
        raw = self.env.unwrapped
        try:
            import mujoco
        except ImportError:  # pragma: no cover — mujoco is a dependency
            mujoco = None
        if mujoco is not None and isinstance(getattr(raw, "model", None), mujoco.MjModel) \
                and isinstance(getattr(raw, "data", None), mujoco.MjData):
            self.model, self.data = raw.model, raw.data
            if spec.camera:
                names = [self.model.camera(i).name for i in range(self.model.ncam)]
                if spec.camera not in names:
                    raise UserEnvError(f"env.camera={spec.camera!r}: {self.what}'s model has no such camera; "
                                       f"its cameras: {', '.join(names) or 'none (leave env.camera empty)'}")
                self.camera = spec.camera
            else:
                cam = mujoco.MjvCamera()
                mujoco.mjv_defaultFreeCamera(self.model, cam)
                self.camera = cam
        elif spec.camera:
            raise UserEnvError(f"env.camera={spec.camera!r}: {self.what} is not a MuJoCo env; it is drawn by its own "
                               "render(): leave env.camera empty")
        self.last: tuple[Any, Any] | None = None          # the env's own (obs, info) of the current state

    def _flat(self, obs) -> np.ndarray:
        import gymnasium as gym

        return np.asarray(gym.spaces.flatten(self.obs_space, obs), np.float32).reshape(-1)

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self.seed = int(seed)
        obs, info = self.env.reset(seed=self.seed)      # seeds the env's generator once (per seed given)
        self.seed, self.t = None, 0
        self.last = (obs, info)
        return self._flat(obs)

    def step(self, action: np.ndarray):
        a = self.env_low + (np.asarray(action, np.float64) + 1.0) * 0.5 * (self.env_high - self.env_low)
        obs, reward, terminated, truncated, info = self.env.step(a.astype(self.env.action_space.dtype).reshape(self.act_shape))
        self.t += 1
        if terminated or (truncated and self.t < self.episode_steps):    # its TimeLimit at ours is ours
            raise UserEnvError(f"{self.what} ended its episode itself (terminated={bool(terminated)}, "
                               f"truncated={bool(truncated)}): a task's episodes never end early (they are truncated "
                               "at env.episode_steps); make the env go on, or wrap it")
        self.last = (obs, info)
        if self.success_hook is not None:
            what = f"env.success={self.success_path}"
            success = success_value(_call(self.success_hook, "env.success", self.success_path, self.env, obs, info), what)
        else:
            success = _info_success(info, f"{self.what} without env.success")
        return self._flat(obs), float(reward), success

    def truth(self) -> dict[str, float]:
        if self.truth_hook is None:       # rule "none": no preference anywhere (the oracle refused the run)
            return {"obj_to_goal": 0.0, "grip_to_obj": 0.0}
        if self.last is None:
            raise RuntimeError("call reset() first")
        obs, info = self.last
        value = _call(self.truth_hook, "env.truth", self.truth_path, self.env, obs, info)
        return truth_value(value, f"env.truth={self.truth_path}")

    def candidates(self) -> dict[str, float]:
        return {"user-hook" if self.truth_hook else "none": self.truth()["obj_to_goal"]}

    def render(self, size: int) -> np.ndarray:
        """A non-MuJoCo env's own picture, resized (MuJoCo envs are drawn by TaskEnv's renderer)."""
        try:
            image = self.env.render()
        except Exception as e:  # noqa: BLE001
            raise UserEnvError(f"{self.what}: render() raised {type(e).__name__}: {e}") from e
        image = np.asarray(image) if image is not None else None
        if image is None or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise UserEnvError(f"{self.what}: render() must return an (H, W, 3) uint8 image with "
                               f"render_mode='rgb_array', got {None if image is None else (image.shape, image.dtype)}")
        return _nearest_resize(image, size)

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        from common.envs.experts import NoExpert

        raise NoExpert(f"{self.what}: a user's env has no scripted expert")

    def close(self) -> None:
        self.env.close()
