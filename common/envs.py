"""The seven tasks of the paper behind one small interface: ``TaskEnv``.

Meta-World v3 (button-press, window-open, drawer-open, door-open) and Franka Kitchen
(microwave, light-switch, top-burner = the top-left knob) with the paper's episode structure
(Sec. Environments): a SPARSE reward of 1 for every step in the goal state, 0 otherwise,
episodes that never end early (``terminated`` is always False) and are truncated at
``episode_steps`` (500 Meta-World, 280 Kitchen), counted here, not by the wrapped env.

Each step also returns
  * ``dense_reward`` — the paper's dense baseline: Meta-World's own reward; Kitchen:
    −(gripper-to-handle distance) − (object-to-goal distance);
  * ``truth`` — the privileged state the oracle needs (``obj_to_goal``, ``grip_to_obj``);
  * ``image`` — an RGB render of the NEW state, when ``render=True``.

Rendering (one ``mujoco.Renderer`` per env, EGL headless by default):
  * one fixed camera per family: Meta-World ``corner3`` turned 180° about its optical axis
    (the v3 XML defines it upside down) — it shows the whole table, every object at every
    randomised position and the gripper; Kitchen: the environment's default free camera
    (distance 2.2, azimuth 70, elevation −35);
  * ``hide_markers`` removes every visible site — the paper's "green and red orbs"
    (Meta-World goal / end-effector / start sites; Kitchen's grey end-effector sphere);
  * ``shadows=False`` (default) turns shadows and reflections off, ``antialias=False`` (default)
    turns offscreen multisampling off: ~3–10× faster on a CPU renderer, picture still clear.

Gotchas for callers:
  * Import is cheap: MuJoCo, Gymnasium, Meta-World and Gymnasium-Robotics load on first use.
  * ``MUJOCO_GL`` must be chosen before MuJoCo is first imported; this module defaults it to
    ``egl`` when unset.
  * EGL contexts left to the garbage collector at interpreter exit raise ``EGLError`` noise
    (MuJoCo's own ``atexit`` terminates the display first). Renderers made here are closed by
    ``TaskEnv.close()`` and, failing that, by an ``atexit`` hook registered after MuJoCo's (so
    it runs before it).
  * The Kitchen expert is stateful (a phase machine): call it once per step, in order.
"""

from __future__ import annotations

import atexit
import os
import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.experts import KitchenExpert, MetaWorldExpert

os.environ.setdefault("MUJOCO_GL", "egl")


# ----------------------------------------------------------------------------- task table


OBSERVATIONS = ("paper", "full")


@dataclass(frozen=True)
class TaskSpec:
    name: str                 # e.g. "button-press"
    family: str               # "metaworld" | "kitchen"
    goal: str                 # the paper's goal description (appendix table), verbatim
    episode_steps: int        # 500 Meta-World, 280 Kitchen (Sec. Environments)
    default_image_size: int   # 300 Meta-World, 360 Kitchen (hyperparameter table, GPU default)
    # the state the policy sees, per env.observation: Meta-World's current 18-d frame ("Each
    # observation is 18-dimensional": hand xyz, gripper, object 1 xyz + quat, object 2 xyz + quat)
    # or its full 39-d vector (+ the previous frame and the goal xyz); Franka Kitchen: 59-d either way
    observation_dims: dict[str, int]
    action_dim: int           # Meta-World: 4 (end-effector xyz, gripper); Kitchen: 9 (joint velocities); in [-1, 1]
    # what a receiver accepts from an actor (common/provenance.py): a generous bound on |state| — Meta-World's
    # are positions in metres and quaternions, Kitchen's joint positions (rad, m) and velocities — and the
    # dense reward's range: Meta-World v3's own reward is in [0, 10]; Kitchen's −grip_to_obj − obj_to_goal ≤ 0
    obs_bound: float = 10.0
    dense_reward_range: tuple[float, float] = (0.0, 10.0)


def _metaworld(name: str, goal: str) -> TaskSpec:
    return TaskSpec(name, "metaworld", goal, 500, 300, {"paper": 18, "full": 39}, 4)


def _kitchen(name: str, goal: str) -> TaskSpec:
    return TaskSpec(name, "kitchen", goal, 280, 360, {"paper": 59, "full": 59}, 9, obs_bound=100.0,
                    dense_reward_range=(-20.0, 0.0))


TASKS: dict[str, TaskSpec] = {t.name: t for t in (
    _metaworld("button-press", "Press a button."),
    _metaworld("window-open", "Push and open a window."),
    _metaworld("drawer-open", "Open a drawer."),
    _metaworld("door-open", "Open a door with a revolving joint."),
    _kitchen("microwave", "Open the microwave door."),
    _kitchen("light-switch", "Flip the switch on the panel to turn on the stove light."),
    _kitchen("top-burner", "Turn the oven knob that activates the top left burner."),
)}


def observation_dim(task: str, observation: str = "paper") -> int:
    """The state the policy sees, from the task table alone (no env is built)."""
    if observation not in OBSERVATIONS:
        raise ValueError(f"observation {observation!r}; one of {', '.join(OBSERVATIONS)}")
    return task_spec(task).observation_dims[observation]


def action_dim(task: str) -> int:
    return task_spec(task).action_dim


class UnknownTask(ValueError):
    """A task name that is not one of the paper's seven."""


def task_spec(name: str) -> TaskSpec:
    try:
        return TASKS[name]
    except (KeyError, TypeError):
        raise UnknownTask(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}") from None


# ----------------------------------------------------------------------------- step record


@dataclass
class Step:
    obs: np.ndarray                  # float32 policy state: Meta-World 39-d, Kitchen 59-d
    reward: float                    # sparse: 1.0 in the goal state, else 0.0
    dense_reward: float              # Meta-World env reward; Kitchen −grip_to_obj − obj_to_goal
    terminated: bool                 # always False: episodes never end early
    truncated: bool                  # True at step episode_steps
    success: bool                    # in the goal state this step
    image: np.ndarray | None         # uint8 (H, W, 3) of the new state; None when render=False
    truth: dict[str, float] = field(default_factory=dict)  # {"obj_to_goal", "grip_to_obj"}


# ----------------------------------------------------------------------------- rendering

_LIVE_RENDERERS: weakref.WeakSet = weakref.WeakSet()
_EXIT_HOOK_REGISTERED = False


def _close_live_renderers() -> None:
    for r in list(_LIVE_RENDERERS):
        try:
            r.close()
        except Exception:  # noqa: BLE001 — best effort at interpreter exit
            pass


def _make_renderer(model, size: int, antialias: bool):
    """A mujoco.Renderer of size×size. Multisampling is a context property, so it is set on
    the model before the context is made."""
    import mujoco

    global _EXIT_HOOK_REGISTERED
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), size)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), size)
    if not antialias:
        model.vis.quality.offsamples = 0
    renderer = mujoco.Renderer(model, height=size, width=size)
    _LIVE_RENDERERS.add(renderer)
    if not _EXIT_HOOK_REGISTERED:
        # Registered after MuJoCo's EGL atexit (made with the first context) => runs before it.
        atexit.register(_close_live_renderers)
        _EXIT_HOOK_REGISTERED = True
    return renderer


def _hide_visible_sites(model) -> list[str]:
    """Make every site that the default visual options draw (groups 0–2, alpha > 0) invisible."""
    import mujoco

    hidden = []
    for i in range(model.nsite):
        if model.site_rgba[i, 3] > 0 and model.site_group[i] <= 2:
            model.site_rgba[i, 3] = 0.0
            hidden.append(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, i))
    return hidden


# ----------------------------------------------------------------------------- Meta-World

_MW_CAMERA = "corner3"


class _MetaWorld:
    """Meta-World v3 through ``Meta-World/MT1``: each reset draws one of MT1's 50 seeded object
    positions (its RandomTaskSelectWrapper), so positions change every episode, reproducibly."""

    def __init__(self, spec: TaskSpec, seed: int):
        import gymnasium as gym
        import metaworld  # noqa: F401 — registers Meta-World/MT1
        import mujoco

        self.env = gym.make("Meta-World/MT1", env_name=f"{spec.name}-v3", seed=seed,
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
        self.obs_dim, self.act_dim = 39, 4
        self.action_low = np.asarray(self.env.action_space.low, np.float32)
        self.action_high = np.asarray(self.env.action_space.high, np.float32)
        self.expert = MetaWorldExpert(spec.name, self.action_low, self.action_high)

    def reset(self) -> np.ndarray:
        obs, _ = self.env.reset()
        return obs

    def step(self, action: np.ndarray):
        obs, reward, _terminated, _truncated, info = self.env.step(action)
        return obs, float(reward), bool(info["success"])

    def truth(self) -> dict[str, float]:
        u = self.u
        obj = np.asarray(u._get_pos_objects(), np.float64)
        target = np.asarray(u._target_pos, np.float64)
        if self.name == "button-press":        # the button's travel along y (env's obj_to_target)
            obj_to_goal = abs(target[1] - obj[1])
        elif self.name in ("window-open", "door-open"):  # along x, as the env's success test
            obj_to_goal = abs(obj[0] - target[0])
        else:                                   # drawer-open: handle to its open position
            obj_to_goal = float(np.linalg.norm(obj - target))
        grip_to_obj = float(np.linalg.norm(np.asarray(u.tcp_center) - obj))
        return {"obj_to_goal": float(obj_to_goal), "grip_to_obj": grip_to_obj}

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        return self.expert.action(obs)

    def close(self) -> None:
        self.env.close()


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

    def __init__(self, spec: TaskSpec, seed: int):
        try:
            import gymnasium as gym
            import gymnasium_robotics
            from gymnasium_robotics.envs.franka_kitchen import franka_env, kitchen_env
        except ImportError as e:  # pragma: no cover — depends on the install
            raise ImportError("Franka Kitchen tasks need gymnasium-robotics: "
                              "reinstall the project (make install)") from e
        import mujoco

        gym.register_envs(gymnasium_robotics)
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

    def reset(self) -> np.ndarray:
        obs, _ = self.env.reset(seed=self.seed)   # seeds the observation noise once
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

    def close(self) -> None:
        self.env.close()


# ----------------------------------------------------------------------------- TaskEnv


class TaskEnv:
    """One of the paper's seven tasks, stepped with the paper's episode structure."""

    def __init__(self, task: str, *, image_size: int, seed: int, render: bool = True,
                 hide_markers: bool = True, shadows: bool = False, antialias: bool = False,
                 observation: str = "paper"):
        self.spec = task_spec(task)
        self.obs_dim = observation_dim(task, observation)
        if render and (not isinstance(image_size, (int, np.integer)) or image_size < 1):
            raise ValueError(f"image_size must be a positive int, got {image_size!r}")
        backend = _MetaWorld if self.spec.family == "metaworld" else _Kitchen
        self._env = backend(self.spec, int(seed))
        self.act_dim = self._env.act_dim
        self._raw: np.ndarray | None = None      # the environment's own last observation (the expert reads it)
        self.action_low, self.action_high = self._env.action_low, self._env.action_high
        self.image_size = int(image_size)
        self.hidden_sites = _hide_visible_sites(self._env.model) if hide_markers else []
        self._renderer = None
        if render:
            import mujoco

            self._renderer = _make_renderer(self._env.model, self.image_size, antialias)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = bool(shadows)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = bool(shadows)
        self._t: int | None = None   # steps taken this episode; None before the first reset

    def _obs(self, obs: np.ndarray) -> np.ndarray:
        """The state the policy sees (float32 everywhere): the first obs_dim entries."""
        self._raw = np.asarray(obs)
        return np.asarray(obs[: self.obs_dim], np.float32).copy()

    def render(self) -> np.ndarray:
        """RGB image of the current state, (image_size, image_size, 3) uint8."""
        if self._renderer is None:
            raise RuntimeError("this TaskEnv was made with render=False")
        self._renderer.update_scene(self._env.data, camera=self._env.camera)
        return self._renderer.render().copy()

    def _image(self) -> np.ndarray | None:
        return self.render() if self._renderer is not None else None

    def reset(self) -> tuple[np.ndarray, np.ndarray | None, dict[str, float]]:
        obs = self._env.reset()
        self._t = 0
        return self._obs(obs), self._image(), self._env.truth()

    def step(self, action: np.ndarray) -> Step:
        if self._t is None or self._t >= self.spec.episode_steps:
            raise RuntimeError("the episode is over (or never started): call reset() first")
        action = np.asarray(action, np.float32).reshape(-1)
        if action.shape != (self.act_dim,):
            raise ValueError(f"action must have shape ({self.act_dim},), got {action.shape}")
        action = np.clip(action, self.action_low, self.action_high)
        obs, dense, success = self._env.step(action)
        self._t += 1
        return Step(obs=self._obs(obs), reward=1.0 if success else 0.0, dense_reward=float(dense),
                    terminated=False, truncated=self._t >= self.spec.episode_steps,
                    success=bool(success), image=self._image(), truth=self._env.truth())

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        """Scripted expert: Meta-World's ``Sawyer…V3Policy`` (from the env's full 39-d observation of
        the current state, whatever ``obs`` the policy sees); Kitchen: the phase machine in
        ``common.experts.KitchenExpert`` (from the simulator state; stateful — once per step)."""
        del obs
        return np.asarray(self._env.expert_action(self._raw), np.float32)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()

    def __enter__(self) -> "TaskEnv":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
