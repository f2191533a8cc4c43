"""Tasks by name (metaworld-<name>-v3 + env.goal), ground-truth rules named per task (no fallback),
the expert check that picks a Meta-World task's rule, `make tasks`, and PBRSEnv (gymnasium.Env)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from common.envs import (
    METAWORLD_V3,
    RULES_BY_FAMILY,
    TASKS,
    TRUTH_RULES,
    MissingGoal,
    TaskEnv,
    TaskSpec,
    UnknownTask,
    oracle_check_table,
    task_spec,
)

# Outside the paper's four, with a scripted expert that reaches the goal in < 60 steps (fast).
FAST_GENERIC = ["reach-v3", "button-press-topdown-v3", "faucet-open-v3"]


# ----------------------------------------------------------------------------- table, rules, names


def test_metaworld_list_is_the_installed_metaworlds_and_each_has_an_expert():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    from metaworld.policies import ENV_POLICY_MAP

    assert sorted(f"{n}-v3" for n in METAWORLD_V3) == sorted(ALL_V3_ENVIRONMENTS)
    assert set(ENV_POLICY_MAP) == set(ALL_V3_ENVIRONMENTS)


def test_every_task_names_its_ground_truth_rule():
    expected = {"button-press": "mw-axis-y", "window-open": "mw-axis-x", "drawer-open": "mw-distance",
                "door-open": "mw-axis-x", "microwave": "kitchen-joints", "light-switch": "kitchen-joints",
                "top-burner": "kitchen-joints"}
    assert {n: s.truth_rule for n, s in TASKS.items()} == expected
    for base in METAWORLD_V3:
        spec = task_spec(f"metaworld-{base}-v3")
        assert spec.truth_rule in RULES_BY_FAMILY["metaworld"] and spec.truth_rule in TRUTH_RULES
        assert spec.env_name == f"{base}-v3" and spec.family == "metaworld"


def test_an_unknown_rule_or_family_is_an_error_not_a_guess():
    with pytest.raises(ValueError, match="truth_rule"):
        TaskSpec("x", "metaworld", "g", 500, 300, {"paper": 18, "full": 39}, 4, truth_rule="kitchen-joints")
    with pytest.raises(ValueError, match="truth_rule"):
        TaskSpec("x", "metaworld", "g", 500, 300, {"paper": 18, "full": 39}, 4)       # none named
    with pytest.raises(ValueError, match="family"):
        TaskSpec("x", "gazebo", "g", 50, 300, {"paper": 10, "full": 10}, 4, truth_rule="mw-distance")
    with pytest.raises(ValueError, match="truth_rule"):
        TaskSpec("x", "fetch", "g", 50, 300, {"paper": 10, "full": 10}, 4, truth_rule="mw-distance")
    with pytest.raises(ValueError, match="UserEnv"):
        TaskSpec("user", "user", "g", 50, 300, {"paper": 6, "full": 6}, 2, truth_rule="user-hook")   # no UserEnv
    env = TaskEnv("button-press", image_size=16, seed=0, render=False)
    try:
        env.reset()
        env._env.rule = "made-up"
        with pytest.raises(ValueError, match="made-up"):
            env._env.truth()
    finally:
        env.close()


def test_unknown_names_stop_with_the_choices_and_how_to_name_metaworld():
    for bad in ("kettle", "metaworld-reach", "metaworld-kettle-v3", "metaworld/kettle-v3", "fetch/reach-v1", 3):
        with pytest.raises(UnknownTask) as info:
            task_spec(bad)
        message = str(info.value)
        assert repr(bad) in message and "metaworld-<name>-v3" in message and "env.goal" in message
        assert all(name in message for name in TASKS)
    assert "no Meta-World v3 task 'kettle-v3'" in str(pytest.raises(UnknownTask, task_spec, "metaworld-kettle-v3").value)
    message = str(pytest.raises(UnknownTask, task_spec, "kettle").value)
    assert "fetch-<name>-v4" in message and "env.entry_point=module:Class" in message   # and how to bring one's own
    assert "spec_of" in str(pytest.raises(UnknownTask, task_spec, "user").value)       # a user env is the config's


def test_unknown_names_suggest_the_closest_spellings_across_families():
    def did_you_mean(bad):
        return str(pytest.raises(UnknownTask, task_spec, bad).value).split("did you mean ")[1].split("?")[0].split(" or ")

    assert did_you_mean("pick-place")[0] == "metaworld-pick-place-v3"       # a real Meta-World task, bare
    assert did_you_mean("fetch-push")[0] == "fetch-push-v4"                  # the family it was written with first
    assert did_you_mean("metaworld-reach-v2")[0] == "metaworld-reach-v3"
    assert did_you_mean("buton-press")[0] == "button-press"                  # a typo of one of the paper's
    assert "did you mean" not in str(pytest.raises(UnknownTask, task_spec, "zzzzzz").value)
    for names in (did_you_mean(b) for b in ("pick-place", "microwav", "fetch-reach")):
        for name in names:
            task_spec(name)                                                 # every suggestion is a real task


def test_a_task_outside_the_papers_table_needs_a_goal():
    from common.config import ConfigError, load_config

    assert task_spec("metaworld-reach-v3").goal is None
    with pytest.raises(MissingGoal, match='env.goal="'):
        task_spec("metaworld-reach-v3", require_goal=True)
    assert task_spec("metaworld-reach-v3", "Reach the goal.", require_goal=True).goal == "Reach the goal."
    with pytest.raises(ValueError, match="sentence"):
        task_spec("metaworld-reach-v3", "  ")
    with pytest.raises(ConfigError, match="env.goal"):
        load_config(overrides=["env.task=metaworld-reach-v3"])
    cfg = load_config(overrides=["env.task=metaworld-reach-v3", "env.goal=Reach the goal."])
    assert cfg.env.task == "metaworld-reach-v3" and cfg.env.goal == "Reach the goal."
    # "metaworld/<name>-v3" reads as metaworld-<name>-v3, the name a run (its folder, its run name) carries
    assert task_spec("metaworld/reach-v3").name == "metaworld-reach-v3"
    assert load_config(overrides=["env.task=metaworld/reach-v3", "env.goal=Reach it."]).env.task == "metaworld-reach-v3"
    # the paper's four by their Meta-World names are the paper's tasks
    assert task_spec("metaworld/door-open-v3") is TASKS["door-open"]
    assert task_spec("metaworld-door-open-v3") is TASKS["door-open"]
    assert load_config(overrides=["env.task=metaworld-door-open-v3"]).env.task == "door-open"
    with pytest.raises(ConfigError, match="metaworld-<name>-v3"):
        load_config(overrides=["env.task=kettle"])


# ----------------------------------------------------------------------------- a generic Meta-World task


@pytest.mark.slow
def test_generic_metaworld_task_has_the_papers_episode_structure():
    env = TaskEnv("metaworld-reach-v3", image_size=16, seed=0, render=False)
    try:
        assert (env.obs_dim, env.act_dim, env.spec.episode_steps) == (18, 4, 500)
        u = env._env.u
        obs, _, truth = env.reset()
        before = dict(vars(u))
        _, info = u.evaluate_state(u._last_stable_obs, np.zeros(4, np.float32))
        assert truth["obj_to_goal"] == pytest.approx(float(info["obj_to_target"]))   # reported, at reset too
        assert vars(u).keys() == before.keys()
        rng = np.random.default_rng(0)
        successes = 0
        for t in range(1, 501):
            action = env.expert_action(obs) if t < 100 else rng.uniform(-1, 1, 4)
            step = env.step(action)
            obs = step.obs
            _, info = u.evaluate_state(u._last_stable_obs, np.clip(np.asarray(action, np.float32), -1, 1))
            assert step.success == bool(info["success"]) and step.reward == float(step.success)
            assert step.truth["obj_to_goal"] == pytest.approx(float(info["obj_to_target"]))
            assert step.terminated is False and step.truncated is (t == 500)
            successes += step.success
        assert successes > 0
    finally:
        env.close()


def test_vectorised_agreement_is_the_oracles_rule():
    from common.envs.catalog import later_frame_agreement
    from common.labeling.oracle import NO_PREFERENCE, preference

    rng = np.random.default_rng(3)
    obj = np.round(rng.uniform(0, 0.01, 60), 4)          # many ties within the tolerance
    grip = np.round(rng.uniform(0, 0.01, 60), 4)
    got = later_frame_agreement(obj, grip)
    want = {"object_pairs": 0, "object_later": 0, "decided_pairs": 0, "decided_later": 0}
    for i in range(60):
        for j in range(i + 1, 60):
            y = preference({"obj_to_goal": obj[i], "grip_to_obj": grip[i]},
                           {"obj_to_goal": obj[j], "grip_to_obj": grip[j]})
            if y != NO_PREFERENCE:
                want["decided_pairs"] += 1
                want["decided_later"] += y == 1
                if abs(obj[i] - obj[j]) > 1e-3:
                    want["object_pairs"] += 1
                    want["object_later"] += y == 1
    assert got == want and got["object_pairs"] > 100


@pytest.mark.slow
@pytest.mark.parametrize("env_name", FAST_GENERIC)
def test_expert_check_on_tasks_outside_the_papers_four(env_name):
    """The task builds, renders with every marker hidden, its expert reaches the goal, and the oracle
    prefers the later expert frame in >= 90 % of the pairs whose object state differs; the stored
    table (common/envs/metaworld_oracle_check.json) holds the rule this check picks."""
    from common.envs.catalog import PASS_AGREEMENT, check_task

    row = check_task(env_name)
    assert row["renders_markers_hidden"] and row["expert_successes"] == "2/2", row
    assert row["passed"], row
    best = row["rules"][row["rule"]]
    assert best["object_agreement"] >= PASS_AGREEMENT and best["object_pairs"] >= 100
    stored = oracle_check_table()[env_name]
    assert stored["rule"] == row["rule"] and stored["passed"]
    assert task_spec(f"metaworld-{env_name}").truth_rule == row["rule"]


# Every Meta-World v3 task outside the paper's four whose stored expert check failed, and why (docs/tasks.md,
# "Naming a task"): listed here so that none is dropped silently, and so that a change of the check's
# outcome shows. `make tasks-check` measures them again.
CHECK_FAILURES = {
    "basketball-v3": "agreement 0.889", "box-close-v3": "agreement 0.827", "disassemble-v3": "agreement 0.694",
    "drawer-close-v3": "agreement 0.604: the drawer first drifts open while the expert reaches for it",
    "push-back-v3": "agreement 0.203", "peg-insert-side-v3": "the expert reached the goal in 1 of 2 episodes",
    "soccer-v3": "the expert reached the goal in 1 of 2 episodes",
}
PAPER_MW = {spec.env_name for spec in TASKS.values() if spec.family == "metaworld"}
OTHER_MW = sorted(f"{b}-v3" for b in METAWORLD_V3 if f"{b}-v3" not in PAPER_MW)


@pytest.mark.slow
@pytest.mark.parametrize("env_name", OTHER_MW if os.environ.get("PBRS_TEST_PROFILE") != "fast" else FAST_GENERIC)
def test_every_metaworld_task_builds_renders_without_markers_and_has_its_expert_check(env_name):
    """Every Meta-World v3 task outside the paper's four (make test; the inner loop: three): it builds,
    steps and renders with every marker absent from the picture, and the stored expert check
    (common/envs/metaworld_oracle_check.json) says the oracle prefers the later expert frame in >= 90 % of
    >= 100 object-decided pairs — or the task is in CHECK_FAILURES with its reason."""
    from common.envs.catalog import PASS_AGREEMENT, _markers_hidden

    with TaskEnv(task_spec(f"metaworld-{env_name}", "Do the task."), image_size=32, seed=0) as env:
        _, image, _ = env.reset()
        step = env.step(np.zeros(env.act_dim, np.float32))
        assert _markers_hidden(env, image) and _markers_hidden(env, step.image), env_name
    row = oracle_check_table()[env_name]
    best = row["rules"][row["rule"]]
    assert row["renders_markers_hidden"] and task_spec(f"metaworld-{env_name}").truth_rule == row["rule"]
    if env_name in CHECK_FAILURES:
        assert not row["passed"], f"{env_name} passes its check now: take it out of CHECK_FAILURES"
    else:
        assert row["passed"] and row["expert_successes"] == "2/2", row
        assert best["object_agreement"] >= PASS_AGREEMENT and best["object_pairs"] >= 100, row


@pytest.mark.slow
def test_a_degenerate_reported_distance_is_passed_over_by_the_check():
    """door-open's env reports obj_to_target = 0 always; the check orders rules and must not pick it."""
    from common.envs.catalog import check_task

    row = check_task("door-open-v3", episodes=1)
    assert row["rules"]["mw-reported"]["object_pairs"] == 0
    assert row["rule"] != "mw-reported" and row["passed"], row


def test_stored_table_rows_are_consistent():
    table = oracle_check_table()
    assert table, "common/envs/metaworld_oracle_check.json: make tasks-check ARGS=--update-table writes it"
    for name, row in table.items():
        assert name.endswith("-v3") and name[:-3] in METAWORLD_V3
        if "error" in row:
            continue
        assert row["rule"] in RULES_BY_FAMILY["metaworld"]
        best = row["rules"][row["rule"]]
        if row["passed"]:
            assert best["object_agreement"] >= 0.9 and best["object_pairs"] >= 100


def test_make_tasks_lists_every_task(capsys):
    from common.envs.catalog import main

    assert main([]) == 0
    out = capsys.readouterr().out
    for name in TASKS:
        assert name in out
    for base in METAWORLD_V3:
        if base not in TASKS:
            assert f"metaworld-{base}-v3" in out
    assert "needs env.goal" in out and "Press a button." in out
    for name in ("fetch-reach-v4", "fetch-push-v4", "fetch-slide-v4", "fetch-pick-and-place-v4"):
        assert name in out
    family = {line.split()[0]: line.split()[1] for line in out.splitlines()[1:] if len(line.split()) > 2}
    assert (family["drawer-open"], family["microwave"], family["metaworld-reach-v3"], family["fetch-push-v4"],
            family["user"]) == ("metaworld", "kitchen", "metaworld", "fetch", "user")
    assert "env.entry_point" in out and "user-hook" in out


def test_config_warns_when_the_oracle_rule_is_unchecked_or_failed(monkeypatch):
    import common.envs.spec as spec
    from common.config import load_config

    monkeypatch.setattr(spec, "oracle_check_table", lambda: {"reach-v3": {"rule": "mw-reported", "passed": False}})
    cfg = load_config(overrides=["env.task=metaworld-reach-v3", "env.goal=Reach the goal."])
    assert any("failed the expert check" in w for w in cfg.warnings())
    monkeypatch.setattr(spec, "oracle_check_table", lambda: {})
    assert any("not checked" in w for w in cfg.warnings())
    assert not any("expert check" in w for w in load_config().warnings())


# ----------------------------------------------------------------------------- gymnasium.Env


USER_EXAMPLE = ["env.entry_point=examples.point_reach:PointReachEnv", "env.episode_steps=100", "env.camera=top",
                "env.goal=Move the blue ball onto the green pad.", "env.success=examples.point_reach:success",
                "env.truth=examples.point_reach:truth"]


@pytest.mark.slow
@pytest.mark.parametrize("task", ["metaworld-reach-v3", "microwave", "fetch-push-v4", "user"])
def test_pbrs_env_passes_gymnasiums_env_checker(task):
    """One task of each family: metaworld, kitchen, fetch, user (the worked example)."""
    from gymnasium.utils.env_checker import check_env

    from common.envs.gym_env import PBRSEnv

    if task == "user":
        from common.config import load_config

        task = load_config("smoke", overrides=USER_EXAMPLE).task_spec()
    goal = "Reach the goal." if isinstance(task, str) and task.startswith(("metaworld", "fetch")) else None
    env = PBRSEnv(task, goal=goal, render_mode="rgb_array", image_size=32)
    try:
        check_env(env, skip_render_check=False)
        obs, info = env.reset(seed=1)
        assert env.observation_space.contains(obs) and set(info) >= {"truth", "success", "goal"}
        frame = env.render()
        assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8 and frame.std() > 5
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert reward in (0.0, 1.0) and terminated is False and truncated is False and "dense_reward" in info
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", ["drawer-open", "light-switch"])
def test_reset_with_a_seed_is_reproducible(task):
    from common.envs.gym_env import PBRSEnv

    def episode(env, seed, n=15):
        obs, info = env.reset(seed=seed)
        out = [obs]
        for _ in range(n):
            out.append(env.step(env.expert_action(out[-1]))[0])
        return np.stack(out), info["truth"]

    a, b = PBRSEnv(task), PBRSEnv(task)       # two envs made alike: the same episode from the same seed
    try:
        first, truth = episode(a, 5)
        episode(a, None)                                       # an unseeded episode between
        again, truth_again = episode(a, 5)
        other_env, _ = episode(b, 5)
        np.testing.assert_array_equal(first, again)
        np.testing.assert_array_equal(first, other_env)
        assert truth == truth_again
        different, _ = episode(a, 6)
        assert not np.array_equal(first, different)
    finally:
        a.close()
        b.close()


@pytest.mark.slow
def test_pbrs_env_with_standard_wrappers():
    from dataclasses import replace

    import gymnasium as gym

    import common.envs.gym_env  # noqa: F401 — registers PBRS/Task-v0

    short = replace(task_spec("button-press"), episode_steps=60)    # as env.episode_steps=60 makes it (spec_of)
    env = gym.wrappers.RecordEpisodeStatistics(
        gym.make("PBRS/Task-v0", task=short, render_mode="rgb_array", image_size=32, image_in_info=True))
    try:
        obs, info = env.reset(seed=0)
        assert info["image"].shape == (32, 32, 3) and info["goal"] == "Press a button."
        for t in range(500):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            if truncated:
                break
        assert t == 59 and not terminated and info["episode"]["l"] == 60
    finally:
        env.close()


def test_a_generic_metaworld_task_gets_the_metaworld_prompt_without_a_warning(caplog):
    from common.labeling.vlm.prompts import PromptLibrary, get_template

    with caplog.at_level("WARNING", logger="labeler.prompts"):
        template = PromptLibrary().template_for("metaworld-reach-v3")
    assert template == get_template("metaworld") and not caplog.records


def test_an_experiment_names_a_metaworld_cell_folder_without_a_slash(tmp_path):
    from experiments.spec import load_spec

    path = tmp_path / "mw.yaml"
    path.write_text("budget: 1000\ntasks: [metaworld/reach-v3, button-press]\nmethods: [sparse]\nseeds: 1\n"
                    "profile: cpu\noverrides: {env.goal: Reach the red target.}\n")
    spec = load_spec(path)
    assert spec.tasks == ["metaworld-reach-v3", "button-press"]
    assert [str(c.path) for c in spec.cells()] == ["metaworld-reach-v3/sparse/seed-0", "button-press/sparse/seed-0"]


# ----------------------------------------------------------------------------- Fetch (Gymnasium-Robotics)


def test_fetch_tasks_are_named_like_metaworlds_and_their_sizes_come_from_the_table(monkeypatch):
    import gymnasium as gym

    from common.envs import action_dim, observation_dim

    def no_env(*a, **k):
        raise AssertionError("the task table must not build an env")

    monkeypatch.setattr(gym, "make", no_env)
    for name, gym_id, obs, rule in (("fetch-reach-v4", "FetchReach-v4", 13, "goal-distance-gripper"),
                                    ("fetch-push-v4", "FetchPush-v4", 28, "goal-distance"),
                                    ("fetch-slide-v4", "FetchSlide-v4", 28, "goal-distance"),
                                    ("fetch-pick-and-place-v4", "FetchPickAndPlace-v4", 28, "goal-distance")):
        spec = task_spec(name)
        assert task_spec(gym_id).name == name and "/" not in name     # the Gymnasium id reads the same
        assert (spec.family, spec.env_name, spec.truth_rule, spec.episode_steps) == ("fetch", gym_id, rule, 50)
        assert observation_dim(name) == observation_dim(name, "full") == obs and action_dim(name) == 4
        assert spec.goal is None and spec.truth_rule in TRUTH_RULES
    from common.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="env.goal"):
        load_config("smoke", overrides=["env.task=fetch-push-v4"])
    cfg = load_config("smoke", overrides=["env.task=FetchPush-v4", "env.goal=Push the block to the goal.",
                                          "env.episode_steps=30"])
    assert cfg.env.task == "fetch-push-v4" and cfg.task_spec().episode_steps == 30
    assert not any("expert check" in w for w in cfg.warnings())
    slide = load_config("smoke", overrides=["env.task=fetch-slide-v4", "env.goal=Slide the puck to the goal."])
    assert any("fetch-slide-v4" in w and "failed" in w for w in slide.warnings())
    with pytest.raises(ConfigError, match="at most 500"):
        load_config("smoke", overrides=["env.task=metaworld-reach-v3", "env.goal=Reach.", "env.episode_steps=501"])


@pytest.mark.slow
def test_fetch_episode_structure_truth_and_hidden_goal_marker():
    """Sparse reward from info["is_success"], never terminated, truncated at env.episode_steps (50 by
    default), truth from the GoalEnv's own goals, the red goal marker absent from the pixels."""
    from dataclasses import replace

    from common.envs import TaskEnv

    spec = replace(task_spec("fetch-push-v4", "Push the block to the goal."), episode_steps=12)
    with TaskEnv(spec, image_size=64, seed=0) as env, \
            TaskEnv(spec, image_size=64, seed=0, hide_markers=False) as shown:
        assert set(env.hidden_sites) == {"target0", "object0"}
        obs, image, truth = env.reset(seed=2)
        shown.reset(seed=2)
        shown._env.u._render_callback()                 # the env's own: puts its marker at the goal
        g = env._env.goal_obs
        assert obs.shape == (28,) and np.allclose(obs[-3:], g["desired_goal"])
        assert truth["obj_to_goal"] == pytest.approx(np.linalg.norm(g["achieved_goal"] - g["desired_goal"]))
        assert truth["grip_to_obj"] == pytest.approx(np.linalg.norm(g["observation"][:3] - g["observation"][3:6]))

        def red(im):
            return int(((im[..., 0] > 180) & (im[..., 1] < 60) & (im[..., 2] < 60)).sum())

        assert red(image) == 0 and red(shown.render()) > 0
        for t in range(12):
            step = env.step(env.expert_action(obs))
            obs = step.obs
            success = bool(env._env.u._is_success(env._env.goal_obs["achieved_goal"], env._env.goal_obs["desired_goal"]))
            assert step.reward == float(success) and step.success == success and step.terminated is False
            assert step.dense_reward == pytest.approx(-step.truth["obj_to_goal"])
            assert step.truncated == (t == 11)
            # within the bounds a receiver accepts (common/protocol/provenance.py chunk_problem: the task table's)
            low, high = spec.dense_reward_range
            assert np.abs(obs).max() < spec.obs_bound and low <= step.dense_reward <= high
            assert 0 <= min(step.truth.values()) and max(step.truth.values()) < spec.obs_bound
    with TaskEnv("fetch-reach-v4", image_size=16, seed=0, render=False) as reach:
        _, _, truth = reach.reset(seed=0)
        assert truth["grip_to_obj"] == 0.0 and reach.spec.episode_steps == 50     # the gripper IS the goal's


def test_the_expert_check_writes_outside_the_package_unless_asked(tmp_path, monkeypatch, capsys):
    """make tasks-check measures into runs/tasks-check/ (a copy of the stored table with its rows measured
    again); only --update-table writes the stored table in the package."""
    import json

    from common.envs import catalog

    stored = open(catalog.ORACLE_CHECK_TABLE, "rb").read()
    monkeypatch.setattr(catalog, "check_task", lambda name, episodes: {"rule": "mw-distance", "passed": True,
                                                                         "rules": {}, "measured": "here"})
    out = tmp_path / "check.json"
    assert catalog.main(["--check", "reach-v3", "--out", str(out)]) == 0
    table = json.loads(out.read_text())
    assert table["tasks"]["reach-v3"]["measured"] == "here"
    assert len(table["tasks"]) == len(json.loads(stored)["tasks"])        # the other rows are the stored ones
    assert open(catalog.ORACLE_CHECK_TABLE, "rb").read() == stored       # the package is untouched
    assert str(out) in capsys.readouterr().out
