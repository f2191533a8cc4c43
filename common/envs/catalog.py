"""Every task this build can run, and the expert check that picks a Meta-World task's oracle rule.

    python -m common.envs.catalog                 # (make tasks) every task: family, goal text, oracle check
    python -m common.envs.catalog --check         # (make tasks-check) the expert check of every Meta-World
                                                  # v3 task outside the paper's four, into runs/tasks-check/
    python -m common.envs.catalog --check reach-v3 push-v3      # ... of these only (the table's other rows stay)
    python -m common.envs.catalog --check reach-v3 --update-table   # a maintainer: into the stored table

The check writes a copy of the stored table with its rows measured again (``--out``, by default
``runs/tasks-check/metaworld_oracle_check.json``), never into the installed package unless asked:
``--update-table`` writes the stored table itself (common/envs/metaworld_oracle_check.json), to commit.

Naming: the paper's seven by name (``button-press`` … ``top-burner``); any Meta-World v3 task as
``metaworld-<name>-v3`` (``metaworld-button-press-v3`` is the paper's ``button-press``); the
Gymnasium-Robotics Fetch tasks as ``fetch-<name>-v4`` (reach, push, slide, pick-and-place; the
Gymnasium id ``FetchPush-v4`` reads the same); a user's own env as ``user`` with ``env.id`` or
``env.entry_point`` (common/envs/user.py). A task outside the paper's goal table needs ``env.goal="…"``.

The expert check (``check_task``): Meta-World's scripted policy for the task
(``metaworld.policies.ENV_POLICY_MAP``) runs ``episodes`` seeded episodes to its first goal state;
for every pair of frames (i < j) of an episode the oracle's rule (``common.labeling.oracle.preference``)
labels the pair, and the check counts how often it prefers the later frame, among the pairs whose
object state differs under the rule. Each ground-truth rule of the family is tried in the order of
``RULES_BY_FAMILY["metaworld"]`` — the env's own reported distance first, then the object-to-goal
distance, then its x, y, z components — and the first with at least ``MIN_OBJECT_PAIRS`` such
pairs (a rule whose distance never changes, as door-open's reported 0, orders nothing) and an
agreement of at least ``PASS_AGREEMENT`` is the task's rule. A task none passes keeps the best one,
marked failed. The table also records that the task renders with every marker hidden.
The table is ``common/envs/metaworld_oracle_check.json``; ``common.envs.task_spec`` reads each task's rule
from it (a task it has no row for uses ``mw-reported``, and is listed "not checked").
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import numpy as np

from common.durable import write_atomic
from common.envs.spec import (
    FETCH,
    FETCH_PREFIX,
    GENERIC_METAWORLD_RULE,
    METAWORLD_PREFIX,
    METAWORLD_V3,
    ORACLE_CHECK_TABLE,
    RULES_BY_FAMILY,
    TASKS,
    USER_TASK,
    UserEnvError,
    oracle_check_table,
    task_spec,
)
from common.envs.task_env import TaskEnv
from common.envs.user import CHECK_STEPS

PASS_AGREEMENT = 0.90
MIN_OBJECT_PAIRS = 100
SAME_STATE_TOL = 1e-3       # the oracle's default (labeler.same_state_tol)


def later_frame_agreement(obj: np.ndarray, grip: np.ndarray, tol: float = SAME_STATE_TOL) -> dict[str, float]:
    """Over the pairs (i < j) of one episode's frames: how often ``common.labeling.oracle.preference`` (the same
    rule, vectorised) labels the later frame better — among the pairs whose object state differs
    (``object_*``) and among all the pairs it decides (``decided_*``)."""
    obj, grip = np.asarray(obj, np.float64), np.asarray(grip, np.float64)
    i, j = np.triu_indices(len(obj), k=1)
    d_obj, d_grip = obj[j] - obj[i], grip[j] - grip[i]
    by_object = np.abs(d_obj) > tol
    by_grip = ~by_object & (np.abs(d_grip) > tol)
    later = (by_object & (d_obj < 0)) | (by_grip & (d_grip < 0))   # label 1: image 2 (frame j) is better
    decided = by_object | by_grip
    return {"object_pairs": int(by_object.sum()), "object_later": int((later & by_object).sum()),
            "decided_pairs": int(decided.sum()), "decided_later": int((later & decided).sum())}


def _sum(parts: list[dict[str, float]]) -> dict[str, float]:
    total = {k: sum(p[k] for p in parts) for k in parts[0]}
    total["object_agreement"] = total["object_later"] / total["object_pairs"] if total["object_pairs"] else 0.0
    total["decided_agreement"] = total["decided_later"] / total["decided_pairs"] if total["decided_pairs"] else 0.0
    return total


def _markers_hidden(env, image: np.ndarray) -> bool:
    model = env._env.model
    visible = [i for i in range(model.nsite) if model.site_rgba[i, 3] > 0 and model.site_group[i] <= 2]
    return not visible and float(image.std()) > 5.0


def check_task(env_name: str, *, episodes: int = 2, max_steps: int = 500, seed: int = 0,
               image_size: int = 64) -> dict[str, Any]:
    """The expert check of Meta-World task ``env_name`` ("reach-v3"); the table row."""
    from common.envs.experts import NoExpert

    start = time.time()
    row: dict[str, Any] = {"rule": None, "passed": False}
    with TaskEnv(METAWORLD_PREFIX + env_name, image_size=image_size, seed=seed, render=True,
                 step_images=False, all_truth_rules=True, goal="(expert check)") as env:
        runs, successes, steps_to_goal = [], 0, []
        for k in range(episodes):
            obs, _, truth = env.reset(seed=seed + k)
            if k == 0:
                row["renders_markers_hidden"] = _markers_hidden(env, env.render())
            frames = [(env.truth_candidates(), truth["grip_to_obj"])]
            try:
                for t in range(max_steps):
                    step = env.step(env.expert_action(obs))
                    obs = step.obs
                    frames.append((env.truth_candidates(), step.truth["grip_to_obj"]))
                    if step.success:
                        successes += 1
                        steps_to_goal.append(t + 1)
                        break
            except NoExpert as e:
                row["error"] = str(e)
                return row
            runs.append(frames)
    row["expert_successes"] = f"{successes}/{episodes}"
    row["steps_to_goal"] = steps_to_goal
    rules = {}
    for rule in RULES_BY_FAMILY["metaworld"]:
        parts = [later_frame_agreement([f[0][rule] for f in frames], [f[1] for f in frames]) for frames in runs]
        total = _sum(parts)
        rules[rule] = {"object_agreement": round(total["object_agreement"], 4),
                       "object_pairs": total["object_pairs"],
                       "decided_agreement": round(total["decided_agreement"], 4)}
    row["rules"] = rules
    ok = [r for r in rules if rules[r]["object_pairs"] >= MIN_OBJECT_PAIRS
          and rules[r]["object_agreement"] >= PASS_AGREEMENT]
    expert_ok = successes == episodes
    if ok:
        row["rule"] = ok[0]
    else:
        usable = [r for r in rules if rules[r]["object_pairs"] >= MIN_OBJECT_PAIRS] or list(rules)
        row["rule"] = max(usable, key=lambda r: rules[r]["object_agreement"])
    row["passed"] = bool(ok) and expert_ok and row.get("renders_markers_hidden", False)
    row["seconds"] = round(time.time() - start, 1)
    return row


def oracle_check_table_file() -> dict[str, Any]:
    """The stored table as its file holds it (``how`` and ``tasks``)."""
    with open(ORACLE_CHECK_TABLE) as f:
        return json.load(f)


def write_table(rows: dict[str, dict[str, Any]], path: str = ORACLE_CHECK_TABLE) -> None:
    try:
        with open(path) as f:
            table = json.load(f)
    except FileNotFoundError:
        table = {"tasks": {}}
    table["how"] = ("python -m common.envs.catalog --check (common/envs/catalog.py): Meta-World's scripted policy, "
                    "2 seeded episodes to the first goal state; per rule, the share of frame pairs "
                    "(i < j, object state differs) the oracle labels 'the later frame is better'; the first rule with "
                    f">= {MIN_OBJECT_PAIRS} such pairs and >= {PASS_AGREEMENT} is the task's")
    table["tasks"].update(rows)
    table["tasks"] = dict(sorted(table["tasks"].items()))
    write_atomic(path, json.dumps(table, indent=1) + "\n")


# The Fetch scripted controller's check (common.envs.experts.FetchExpert, 10 seeded episodes; the share of decided
# frame pairs the oracle labels "the later frame is better"): tests/test_oracle.py asserts the passed ones.
FETCH_CHECK = {"reach": "passed (1.000 decided, tests/test_oracle.py)",
               "push": "passed (0.924 decided, tests/test_oracle.py)",
               "slide": "FAILED (0.879 decided; the puck slides past)",
               "pick-and-place": "passed (1.000 decided, tests/test_oracle.py)"}


def listing() -> list[tuple[str, str, str, str]]:
    """(task, family, goal text or "needs env.goal", oracle rule and check) for every task."""
    table = oracle_check_table()
    out = []
    paper_mw = {spec.env_name for spec in TASKS.values() if spec.family == "metaworld"}
    for name, spec in TASKS.items():
        out.append((name, spec.family, spec.goal, f"{spec.truth_rule}: paper task, tests/test_oracle.py"))
    for base in FETCH:
        spec = task_spec(f"{FETCH_PREFIX}{base}-v4")
        out.append((spec.name, spec.family, "needs env.goal", f"{spec.truth_rule}: {FETCH_CHECK[base]}"))
    out.append((USER_TASK, "user", "needs env.goal; env.id=<id> | env.entry_point=module:Class, env.episode_steps",
                "user-hook (env.truth=module:function) or none"))
    for base in sorted(METAWORLD_V3):
        env_name = f"{base}-v3"
        if env_name in paper_mw:
            continue
        spec = task_spec(METAWORLD_PREFIX + env_name)
        row = table.get(env_name)
        if row is None:
            check = f"{spec.truth_rule}: not checked"
        elif "error" in row:
            check = f"{spec.truth_rule}: not checked ({row['error']})"
        else:
            r = row["rules"][row["rule"]]
            check = (f"{row['rule']}: {'passed' if row['passed'] else 'FAILED'} "
                     f"({r['object_agreement']:.3f} of {r['object_pairs']} pairs, expert {row['expert_successes']})")
        out.append((METAWORLD_PREFIX + env_name, spec.family, spec.goal or "needs env.goal", check))
    return out


# ----------------------------------------------------------------------------- the launcher's check


def check_user_task(cfg) -> str | None:
    """Before any service starts (services/up.py): build a user's env once, reset it, take
    ``CHECK_STEPS`` random steps through both hooks, render once, and write its observation and action
    sizes into ``cfg.env`` (the run's resolved config). None for any other task; else a line for the
    launcher to print. Raises ``UserEnvError`` naming the env or hook that cannot work."""
    spec = cfg.task_spec()
    if spec.family != "user":
        return None
    with TaskEnv(spec, image_size=cfg.env.image_size, seed=cfg.run.seed, render=True, shadows=cfg.env.shadows,
                 observation=cfg.env.observation) as env:
        obs, image, truth = env.reset(seed=cfg.run.seed)
        rng = np.random.default_rng(cfg.run.seed)
        for _ in range(min(CHECK_STEPS, spec.episode_steps)):
            step = env.step(rng.uniform(-1, 1, env.act_dim).astype(np.float32))
        size = cfg.env.image_size
        if image is None or image.shape != (size, size, 3) or image.dtype != np.uint8:
            raise UserEnvError(f"{spec.user.what}: its image is {None if image is None else image.shape}, "
                               f"not ({size}, {size}, 3) uint8")
        obs_dim, act_dim = env.obs_dim, env.act_dim
    for setting, measured in (("observation_dim", obs_dim), ("action_dim", act_dim)):
        given = getattr(cfg.env, setting)
        if given and given != measured:
            raise UserEnvError(f"env.{setting}={given}, but {spec.user.what} has {measured}")
    cfg.env.observation_dim, cfg.env.action_dim = obs_dim, act_dim
    return (f"user env {spec.user.what}: observation {obs_dim}, action {act_dim}, truth "
            f"{'env.truth=' + spec.user.truth if spec.user.truth else 'none (no oracle)'}, success "
            f"{'env.success=' + spec.user.success if spec.user.success else 'from info'}; checked "
            f"({CHECK_STEPS} steps: obj_to_goal {step.truth['obj_to_goal']:.3g}, success {step.success})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m common.envs.catalog", description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", nargs="*", metavar="NAME-v3",
                    help="run the expert check (all Meta-World v3 tasks outside the paper's four, or these)")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--out", default=os.path.join("runs", "tasks-check", os.path.basename(ORACLE_CHECK_TABLE)),
                    help="where the checked table goes (default: %(default)s; it starts as a copy of the stored one)")
    ap.add_argument("--update-table", action="store_true", help="write the stored table in the package instead")
    args = ap.parse_args(argv)
    if args.check is None:
        rows = listing()
        width = max(len(r[0]) for r in rows)
        print(f"{'task':{width}}  {'family':9}  {'oracle rule: expert check':54}  goal")
        rows = sorted(rows, key=lambda r: ("metaworld", "kitchen", "fetch", "user").index(r[1]) if r[0] not in TASKS else -1)
        for task, family, goal, check in rows:
            print(f"{task:{width}}  {family:9}  {check:54}  {goal}")
        print(f"\n{len(rows)} tasks. A task outside the paper's table needs env.goal=\"<the goal in one sentence>\". "
              f"Expert check: make tasks-check ({os.path.relpath(ORACLE_CHECK_TABLE)}; default rule "
              f"{GENERIC_METAWORLD_RULE} where none is stored).")
        return 0
    paper_mw = {spec.env_name for spec in TASKS.values() if spec.family == "metaworld"}
    names = args.check or [f"{b}-v3" for b in METAWORLD_V3 if f"{b}-v3" not in paper_mw]
    for name in names:
        if not name.endswith("-v3") or name[:-3] not in METAWORLD_V3:
            print(f"not a Meta-World v3 task: {name!r}", file=sys.stderr)
            return 2
    out = ORACLE_CHECK_TABLE if args.update_table else args.out
    if not args.update_table:
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        if not os.path.exists(out):
            write_atomic(out, json.dumps(oracle_check_table_file(), indent=1) + "\n")
    print(f"expert check of {len(names)} task(s) → {out}", flush=True)
    for name in names:
        row = check_task(name, episodes=args.episodes)
        write_table({name: row}, out)     # row by row: an interrupted sweep keeps what it measured
        best = row.get("rules", {}).get(row["rule"], {})
        print(f"{name:28} {str(row['rule']):12} passed={row['passed']!s:5} "
              f"agreement={best.get('object_agreement')} pairs={best.get('object_pairs')} "
              f"expert={row.get('expert_successes')} {row.get('error', '')} {row.get('seconds', '')}s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
