"""Environments: every task this project runs behind one interface, ``TaskEnv`` (``gym_env.PBRSEnv`` is the
same as a ``gymnasium.Env``).

  spec        the task table, naming, ``TaskSpec`` and ``spec_of(cfg.env)`` (a user's env's spec too)
  task_env    ``TaskEnv``: the paper's episode structure over a family's backend
  backend     the interface each family implements (``EnvBackend``)
  metaworld, kitchen, fetch, user    one module per family
  render      headless MuJoCo rendering, markers hidden
  experts     the scripted experts (no environment of their own)
  gym_env     ``PBRSEnv``, a task as a ``gymnasium.Env``
  catalog     every task this build can run, and the checks (the Meta-World expert check, a user env's)

The names below are this package's interface; import them from ``common.envs``.
"""

from common.envs.spec import (  # noqa: F401
    DEFAULT_OBS_BOUND,
    FAMILIES,
    FETCH,
    FETCH_EPISODE_STEPS,
    FETCH_PREFIX,
    FETCH_SCRIPTED_PASSED,
    GENERIC_METAWORLD_RULE,
    METAWORLD_ALIAS_PREFIX,
    METAWORLD_PREFIX,
    METAWORLD_V3,
    OBSERVATIONS,
    ORACLE_CHECK_TABLE,
    RULES_BY_FAMILY,
    TASKS,
    TRUTH_RULES,
    USER_ONLY,
    USER_TASK,
    MissingGoal,
    Step,
    TaskSpec,
    UnknownTask,
    UserEnv,
    UserEnvError,
    action_dim,
    is_user_task,
    naming_help,
    observation_dim,
    oracle_check_status,
    oracle_check_table,
    spec_of,
    suggest_task,
    task_spec,
    user_task_spec,
)
from common.envs.task_env import (  # noqa: F401
    TRUTH_SCALE_RESETS,
    TRUTH_SCALE_SEED,
    TaskEnv,
    measure_truth_scale,
)
