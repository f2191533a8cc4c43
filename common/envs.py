"""The seven tasks of the paper, any Meta-World v3 task, the Gymnasium-Robotics Fetch tasks and a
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

import atexit
import os
import weakref
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from common.experts import KitchenExpert, MetaWorldExpert

os.environ.setdefault("MUJOCO_GL", "egl")


# ----------------------------------------------------------------------------- task table


OBSERVATIONS = ("paper", "full")


# The ground-truth rules the oracle's privileged state can follow. Every task names one
# (``TaskSpec.truth_rule``); ``truth`` gives two distances, ``obj_to_goal`` (decides first) and
# ``grip_to_obj`` (the gripper to the object: Meta-World's tcp to the first object's position,
# Kitchen's end effector to the handle or knob). A rule name that is not here is an error.
TRUTH_RULES: dict[str, str] = {
    "mw-axis-x": "|object x - goal x| (the env's own success test for window-open, door-open)",
    "mw-axis-y": "|goal y - object y| (button-press: the button's travel, the env's obj_to_target)",
    "mw-axis-z": "|goal z - object z|",
    "mw-distance": "||object - goal|| (3-d: drawer-open's handle to its open position)",
    "mw-reported": "the distance the Meta-World env reports itself, info['obj_to_target']",
    "kitchen-joints": "||q - q_goal|| over the task's joints (gymnasium_robotics' goal test)",
    "goal-distance": "||achieved_goal - desired_goal|| (a GoalEnv's own success distance: the object to its "
                     "goal), grip_to_obj the gripper to the object",
    "goal-distance-gripper": "||achieved_goal - desired_goal|| where the gripper IS the achieved goal "
                             "(FetchReach): grip_to_obj 0, there is no object",
    "user-hook": "the user's own truth hook, env.truth=module:function -> (obj_to_goal, grip_to_obj)",
    "none": "no ground truth (a user env without env.truth): the oracle backend refuses; VLM labelers work",
}
RULES_BY_FAMILY = {"metaworld": ("mw-reported", "mw-distance", "mw-axis-x", "mw-axis-y", "mw-axis-z"),
                   "kitchen": ("kitchen-joints",),
                   "fetch": ("goal-distance", "goal-distance-gripper"),
                   "user": ("user-hook", "none")}
FAMILIES = tuple(RULES_BY_FAMILY)


@dataclass(frozen=True)
class TaskSpec:
    name: str                 # e.g. "button-press", "metaworld-reach-v3", "fetch-push-v4", "user"
    family: str               # "metaworld" | "kitchen" | "fetch" | "user" (RULES_BY_FAMILY)
    goal: str | None          # the paper's goal description (appendix table), verbatim; or env.goal; None: not given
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
    truth_rule: str = ""      # one of TRUTH_RULES, for this family: how the oracle's obj_to_goal is measured
    env_name: str = ""        # the simulator's own name: Meta-World "button-press-v3"; Kitchen "microwave"; Fetch "FetchPush-v4"
    camera: str = ""          # env.camera: a camera of the MuJoCo model by name, replacing the family's fixed one
    user: Any = None          # family "user": its common.user_env.UserEnv (entry, hooks); None otherwise

    def __post_init__(self) -> None:
        if self.family not in RULES_BY_FAMILY:
            raise ValueError(f"task {self.name!r}: unknown family {self.family!r}; families: {', '.join(FAMILIES)}")
        if self.truth_rule not in RULES_BY_FAMILY[self.family]:
            raise ValueError(f"task {self.name!r}: truth_rule {self.truth_rule!r} is not a {self.family} rule; "
                             f"one of {', '.join(RULES_BY_FAMILY[self.family])}")
        if (self.family == "user") != (self.user is not None):
            raise ValueError(f"task {self.name!r}: a {self.family} task "
                             + ("needs its UserEnv (common.user_env)" if self.family == "user" else "has no UserEnv"))


def _metaworld(name: str, goal: str | None, rule: str, env_name: str | None = None) -> TaskSpec:
    return TaskSpec(name, "metaworld", goal, 500, 300, {"paper": 18, "full": 39}, 4,
                    truth_rule=rule, env_name=env_name or f"{name}-v3")


def _kitchen(name: str, goal: str) -> TaskSpec:
    return TaskSpec(name, "kitchen", goal, 280, 360, {"paper": 59, "full": 59}, 9, obs_bound=100.0,
                    dense_reward_range=(-20.0, 0.0), truth_rule="kitchen-joints", env_name=name)


TASKS: dict[str, TaskSpec] = {t.name: t for t in (
    _metaworld("button-press", "Press a button.", "mw-axis-y"),
    _metaworld("window-open", "Push and open a window.", "mw-axis-x"),
    _metaworld("drawer-open", "Open a drawer.", "mw-distance"),
    _metaworld("door-open", "Open a door with a revolving joint.", "mw-axis-x"),
    _kitchen("microwave", "Open the microwave door."),
    _kitchen("light-switch", "Flip the switch on the panel to turn on the stove light."),
    _kitchen("top-burner", "Turn the oven knob that activates the top left burner."),
)}

# Gymnasium-Robotics' Fetch GoalEnvs, named fetch-<name>-v4 (lower case, as Meta-World's; the Gymnasium id,
# "FetchPush-v4", reads the same): name -> (Gymnasium id, observation ⊕ desired_goal size, rule). The
# policy sees ``observation`` ⊕ ``desired_goal`` (the goal is drawn anew each episode and is hidden
# from the images: without it the state could not say where to go); ``achieved_goal`` is already in
# ``observation`` (the gripper, Reach; the object, the others). 4-d action (gripper xyz, fingers).
FETCH = {
    "reach": ("FetchReach-v4", 10 + 3, "goal-distance-gripper"),
    "push": ("FetchPush-v4", 25 + 3, "goal-distance"),
    "slide": ("FetchSlide-v4", 25 + 3, "goal-distance"),
    "pick-and-place": ("FetchPickAndPlace-v4", 25 + 3, "goal-distance"),
}
FETCH_SCRIPTED_PASSED = ("reach", "push", "pick-and-place")   # the oracle check on the scripted controller (slide fails)
FETCH_PREFIX = "fetch-"
FETCH_EPISODE_STEPS = 50     # Gymnasium-Robotics' own max_episode_steps for every Fetch task
USER_TASK = "user"           # a user's own env (env.id / env.entry_point): "user" or "user-<label>"


def _fetch(base: str, goal: str | None = None) -> TaskSpec:
    gym_id, obs_dim, rule = FETCH[base]
    return TaskSpec(f"{FETCH_PREFIX}{base}-v4", "fetch", goal, FETCH_EPISODE_STEPS, 300,
                    {"paper": obs_dim, "full": obs_dim}, 4, obs_bound=100.0, dense_reward_range=(-100.0, 0.0),
                    truth_rule=rule, env_name=gym_id)


def _fetch_name(name: str) -> str | None:
    """"fetch-push-v4" or "FetchPush-v4" -> "push"; None when ``name`` is neither."""
    for base, (gym_id, _, _) in FETCH.items():
        if name in (f"{FETCH_PREFIX}{base}-v4", gym_id):
            return base
    return None


def is_user_task(name: object) -> bool:
    """``name`` names a user's own env ("user", "user-<label>"): its spec comes from the config
    (``common.user_env.user_task_spec``), not from this table."""
    return isinstance(name, str) and (name == USER_TASK or name.startswith(USER_TASK + "-"))


# Every Meta-World v3 task (metaworld.env_dict.ALL_V3_ENVIRONMENTS; tests/test_tasks.py checks the
# list against the installed Meta-World), named ``metaworld-<name>-v3`` (``metaworld/<name>-v3`` reads the same).
METAWORLD_V3 = (
    "assembly", "basketball", "bin-picking", "box-close", "button-press-topdown",
    "button-press-topdown-wall", "button-press", "button-press-wall", "coffee-button", "coffee-pull",
    "coffee-push", "dial-turn", "disassemble", "door-close", "door-lock", "door-open", "door-unlock",
    "hand-insert", "drawer-close", "drawer-open", "faucet-open", "faucet-close", "hammer",
    "handle-press-side", "handle-press", "handle-pull-side", "handle-pull", "lever-pull",
    "pick-place-wall", "pick-out-of-hole", "pick-place", "plate-slide", "plate-slide-side",
    "plate-slide-back", "plate-slide-back-side", "peg-insert-side", "peg-unplug-side", "soccer",
    "stick-push", "stick-pull", "push", "push-wall", "push-back", "reach", "reach-wall",
    "shelf-place", "sweep-into", "sweep", "window-open", "window-close",
)
METAWORLD_PREFIX = "metaworld-"          # the name: it is safe in run names, folders and key expressions
METAWORLD_ALIAS_PREFIX = "metaworld/"    # accepted as well, and read as metaworld-<name>-v3
# The oracle's rule for a Meta-World task outside the paper's four: the one the expert check
# (``python -m experiments.oracle_check``) chose and stored in common/metaworld_oracle_check.json,
# or, for a task it has not checked, the env's own reported distance ("mw-reported").
ORACLE_CHECK_TABLE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "metaworld_oracle_check.json")
GENERIC_METAWORLD_RULE = "mw-reported"


def oracle_check_table() -> dict[str, dict[str, Any]]:
    """The stored expert-check rows, by Meta-World env name ("reach-v3"); {} when none is stored."""
    import json

    try:
        with open(ORACLE_CHECK_TABLE) as f:
            return json.load(f)["tasks"]
    except FileNotFoundError:
        return {}


def oracle_check_status(spec: TaskSpec) -> str:
    """"paper" (one of the seven: tests/test_oracle.py), "scripted" (a Fetch task: its scripted
    controller's check is tests/test_oracle.py), "user" (a user's own hook), or the stored expert
    check of a Meta-World task: "passed", "failed", "not checked"."""
    if spec.name in TASKS:
        return "paper"
    if spec.family == "user":
        return "user"
    if spec.family == "fetch":        # common/tasks.py FETCH_CHECK: the scripted controller's figures
        return "scripted" if _fetch_name(spec.env_name) in FETCH_SCRIPTED_PASSED else "failed"
    row = oracle_check_table().get(spec.env_name)
    if not row or "error" in row:
        return "not checked"
    return "passed" if row.get("passed") else "failed"


def suggest_task(name: str, n: int = 3) -> list[str]:
    """The valid task names closest to ``name``, across families: ``pick-place`` → ``metaworld-pick-place-v3``
    (a bare Meta-World or Fetch name is matched with its family's prefix and suffix)."""
    import difflib

    metaworld = {f"{METAWORLD_PREFIX}{b}-v3": b for b in METAWORLD_V3}
    fetch = {f"{FETCH_PREFIX}{f}-v4": f for f in FETCH}
    bare = name.lower().strip()
    given = next((p for p in (METAWORLD_PREFIX, METAWORLD_ALIAS_PREFIX, FETCH_PREFIX) if bare.startswith(p)), "")
    bare = bare.removeprefix(given)
    bare = bare.removesuffix("-v3").removesuffix("-v4").removesuffix("-v2")
    exact = sorted((full for full, b in {**metaworld, **fetch}.items() if b.lower() == bare),
                   key=lambda full: not (given and full.startswith(given)))    # the family it was written with first
    # names compared as written, and each family's bare names against the bare input
    pool = {**{t: t for t in TASKS}, **metaworld, **fetch}
    close = difflib.get_close_matches(name, list(pool), n=n, cutoff=0.6)
    close += [full for b in difflib.get_close_matches(bare, [*metaworld.values(), *fetch.values()], n=n, cutoff=0.6)
              for full, bb in {**metaworld, **fetch}.items() if bb == b]
    return list(dict.fromkeys(exact + close))[:n]


def _unknown(name: str, hint: str = "") -> UnknownTask:
    close = suggest_task(name) if isinstance(name, str) else []
    did = f" — did you mean {' or '.join(close)}?" if close else ""
    return UnknownTask(f"unknown task {name!r}{hint}{did}; {naming_help()}")


def naming_help() -> str:
    return (f"valid tasks: the paper's {', '.join(TASKS)}; or any Meta-World v3 task as "
            f"{METAWORLD_PREFIX}<name>-v3 (e.g. {METAWORLD_PREFIX}reach-v3, with env.goal=\"<the goal "
            f"in one sentence>\"); a Gymnasium-Robotics Fetch task as {FETCH_PREFIX}<name>-v4 "
            f"({', '.join(FETCH)}; with env.goal); or your own Gymnasium env: env.task={USER_TASK} with "
            f"env.id=<registered id> or env.entry_point=module:Class, env.goal and hooks (README, "
            f"\"Bring your own task\"); `make tasks` lists them all")


def _sizes_known(spec: TaskSpec) -> TaskSpec:
    if spec.family == "user" and (min(spec.observation_dims.values()) < 1 or spec.action_dim < 1):
        raise ValueError(f"task {spec.name!r}: env.observation_dim / env.action_dim are not known. `make up` "
                         "(services.up) builds a user's env once before any service starts and writes its sizes "
                         "into the run's config (runs/<run>/config.yaml); a service started otherwise needs "
                         "them given: env.observation_dim=<n> env.action_dim=<n>")
    return spec


def observation_dim(task: "str | TaskSpec", observation: str = "paper") -> int:
    """The state the policy sees, from the task table alone (no env is built); a user's env: from
    its spec (the run's config, where the launcher wrote what it measured)."""
    if observation not in OBSERVATIONS:
        raise ValueError(f"observation {observation!r}; one of {', '.join(OBSERVATIONS)}")
    spec = task if isinstance(task, TaskSpec) else task_spec(task)
    return _sizes_known(spec).observation_dims[observation]


def action_dim(task: "str | TaskSpec") -> int:
    spec = task if isinstance(task, TaskSpec) else task_spec(task)
    return _sizes_known(spec).action_dim


class UnknownTask(ValueError):
    """A task name that is neither one of the paper's seven nor a Meta-World v3 task."""


class MissingGoal(ValueError):
    """A task with no goal text in the paper's table, and none given (env.goal)."""


def _metaworld_rest(name: str) -> str | None:
    """"metaworld-reach-v3" (or "metaworld/reach-v3") -> "reach-v3"; None without the prefix."""
    for prefix in (METAWORLD_PREFIX, METAWORLD_ALIAS_PREFIX):
        if name.startswith(prefix):
            return name[len(prefix):]
    return None


def _metaworld_name(name: str) -> str | None:
    """"metaworld-reach-v3" -> "reach"; None when ``name`` is not a Meta-World v3 task."""
    rest = _metaworld_rest(name)
    if rest is None or not rest.endswith("-v3"):
        return None
    base = rest[:-len("-v3")]
    return base if base in METAWORLD_V3 else None


def task_spec(name: str, goal: str | None = None, *, require_goal: bool = False) -> TaskSpec:
    """The task ``name``: one of the paper's seven (``TASKS``) or ``metaworld-<name>-v3`` (also
    written ``metaworld/<name>-v3``; the spec's name is the first form).

    ``goal`` replaces the goal text (a task outside the paper's table has none of its own);
    ``require_goal``: a task left without goal text is an error (``MissingGoal``) — a run needs one,
    its labeler asks the VLM about it. ``metaworld-<one of the paper's four>-v3`` is that task itself."""
    if goal is not None and (not isinstance(goal, str) or not goal.strip()):
        raise ValueError(f"env.goal must be a sentence, got {goal!r}")
    if not isinstance(name, str):
        raise UnknownTask(f"unknown task {name!r}; {naming_help()}")
    if is_user_task(name):
        raise UnknownTask(f"task {name!r} is a user's own env: its spec comes from the config (env.id or "
                          "env.entry_point, env.goal, env.episode_steps, hooks) — common.envs.spec_of(cfg.env)")
    spec = TASKS.get(name)
    fetch = _fetch_name(name) if spec is None else None
    if fetch is not None:
        spec = _fetch(fetch)
    if spec is None:
        base = _metaworld_name(name)
        if base is None:
            hint = ""
            rest = _metaworld_rest(name)
            if rest is not None:
                hint = (f" (no Meta-World v3 task {rest!r})" if rest.endswith("-v3")
                        else f" (Meta-World tasks are named {METAWORLD_PREFIX}<name>-v3)")
            raise _unknown(name, hint)
        spec = TASKS.get(base)
        if spec is None:
            row = oracle_check_table().get(f"{base}-v3")
            rule = row["rule"] if row and row.get("rule") else GENERIC_METAWORLD_RULE
            spec = _metaworld(METAWORLD_PREFIX + f"{base}-v3", None, rule, env_name=f"{base}-v3")
    if goal is not None:
        spec = replace(spec, goal=goal.strip())
    if require_goal and not spec.goal:
        raise MissingGoal(f"task {name!r} has no goal text in the paper's table: give one, "
                          f"env.goal=\"<what the robot should achieve, in one sentence>\"")
    return spec


USER_ONLY = ("id", "entry_point", "success", "truth")     # env settings that only a user's env reads


def spec_of(env: Any) -> TaskSpec:
    """The task of a run's ``env`` settings (``common.config.EnvSettings``): ``task_spec`` of its name and
    goal, with ``env.episode_steps``, ``env.camera`` and ``env.obs_bound`` where set; a user's own env
    (``env.task=user``, ``env.id`` / ``env.entry_point``) from those settings (``common.user_env``)."""
    if is_user_task(env.task) or env.id or env.entry_point:
        from common.user_env import user_task_spec

        return user_task_spec(env)
    given = [f"env.{k}" for k in USER_ONLY if getattr(env, k)] + [f"env.{k}" for k in ("kwargs",) if env.kwargs]
    if given:
        raise ValueError(f"{', '.join(given)}: only a user's own env reads them (env.task={USER_TASK} with env.id or "
                         f"env.entry_point), not {env.task!r}")
    spec = task_spec(env.task, env.goal or None)
    if env.episode_steps:
        if spec.family == "metaworld" and env.episode_steps > 500:
            raise ValueError(f"env.episode_steps={env.episode_steps}: a Meta-World episode is at most 500 steps "
                             "(its max_path_length)")
        spec = replace(spec, episode_steps=int(env.episode_steps))
    if env.camera:
        spec = replace(spec, camera=env.camera)
    if env.obs_bound:
        spec = replace(spec, obs_bound=float(env.obs_bound))
    return spec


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

        from common.experts import FetchExpert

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


# ----------------------------------------------------------------------------- TaskEnv


def _user_backend(spec: TaskSpec, seed: int, all_rules: bool = False):
    from common.user_env import UserBackend

    return UserBackend(spec, seed, all_rules)


_BACKENDS = {"metaworld": _MetaWorld, "kitchen": _Kitchen, "fetch": _Fetch, "user": _user_backend}


class TaskEnv:
    """One task (the paper's seven, any Meta-World v3 task, a Fetch task, a user's own env), stepped
    with the paper's episode structure. ``common.gym_env.PBRSEnv`` is the same as a ``gymnasium.Env``.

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


TRUTH_SCALE_SEED = 20_000        # the resets measure_truth_scale reads: seeds no actor or held-out rollout uses
TRUTH_SCALE_RESETS = 5


def measure_truth_scale(task: "str | TaskSpec", seed: int = 0, resets: int = TRUTH_SCALE_RESETS) -> list[float]:
    """(D_obj, D_grip): the mean obj_to_goal and grip_to_obj over ``resets`` seeded resets of ``task`` (no
    rendering) — the distances at which the truth potential's progress is 0 (``common.pbrs.truth_progress``).
    A mean below 1 mm (a task whose reset already has the object at its goal) is raised to 1 mm."""
    with TaskEnv(task, image_size=1, seed=seed, render=False) as env:
        rows = []
        for k in range(resets):
            _, _, truth = env.reset(seed=TRUTH_SCALE_SEED + seed + k)
            rows.append([truth["obj_to_goal"], truth["grip_to_obj"]])
    return [max(1e-3, float(v)) for v in np.mean(np.asarray(rows, np.float64), axis=0)]
