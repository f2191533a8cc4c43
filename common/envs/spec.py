"""The task table and every task's spec: the paper's seven, any Meta-World v3 task, the Fetch tasks and a
user's own env (its spec from the config: ``spec_of(cfg.env)``); naming, suggestions for a misspelt name,
each task's oracle rule (``TaskSpec.truth_rule``) and the stored expert check that picked it.
No simulator is loaded here."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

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
    # what a receiver accepts from an actor (common/protocol/provenance.py): a generous bound on |state| — Meta-World's
    # are positions in metres and quaternions, Kitchen's joint positions (rad, m) and velocities — and the
    # dense reward's range: Meta-World v3's own reward is in [0, 10]; Kitchen's −grip_to_obj − obj_to_goal ≤ 0
    obs_bound: float = 10.0
    dense_reward_range: tuple[float, float] = (0.0, 10.0)
    truth_rule: str = ""      # one of TRUTH_RULES, for this family: how the oracle's obj_to_goal is measured
    env_name: str = ""        # the simulator's own name: Meta-World "button-press-v3"; Kitchen "microwave"; Fetch "FetchPush-v4"
    camera: str = ""          # env.camera: a camera of the MuJoCo model by name, replacing the family's fixed one
    user: Any = None          # family "user": its common.envs.user.UserEnv (entry, hooks); None otherwise

    def __post_init__(self) -> None:
        if self.family not in RULES_BY_FAMILY:
            raise ValueError(f"task {self.name!r}: unknown family {self.family!r}; families: {', '.join(FAMILIES)}")
        if self.truth_rule not in RULES_BY_FAMILY[self.family]:
            raise ValueError(f"task {self.name!r}: truth_rule {self.truth_rule!r} is not a {self.family} rule; "
                             f"one of {', '.join(RULES_BY_FAMILY[self.family])}")
        if (self.family == "user") != (self.user is not None):
            raise ValueError(f"task {self.name!r}: a {self.family} task "
                             + ("needs its UserEnv (common.envs.user)" if self.family == "user" else "has no UserEnv"))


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
    (``common.envs.user.user_task_spec``), not from this table."""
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
# (``python -m experiments.oracle_check``) chose and stored in common/envs/metaworld_oracle_check.json,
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
    if spec.family == "fetch":        # common/envs/catalog.py FETCH_CHECK: the scripted controller's figures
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
            f"env.id=<registered id> or env.entry_point=module:Class, env.goal and hooks (docs/tasks.md, "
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
    (``env.task=user``, ``env.id`` / ``env.entry_point``) from those settings (``common.envs.user``)."""
    if is_user_task(env.task) or env.id or env.entry_point:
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



# ----------------------------------------------------------------------------- a user's own env

DEFAULT_OBS_BOUND = 1000.0  # |state| and truths an actor of a user env may send (env.obs_bound; provenance)


class UserEnvError(ValueError):
    """A user env or hook that cannot work; the message names the setting (``env.truth=…``)."""


@dataclass(frozen=True)
class UserEnv:
    id: str = ""                     # env.id, a registered Gymnasium id
    entry_point: str = ""            # env.entry_point, module:Class
    kwargs: dict[str, Any] = field(default_factory=dict)   # env.kwargs, passed to the constructor
    success: str = ""                # env.success, module:function
    truth: str = ""                  # env.truth, module:function

    @property
    def what(self) -> str:
        return f"env.id={self.id}" if self.id else f"env.entry_point={self.entry_point}"


def _check_path(path: str, setting: str, kind: str) -> None:
    module, sep, attr = path.partition(":")
    if not sep or not module or not attr or any(c.isspace() for c in path):
        raise UserEnvError(f"{setting}={path!r}: must be module:{kind} (e.g. examples.point_reach:{kind.lower()})")


def user_task_spec(env: Any):
    """The ``TaskSpec`` of a config's ``env`` section that names a user's env (common.config.EnvSettings)."""
    if not is_user_task(env.task):
        raise UserEnvError(f"env.id / env.entry_point make the task a user's own env: env.task=user "
                           f"(or user-<label>), not {env.task!r}")
    if bool(env.id) == bool(env.entry_point):
        raise UserEnvError("a user env (env.task=user) needs exactly one of env.id=<registered id> or "
                           "env.entry_point=module:Class" + (", not both" if env.id else ""))
    if env.entry_point:
        _check_path(env.entry_point, "env.entry_point", "Class")
    for setting in ("success", "truth"):
        if getattr(env, setting):
            _check_path(getattr(env, setting), f"env.{setting}", "function")
    if env.episode_steps < 1:
        raise UserEnvError("a user env needs env.episode_steps=<n>: its episodes never end early and are "
                           "truncated at step n")
    user = UserEnv(id=env.id, entry_point=env.entry_point, kwargs=dict(env.kwargs), success=env.success,
                   truth=env.truth)
    dims = int(env.observation_dim)
    return TaskSpec(env.task, "user", env.goal or None, int(env.episode_steps), 300, {"paper": dims, "full": dims},
                    int(env.action_dim), obs_bound=float(env.obs_bound or DEFAULT_OBS_BOUND),
                    dense_reward_range=(-math.inf, math.inf), truth_rule="user-hook" if env.truth else "none",
                    env_name=env.id or env.entry_point, camera=env.camera, user=user)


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


