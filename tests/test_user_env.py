"""A user's own Gymnasium env (common/envs/user.py): config, the launcher's check before any service
starts, hooks that cannot work stop the run naming the hook, and the worked example."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.config import ConfigError, load_config
from common.envs import TaskEnv
from common.envs.catalog import check_user_task
from common.envs.spec import UserEnvError

ROOT = Path(__file__).resolve().parent.parent

EXAMPLE = ["env.entry_point=examples.point_reach:PointReachEnv", "env.episode_steps=100", "env.camera=top",
           "env.goal=Move the blue ball onto the green pad.", "env.success=examples.point_reach:success",
           "env.truth=examples.point_reach:truth"]
LINE = ["env.entry_point=tests.user_hooks:LineEnv", "env.episode_steps=20", "env.goal=Move the dot to the right.",
        "env.truth=tests.user_hooks:line_truth"]


def config(args, profile="smoke"):
    return load_config(profile, overrides=list(args))


def test_a_user_env_is_named_user_and_needs_its_episode_length_and_goal():
    cfg = config(EXAMPLE)
    spec = cfg.task_spec()
    assert cfg.env.task == "user" and spec.family == "user" and spec.truth_rule == "user-hook"
    assert spec.episode_steps == 100 and spec.camera == "top"
    with pytest.raises(ConfigError, match="env.episode_steps"):
        config([a for a in EXAMPLE if not a.startswith("env.episode_steps")])
    with pytest.raises(ConfigError, match="env.goal"):
        config([a for a in EXAMPLE if not a.startswith("env.goal")])
    with pytest.raises(ConfigError, match="exactly one"):
        config(EXAMPLE + ["env.id=FetchReach-v4"])
    with pytest.raises(ConfigError, match="env.task=user"):
        config(EXAMPLE + ["env.task=button-press"])
    with pytest.raises(ConfigError, match="module:function"):
        config(EXAMPLE + ["env.truth=examples.point_reach.truth"])
    with pytest.raises(ConfigError, match="only a user's own env"):
        config(["env.truth=examples.point_reach:truth"])
    assert config(EXAMPLE + ["env.task=user-ball"]).task_spec().name == "user-ball"
    with pytest.raises(ConfigError, match="exactly one of env.id"):
        config(["env.task=user", "env.goal=Do it.", "env.episode_steps=10"])


def test_without_truth_the_oracle_refuses_and_a_vlm_backend_still_works():
    no_truth = [a for a in EXAMPLE if not a.startswith("env.truth")]
    with pytest.raises(ConfigError, match="labeler.backend=oracle needs the env's ground truth.*env.truth"):
        config(no_truth)
    cfg = config(no_truth + ["labeler.backend=openai", "labeler.base_url=http://vlm:8000/v1"])
    assert cfg.task_spec().truth_rule == "none"
    assert config(no_truth + ["run.method=sparse"]).task_spec().truth_rule == "none"   # no labels: no oracle


def test_the_learner_never_builds_the_env_it_reads_the_measured_sizes():
    from common.envs import action_dim, observation_dim

    cfg = config(EXAMPLE)
    with pytest.raises(ValueError, match="env.observation_dim"):
        observation_dim(cfg.task_spec())
    line = check_user_task(cfg)
    assert "observation 6, action 2" in line
    assert (cfg.env.observation_dim, cfg.env.action_dim) == (6, 2)
    assert observation_dim(cfg.task_spec()) == 6 and action_dim(cfg.task_spec()) == 2
    cfg2 = config(EXAMPLE + ["env.observation_dim=7"])
    with pytest.raises(ValueError, match="env.observation_dim=7.*has 6"):
        check_user_task(cfg2)
    assert check_user_task(config(["env.task=metaworld-reach-v3", "env.goal=Reach."])) is None   # nothing to check


@pytest.mark.parametrize("setting, path, fragment", [
    ("truth", "tests.no_such_module:truth", "env.truth=tests.no_such_module:truth: cannot import module"),
    ("truth", "tests.user_hooks:no_such_function", "env.truth=tests.user_hooks:no_such_function: module"),
    ("success", "tests.user_hooks:NOT_CALLABLE", "env.success=tests.user_hooks:NOT_CALLABLE: 'NOT_CALLABLE' is a int"),
    ("truth", "tests.user_hooks:truth_raises", "env.truth=tests.user_hooks:truth_raises raised ZeroDivisionError"),
    ("success", "tests.user_hooks:success_raises", "env.success=tests.user_hooks:success_raises raised KeyError"),
    ("truth", "tests.user_hooks:truth_wrong_type", "env.truth=tests.user_hooks:truth_wrong_type must return"),
    ("truth", "tests.user_hooks:truth_negative", "env.truth=tests.user_hooks:truth_negative must return"),
    ("success", "tests.user_hooks:success_wrong_type", "env.success=tests.user_hooks:success_wrong_type must return a bool"),
    ("entry_point", "tests.user_hooks:NoSuchEnv", "env.entry_point=tests.user_hooks:NoSuchEnv: module"),
])
def test_a_hook_that_cannot_work_stops_the_check_naming_it(setting, path, fragment):
    args = [a for a in EXAMPLE if not a.startswith(f"env.{setting}=")] + [f"env.{setting}={path}"]
    with pytest.raises(UserEnvError) as e:
        check_user_task(config(args))
    assert fragment in str(e.value)


def test_a_user_env_that_draws_itself_with_dict_observations_and_info_success():
    cfg = config(LINE)
    check_user_task(cfg)
    assert (cfg.env.observation_dim, cfg.env.action_dim) == (2, 1)      # Dict {goal, x} flattened
    with TaskEnv(cfg.task_spec(), image_size=32, seed=0) as env:
        obs, image, truth = env.reset(seed=3)
        assert image.shape == (32, 32, 3) and image.dtype == np.uint8 and (image[..., 0] == 0).any()   # the dot
        x0 = obs[1]
        step = env.step(np.ones(1, np.float32))           # +1 is the env's +0.1
        assert step.obs[1] == pytest.approx(min(x0 + 0.1, 1.0), abs=1e-6)
        assert step.truth["obj_to_goal"] == pytest.approx(abs(step.obs[1] - 0.8), abs=1e-6)
        for _ in range(18):
            step = env.step(np.ones(1, np.float32))
        assert step.success and step.reward == 1.0 or abs(step.obs[1] - 0.8) >= 0.05
        step = env.step(np.ones(1, np.float32))
        assert step.truncated and not step.terminated
    with pytest.raises(UserEnvError, match="env.camera"):
        check_user_task(config(LINE + ["env.camera=top"]))
    with pytest.raises(UserEnvError, match="ended its episode itself"):
        check_user_task(config([a.replace("LineEnv", "EndsEarly") for a in LINE]))


@pytest.mark.slow
def test_the_launcher_stops_before_any_service_starts_naming_the_hook(tmp_path):
    cmd = [sys.executable, "-m", "services.up", "--profile", "smoke", "run.name=badhook", f"run.runs_dir={tmp_path}",
           *[a for a in EXAMPLE if not a.startswith("env.truth=")], "env.truth=tests.user_hooks:truth_raises"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl")))
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "env.truth=tests.user_hooks:truth_raises raised ZeroDivisionError" in proc.stderr
    assert not (tmp_path / "badhook").exists()          # no run folder, no service's log: nothing started


def test_the_worked_example_renders_its_pad_without_its_marker():
    cfg = config(EXAMPLE)
    check_user_task(cfg)
    with TaskEnv(cfg.task_spec(), image_size=64, seed=0) as env:
        assert env.hidden_sites == ["goal_marker"]
        _, image, truth = env.reset(seed=0)
        red = (image[..., 0] > 200) & (image[..., 1] < 60) & (image[..., 2] < 60)
        green = (image[..., 1] > 150) & (image[..., 0] < 100)
        assert not red.any() and green.sum() > 5 and truth["grip_to_obj"] == 0.0


def test_env_kwargs_reach_the_constructor_and_a_user_task_gets_the_generic_prompt(caplog):
    from common.labeling.vlm.prompts import FAMILY_TEMPLATE, PromptLibrary, get_template

    cfg = config(EXAMPLE + ["env.kwargs={size: 64}"])
    assert cfg.env.kwargs == {"size": 64}
    with TaskEnv(cfg.task_spec(), image_size=48, seed=0, render=False) as env:
        assert env._env.env.size == 64
    with caplog.at_level("WARNING"):
        assert PromptLibrary().template_for("user") is get_template(FAMILY_TEMPLATE["user"])
    assert not caplog.records


@pytest.mark.slow
def test_a_registered_id_wrapped_as_a_user_env_reads_success_from_info():
    """env.id (module:Id-v0 imports the registering module): Gymnasium-Robotics' FetchReach as a user's
    env — a Dict observation flattened in key order (achieved_goal 3, desired_goal 3, observation 10),
    success from its info["is_success"], no truth hook: a VLM labeler only."""
    args = ["env.id=gymnasium_robotics:FetchReach-v4", "env.episode_steps=10", "env.goal=Reach the goal.",
            "labeler.backend=openai", "labeler.base_url=http://vlm:8000/v1"]
    cfg = config(args)
    line = check_user_task(cfg)
    assert (cfg.env.observation_dim, cfg.env.action_dim) == (16, 4) and "truth none (no oracle)" in line
    with TaskEnv(cfg.task_spec(), image_size=48, seed=0) as env:
        assert "target0" in env.hidden_sites
        obs, image, truth = env.reset(seed=0)
        assert truth == {"obj_to_goal": 0.0, "grip_to_obj": 0.0}          # rule none: no preference anywhere
        for t in range(10):
            step = env.step(np.zeros(4, np.float32))
            assert step.reward in (0.0, 1.0) and step.truncated == (t == 9)
