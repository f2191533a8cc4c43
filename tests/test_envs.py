"""common.envs: the paper's seven tasks behind TaskEnv (small images, short rollouts)."""

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from common.envs import TASKS, TaskEnv, UnknownTask, task_spec

METAWORLD = ["button-press", "window-open", "drawer-open", "door-open"]
KITCHEN = ["microwave", "light-switch", "top-burner"]
ALL = METAWORLD + KITCHEN
SIZE = 64

pytestmark = pytest.mark.xdist_group("envs")     # one worker builds the shared envs (conftest task_envs)

# Goal descriptions, copied by hand from the paper's goal-description table (appendix).
PAPER_GOALS = {
    "button-press": "Press a button.",
    "window-open": "Push and open a window.",
    "drawer-open": "Open a drawer.",
    "door-open": "Open a door with a revolving joint.",
    "microwave": "Open the microwave door.",
    "light-switch": "Flip the switch on the panel to turn on the stove light.",
    "top-burner": "Turn the oven knob that activates the top left burner.",
}

# The goal test each family uses (Meta-World's evaluate_state thresholds; Kitchen's BONUS_THRESH).
SUCCESS_BELOW = {"button-press": 0.02, "window-open": 0.05, "drawer-open": 0.03,
                 "door-open": 0.08, "microwave": 0.3, "light-switch": 0.3, "top-burner": 0.3}


# ----------------------------------------------------------------------------- task table


@pytest.mark.slow
def test_task_table_matches_the_paper():
    assert list(TASKS) == ALL
    for name, spec in TASKS.items():
        assert spec.name == name
        assert spec.goal == PAPER_GOALS[name]
        if name in METAWORLD:
            assert (spec.family, spec.episode_steps, spec.default_image_size) == ("metaworld", 500, 300)
        else:
            assert (spec.family, spec.episode_steps, spec.default_image_size) == ("kitchen", 280, 360)
    assert task_spec("door-open") is TASKS["door-open"]


@pytest.mark.slow
def test_unknown_task_names_the_valid_ones():
    with pytest.raises(UnknownTask) as info:
        task_spec("button-press-v3")
    assert isinstance(info.value, ValueError)
    message = str(info.value)
    assert "button-press-v3" in message
    for name in ALL:
        assert name in message
    with pytest.raises(UnknownTask):
        TaskEnv("kettle", image_size=SIZE, seed=0, render=False)


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def rendering_envs():
    envs = {}
    yield envs
    for env in envs.values():
        env.close()


def _rendering_env(envs, task):
    if task not in envs:
        envs[task] = TaskEnv(task, image_size=SIZE, seed=0, render=True)
    return envs[task]


@pytest.fixture(scope="module")
def state_envs(task_envs):
    return {task: task_envs(task) for task in ALL}


def _finite_truth(truth):
    assert set(truth) == {"obj_to_goal", "grip_to_obj"}
    assert all(isinstance(v, float) and math.isfinite(v) and v >= 0 for v in truth.values())


# ----------------------------------------------------------------------------- construct/step/render


@pytest.mark.slow
@pytest.mark.parametrize("task", ALL)
def test_constructs_resets_steps_and_renders(rendering_envs, task):
    env = _rendering_env(rendering_envs, task)
    assert (env.obs_dim, env.act_dim) == ((18, 4) if task in METAWORLD else (59, 9))   # the paper's 18-d state
    from common.envs import action_dim
    assert action_dim(task) == env.act_dim          # the task table says what the simulator has
    assert env.action_low.shape == env.action_high.shape == (env.act_dim,)
    obs, image, truth = env.reset()
    assert obs.shape == (env.obs_dim,) and obs.dtype == np.float32
    assert image.shape == (SIZE, SIZE, 3) and image.dtype == np.uint8
    assert image.std() > 5  # a real picture, not a blank buffer
    _finite_truth(truth)
    rng = np.random.default_rng(0)
    previous = image
    for _ in range(4):
        step = env.step(rng.uniform(env.action_low, env.action_high))
        assert step.obs.shape == (env.obs_dim,) and step.obs.dtype == np.float32
        assert step.image.shape == (SIZE, SIZE, 3) and step.image.dtype == np.uint8
        assert step.terminated is False and step.truncated is False
        assert step.reward in (0.0, 1.0) and step.reward == float(step.success)
        assert isinstance(step.dense_reward, float) and math.isfinite(step.dense_reward)
        _finite_truth(step.truth)
    assert not np.array_equal(step.image, previous)  # the image shows the new state
    np.testing.assert_array_equal(step.image, env.render())


@pytest.mark.slow
def test_step_checks_its_input():
    env = TaskEnv("button-press", image_size=SIZE, seed=0, render=False)
    try:
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(4))
        env.reset()
        with pytest.raises(ValueError, match="shape"):
            env.step(np.zeros(9))
        with pytest.raises(RuntimeError, match="render=False"):
            env.render()
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", ["button-press", "microwave"])
def test_truncated_exactly_at_episode_steps_and_never_terminated(task, task_envs):
    env = task_envs(task)
    n = env.spec.episode_steps
    rng = np.random.default_rng(1)
    obs, image, _ = env.reset()
    assert image is None
    for t in range(1, n + 1):
        step = env.step(rng.uniform(env.action_low, env.action_high))
        assert step.terminated is False
        assert step.truncated is (t == n), t
        assert step.image is None
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(env.act_dim))
    env.reset()                                     # a new episode runs its full length again
    assert env.step(np.zeros(env.act_dim)).truncated is False


@pytest.mark.slow
def test_metaworld_object_positions_change_per_episode_and_follow_the_seed():
    def positions(seed, episodes=4):
        env = TaskEnv("drawer-open", image_size=SIZE, seed=seed, render=False)
        try:
            return [tuple(np.round(env.reset()[0][4:7], 5)) for _ in range(episodes)]
        finally:
            env.close()

    a, b, c = positions(7), positions(7), positions(8)
    assert a == b                      # reproducible from the seed
    assert len(set(a)) >= 3            # new object position (almost) every episode
    assert a != c                      # another seed, other positions


# ----------------------------------------------------------------------------- markers


def _marker_green(image):
    r, g, b = (image[..., i].astype(int) for i in range(3))
    return (g > 100) & (r < 60) & (b < 60)


@pytest.mark.slow
def test_hidden_markers_are_absent_from_the_pixels():
    # door-open shows Meta-World's green goal orb on the table; nothing else in it is that green.
    shown = TaskEnv("door-open", image_size=128, seed=3, hide_markers=False)
    hidden = TaskEnv("door-open", image_size=128, seed=3, hide_markers=True)
    try:
        obs_s, img_s, _ = shown.reset()
        obs_h, img_h, _ = hidden.reset()
        np.testing.assert_array_equal(obs_s, obs_h)          # the same state, rendered twice
        assert shown.hidden_sites == []
        assert {"goal", "leftEndEffector", "rightEndEffector"} <= set(hidden.hidden_sites)
        assert _marker_green(img_s).sum() >= 3                # the orb is visible...
        assert _marker_green(img_h).sum() == 0                # ...and gone
        changed = (img_s != img_h).any(-1)
        assert 0 < changed.sum() < 0.01 * changed.size        # only the markers' pixels changed
        for _ in range(3):                                    # and it stays gone while moving
            step = hidden.step(np.array([0.5, 0.5, 0.0, 0.0]))
            assert _marker_green(step.image).sum() == 0
    finally:
        shown.close()
        hidden.close()


def test_kitchen_hides_its_end_effector_sphere(task_envs):
    env = task_envs("light-switch")
    assert env.hidden_sites == ["end_effector"]
    assert env._env.model.site("end_effector").rgba[3] == 0


# ----------------------------------------------------------------------------- rewards


def _expert_rollout(env, max_steps):
    obs, _, truth = env.reset()
    steps = []
    for _ in range(max_steps):
        action = env.expert_action(obs)
        assert action.shape == (env.act_dim,) and action.dtype == np.float32
        step = env.step(action)
        steps.append(step)
        obs = step.obs
        if sum(s.success for s in steps) >= 10:
            break
    return steps


@pytest.mark.slow
@pytest.mark.parametrize("task", ALL)
def test_sparse_reward_is_one_exactly_in_goal_states(state_envs, task):
    env = state_envs[task]
    steps = _expert_rollout(env, 200)
    first = next((i for i, s in enumerate(steps) if s.success), None)
    assert first is not None, f"the scripted expert did not reach the goal of {task}"
    assert first > 5                                   # not in the goal state from the start
    for s in steps:
        assert s.reward == (1.0 if s.success else 0.0)
        # success is the family's goal test on the privileged object-to-goal distance
        below = s.truth["obj_to_goal"] <= SUCCESS_BELOW[task]
        assert s.success == below, (task, s.truth)
    assert all(s.reward == 0.0 for s in steps[:first])
    assert sum(s.reward for s in steps) >= 10


@pytest.mark.slow
@pytest.mark.parametrize("task", KITCHEN)
def test_kitchen_dense_reward_and_truth_follow_their_definitions(state_envs, task):
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES

    rk = {"microwave": "microwave", "light-switch": "light switch", "top-burner": "top burner"}[task]
    handle = {"microwave": "microhandle_site", "light-switch": "light_site",
              "top-burner": "knob4_site"}[task]
    env = state_envs[task]
    data = env._env.data
    # a known state: right after reset every object sits at the env's initial joint values
    _, _, truth = env.reset()
    init = env._env.u.robot_env.init_qpos[OBS_ELEMENT_INDICES[rk]]
    assert truth["obj_to_goal"] == pytest.approx(float(np.linalg.norm(init - OBS_ELEMENT_GOALS[rk])), abs=1e-3)
    obs, checked = env.reset()[0], 0
    for _ in range(60):
        step = env.step(env.expert_action(obs))
        obs = step.obs
        obj = float(np.linalg.norm(data.qpos[OBS_ELEMENT_INDICES[rk]] - OBS_ELEMENT_GOALS[rk]))
        grip = float(np.linalg.norm(data.site("end_effector").xpos - data.site(handle).xpos))
        assert step.truth["obj_to_goal"] == pytest.approx(obj, abs=1e-9)
        assert step.truth["grip_to_obj"] == pytest.approx(grip, abs=1e-9)
        assert step.dense_reward == pytest.approx(-grip - obj, abs=1e-9)
        checked += 1
    assert checked > 0 and step.success   # the check covered goal states too


@pytest.mark.parametrize("task", METAWORLD)
def test_metaworld_dense_reward_is_the_env_reward_and_truth_its_state(state_envs, task):
    env = state_envs[task]
    u = env._env.u
    obs, _, truth = env.reset()
    rewards = []
    for _ in range(60):
        action = env.expert_action(obs)
        step = env.step(action)
        obs = step.obs
        expected, info = u.evaluate_state(u._last_stable_obs, np.clip(action, -1, 1))
        assert step.dense_reward == pytest.approx(float(expected), rel=1e-6, abs=1e-9)
        assert step.success == bool(info["success"])
        rewards.append(step.dense_reward)
        obj = u._get_pos_objects()
        assert step.truth["grip_to_obj"] == pytest.approx(float(np.linalg.norm(u.tcp_center - obj)))
        if task != "door-open":   # door-open-v3 reports obj_to_target = 0 always: we use |Δx|
            assert step.truth["obj_to_goal"] == pytest.approx(float(info["obj_to_target"]))
        else:
            assert step.truth["obj_to_goal"] == pytest.approx(abs(obj[0] - u._target_pos[0]))
    assert 0 <= min(rewards) and max(rewards) <= 10 and max(rewards) > min(rewards)


@pytest.mark.slow
@pytest.mark.parametrize("task", METAWORLD)
def test_paper_observation_is_the_current_18d_frame_of_metaworlds_39d_vector(task):
    """"Each observation is 18-dimensional": hand xyz, gripper opening, object poses of this step —
    not the previous frame or the goal that Meta-World's 39-d vector adds."""
    from common.envs import observation_dim

    paper = TaskEnv(task, image_size=SIZE, seed=4, render=False)
    full = TaskEnv(task, image_size=SIZE, seed=4, render=False, observation="full")
    try:
        assert observation_dim(task, "paper") == paper.obs_dim == 18 and observation_dim(task) == 18
        assert observation_dim(task, "full") == full.obs_dim == 39
        obs, _, _ = paper.reset()
        obs_full, _, _ = full.reset()
        rng = np.random.default_rng(1)
        for _ in range(5):
            a = rng.uniform(-1, 1, 4)
            obs, obs_full = paper.step(a).obs, full.step(a).obs
        u = paper._env.u
        assert np.allclose(obs, obs_full[:18])
        assert np.allclose(obs[0:3], u.get_endeff_pos(), atol=1e-6)            # the hand, now
        assert np.allclose(obs[4:7], np.asarray(u._get_pos_objects())[:3], atol=1e-6)   # the object, now
        assert np.allclose(obs_full[36:39], u._target_pos, atol=1e-6)          # what paper leaves out: the goal
        assert not np.allclose(obs_full[18:36], obs_full[:18])                  # ... and the previous frame
        # the scripted expert still reads the full state, whatever the policy sees
        assert np.allclose(paper.expert_action(obs), full.expert_action(obs_full), atol=1e-5)
    finally:
        paper.close()
        full.close()
