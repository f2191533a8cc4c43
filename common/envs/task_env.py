"""``TaskEnv``: the seven tasks of the paper, any Meta-World v3 task, the Gymnasium-Robotics Fetch tasks and a
user's own Gymnasium env, behind one small interface: ``TaskEnv`` (``common.gym_env.PBRSEnv`` is the
same as a ``gymnasium.Env``).

Naming: the paper's seven by name (``TASKS``); any Meta-World v3 task as ``metaworld-<name>-v3``
(``metaworld/<name>-v3`` reads the same; ``METAWORLD_V3``), which needs a goal text (``env.goal``)
unless it is one of the paper's four; a Fetch task as ``fetch-<name>-v4`` (``FETCH``; the Gymnasium id
``FetchPush-v4`` reads the same), with ``env.goal``; a user's own env as ``user`` (``env.id`` or
``env.entry_point`` and hooks: ``common.user_env``), whose spec comes from the config, never from
this table (``spec_of(cfg.env)`` gives any run's task). Names hold no '/': they are safe in run
names, folders and key expressions. Every task names its oracle's ground-truth rule
(``TaskSpec.truth_rule``, one of ``TRUTH_RULES``); a Meta-World task outside the paper's four takes
the rule the expert check stored (``common.tasks``, ``common/metaworld_oracle_check.json``).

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

import os
from dataclasses import replace

import numpy as np

from common.envs.fetch import _Fetch
from common.envs.kitchen import _Kitchen
from common.envs.metaworld import _MetaWorld
from common.envs.render import _hide_visible_sites, _make_renderer
from common.envs.spec import OBSERVATIONS, Step, TaskSpec, task_spec
from common.envs.user import UserBackend

os.environ.setdefault("MUJOCO_GL", "egl")


# ----------------------------------------------------------------------------- TaskEnv


# every family's backend (common.envs.backend.EnvBackend), by TaskSpec.family
_BACKENDS = {"metaworld": _MetaWorld, "kitchen": _Kitchen, "fetch": _Fetch, "user": UserBackend}


class TaskEnv:
    """One task (the paper's seven, any Meta-World v3 task, a Fetch task, a user's own env), stepped
    with the paper's episode structure. ``common.envs.gym_env.PBRSEnv`` is the same as a ``gymnasium.Env``.

    ``task``: a name (``task_spec``) or a ``TaskSpec`` (``spec_of(cfg.env)``: a run's task, with its
    episode length and camera; the only way to a user's env)."""

    def __init__(self, task: "str | TaskSpec", *, image_size: int, seed: int, render: bool = True,
                 hide_markers: bool = True, shadows: bool = False, antialias: bool = False,
                 observation: str = "paper", goal: str | None = None, step_images: bool = True,
                 all_truth_rules: bool = False):
        if isinstance(task, TaskSpec):
            if goal is not None and (not isinstance(goal, str) or not goal.strip()):
                raise ValueError(f"env.goal must be a sentence, got {goal!r}")
            self.spec = task if goal is None else replace(task, goal=goal.strip())
        else:
            self.spec = task_spec(task, goal)
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation {observation!r}; one of {', '.join(OBSERVATIONS)}")
        self.obs_dim = self.spec.observation_dims[observation]
        if render and (not isinstance(image_size, (int, np.integer)) or image_size < 1):
            raise ValueError(f"image_size must be a positive int, got {image_size!r}")
        backend = _BACKENDS.get(self.spec.family)
        if backend is None:
            raise ValueError(f"task {self.spec.name!r}: no environment for family {self.spec.family!r}")
        self.step_images = bool(step_images)    # False: reset/step give image None; render() still draws
        self._env = backend(self.spec, int(seed), all_rules=all_truth_rules)
        self.act_dim = self._env.act_dim
        if self.spec.family == "user":          # its sizes are measured here; the config's must agree
            for what, declared, real in (("observation_dim", self.obs_dim, self._env.obs_dim),
                                         ("action_dim", self.spec.action_dim, self._env.act_dim)):
                if declared and declared != real:
                    self._env.close()
                    raise ValueError(f"env.{what}={declared}, but {self.spec.user.what} has {real}")
            self.obs_dim = self._env.obs_dim
        self._raw: np.ndarray | None = None      # the environment's own last observation (the expert reads it)
        self.action_low, self.action_high = self._env.action_low, self._env.action_high
        self.image_size = int(image_size)
        model = self._env.model                 # None: a user's env that draws itself (its render())
        if self.spec.camera and self.spec.family != "user":    # a user's env checked its camera itself
            names = [model.camera(i).name for i in range(model.ncam)]
            if self.spec.camera not in names:
                self._env.close()
                raise ValueError(f"env.camera={self.spec.camera!r}: {self.spec.name} has no such camera; "
                                 f"its cameras: {', '.join(names) or 'none'}")
            self._env.camera = self.spec.camera
        self.hidden_sites = _hide_visible_sites(model) if hide_markers and model is not None else []
        self._renderer = None
        self._self_drawn = render and model is None
        if render and model is not None:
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
        if self._self_drawn:
            return self._env.render(self.image_size)
        if self._renderer is None:
            raise RuntimeError("this TaskEnv was made with render=False")
        self._renderer.update_scene(self._env.data, camera=self._env.camera)
        return self._renderer.render().copy()

    def _image(self) -> np.ndarray | None:
        return self.render() if (self._renderer is not None or self._self_drawn) and self.step_images else None

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, np.ndarray | None, dict[str, float]]:
        """A new episode; ``seed`` (optional) makes it reproducible: the same seed, the same episode."""
        obs = self._env.reset(seed=seed)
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

    def truth_candidates(self) -> dict[str, float]:
        """obj_to_goal of the current state under every rule of the family (Meta-World's
        ``mw-reported`` only when made with ``all_truth_rules=True`` or under that rule)."""
        return self._env.candidates()

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        """Scripted expert: Meta-World's ``Sawyer…V3Policy`` (from the env's full 39-d observation of
        the current state, whatever ``obs`` the policy sees); Kitchen: the phase machine in
        ``common.envs.experts.KitchenExpert`` (from the simulator state; stateful — once per step)."""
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


TRUTH_SCALE_SEED = 20_000        # the resets measure_truth_scale reads: seeds no actor or held-out rollout uses
TRUTH_SCALE_RESETS = 5


def measure_truth_scale(task: "str | TaskSpec", seed: int = 0, resets: int = TRUTH_SCALE_RESETS) -> list[float]:
    """(D_obj, D_grip): the mean obj_to_goal and grip_to_obj over ``resets`` seeded resets of ``task`` (no
    rendering) — the distances at which the truth potential's progress is 0 (``common.algo.pbrs.truth_progress``).
    A mean below 1 mm (a task whose reset already has the object at its goal) is raised to 1 mm."""
    with TaskEnv(task, image_size=1, seed=seed, render=False) as env:
        rows = []
        for k in range(resets):
            _, _, truth = env.reset(seed=TRUTH_SCALE_SEED + seed + k)
            rows.append([truth["obj_to_goal"], truth["grip_to_obj"]])
    return [max(1e-3, float(v)) for v in np.mean(np.asarray(rows, np.float64), axis=0)]
