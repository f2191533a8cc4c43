"""``pbrs-truth``: Φ = λ·p(s) from the privileged truth — hand-computed, in [0, λ], rising along the scripted
expert's successful episodes on every paper task, stored and shaped by the replay and the learner."""

import numpy as np
import pytest

from common.algo.pbrs import OBJECT_WEIGHT, TruthPotential, truth_progress
from common.algo.phi_quality import spearman
from common.config import ConfigError, load_config
from common.cores.learner import LearnerCore
from common.data.replay import ReplayBuffer, Transitions
from tests.test_cores import _chunks

PAPER_TASKS = ["button-press", "door-open", "drawer-open", "window-open", "microwave", "light-switch", "top-burner"]


def test_truth_progress_hand_computed():
    scale = (0.2, 0.4)
    truth = np.array([[0.2, 0.4],      # at reset distances: no progress
                      [0.2, 0.0],      # gripper at the object, object untouched: ¼
                      [0.1, 0.2],      # half way on both: ½
                      [0.0, 0.3],      # object at its goal, gripper away: ¾ + ¼·¼
                      [0.5, 9.0]])     # farther than at reset: clipped to no progress
    p = truth_progress(truth, scale)
    np.testing.assert_allclose(p, [0.0, 0.25, 0.5, 0.75 + 0.25 * 0.25, 0.0])
    assert OBJECT_WEIGHT == 0.75


def test_truth_potential_is_in_zero_lambda_and_refuses_a_bad_scale():
    rng = np.random.default_rng(0)
    phi = TruthPotential(0.9, (0.1, 0.3))(rng.uniform(0, 2, size=(1000, 2)))
    assert phi.dtype == np.float32 and phi.min() >= 0.0 and phi.max() <= 0.9
    assert TruthPotential(0.9, (0.1, 0.3))(np.zeros((1, 2)))[0] == pytest.approx(0.9)   # the goal: Φ = λ
    for bad in [(0.0, 0.1), (0.1, -1.0)]:
        with pytest.raises(ValueError, match="truth scale"):
            TruthPotential(0.9, bad)


@pytest.mark.slow
@pytest.mark.xdist_group("envs")
@pytest.mark.parametrize("task", PAPER_TASKS)
def test_truth_potential_rises_along_the_experts_successful_episodes(task):
    """On every paper task, Φ_truth against time along 6 seeded scripted-expert episodes that reach the goal:
    ρ ≥ 0.9 on average and ≥ 0.85 in each (measured 2026-12-20: means 0.906–0.998, lowest single episode
    0.887 on drawer-open, whose expert pulls the handle away from the gripper as the drawer opens)."""
    from common.envs import TaskEnv, measure_truth_scale

    scale = measure_truth_scale(task, seed=0)
    phi_of = TruthPotential(0.9, scale)
    rhos = []
    with TaskEnv(task, image_size=1, seed=0, render=False) as env:
        for k in range(6):
            obs, _, truth = env.reset(seed=30_000 + k)
            rows, reached = [[truth["obj_to_goal"], truth["grip_to_obj"]]], False
            for _ in range(env.spec.episode_steps):
                step = env.step(env.expert_action(obs))
                obs = step.obs
                rows.append([step.truth["obj_to_goal"], step.truth["grip_to_obj"]])
                if step.success:
                    reached = True
                    break
            assert reached, f"{task}: the expert did not reach the goal from seed {30_000 + k}"
            phi = phi_of(np.asarray(rows))
            assert 0.0 <= phi.min() and phi.max() <= 0.9
            rhos.append(spearman(phi, np.arange(len(phi))))
    assert np.mean(rhos) >= 0.9 and min(rhos) >= 0.85, (task, np.round(rhos, 3))


def _rows(n, truth_start, truth_next, episode_start=True):
    return Transitions(obs=np.zeros((n, 3), np.float32), action=np.zeros((n, 2), np.float32),
                       reward=np.zeros(n, np.float32), next_obs=np.zeros((n, 3), np.float32),
                       terminated=np.zeros(n, bool), truncated=np.zeros(n, bool), episode=np.zeros(n, np.int64),
                       episode_start=np.r_[episode_start, np.zeros(n - 1, bool)],
                       next_image=np.zeros((n, 0, 0, 3), np.uint8),
                       start_images=np.zeros((int(episode_start), 0, 0, 3), np.uint8),
                       next_truth=np.asarray(truth_next, np.float32),
                       start_truth=np.asarray(truth_start, np.float32).reshape(-1, 2))


@pytest.mark.parametrize("disk", [False, True])
def test_replay_shapes_with_the_truth_potential_and_never_relabels(tmp_path, disk):
    phi_of = TruthPotential(0.9, (1.0, 1.0))
    kw = {"folder": tmp_path / "replay", "slack": 8} if disk else {}
    b = ReplayBuffer(16, 3, 2, (0, 0, 3), gamma=0.99, reward_mode="pbrs", **kw)
    b.use_truth_potential(phi_of)
    nxt = [[0.8, 1.0], [0.6, 0.5], [0.6, 0.0]]
    b.add("a", _rows(3, [[1.0, 1.0]], nxt))
    assert b.version == 1
    phi_s, phi_next = b.potentials(np.arange(3))
    expected = phi_of(np.array([[1.0, 1.0], *nxt]))
    np.testing.assert_allclose(phi_s, expected[:3], rtol=1e-6)      # Φ(s): the reset's truth, then each s'
    np.testing.assert_allclose(phi_next, expected[1:], rtol=1e-6)
    batch = b.sample(64)
    shaped = 0.99 * expected[1:] - expected[:3]                    # R' = r + γΦ(s') − Φ(s), r = 0
    assert np.abs(batch.reward[:, None] - shaped[None, :]).min(axis=1).max() < 1e-6
    with pytest.raises(ValueError, match="never relabelled"):
        b.begin_relabel(2, lambda x: np.zeros(len(x), np.float32))
    with pytest.raises(ValueError, match="next_truth"):
        b.add("a", _rows(1, [], [[0.5, 0.5]], episode_start=False)._replace(next_truth=None))
    if disk:                                   # reopened: the same Φ, the truth potential taken back
        b.commit({})
        b.close()
        again = ReplayBuffer(16, 3, 2, (0, 0, 3), gamma=0.99, reward_mode="pbrs", **kw)
        assert again.version == 1 and again.size == 3
        again.use_truth_potential(phi_of)
        np.testing.assert_allclose(again.potentials(np.arange(3))[0], expected[:3], rtol=1e-6)
        again.add("a", _rows(1, [], [[0.0, 0.0]], episode_start=False))
        np.testing.assert_allclose(again.potentials(np.array([3]))[1], [0.9], rtol=1e-6)


def test_a_replay_with_transitions_under_no_potential_refuses_the_truth_potential():
    b = ReplayBuffer(16, 3, 2, (0, 0, 3), gamma=0.99)
    b.add("a", _rows(2, [[1.0, 1.0]], [[0.5, 0.5], [0.4, 0.4]]))
    with pytest.raises(ValueError, match="fixes Φ from the first transition"):
        b.use_truth_potential(TruthPotential(0.9, (1.0, 1.0)))


def test_learner_core_trains_pbrs_truth_on_the_truth_potential(tmp_path):
    cfg = load_config("smoke", overrides=[f"run.runs_dir={tmp_path}", "run.name=truth", "run.method=pbrs-truth",
                                          "potential.truth_scale=[2.0, 2.0]"])
    core = LearnerCore(cfg, "inc")
    assert core.buffer.image_shape == (0, 0, 3) and not core.sync        # no images, no label rounds to wait for
    for chunk in _chunks(cfg, 3):         # the fake actor's truth: (1, 1) at reset, then (0.5, 0.2) every step
        assert core.ingest(chunk) is None
    phi_s, phi_next = core.buffer.potentials(core.buffer.live_slots())
    expected = TruthPotential(0.9, (2.0, 2.0))(np.array([[1.0, 1.0], [0.5, 0.2]]))
    assert phi_s[0] == pytest.approx(expected[0]) and np.allclose(phi_s[1:], expected[1])
    assert np.allclose(phi_next, expected[1])
    core.buffer.sample(8)
    figures = core.shaping_figures()
    assert figures["shaping/phi_mean"] == pytest.approx(expected[1], rel=1e-5)
    assert core.report({}, 0.0)["potential/version"] == 1.0
    no_scale = load_config("smoke", overrides=[f"run.runs_dir={tmp_path}", "run.name=t2", "run.method=pbrs-truth"])
    with pytest.raises(ValueError, match="truth_scale"):
        LearnerCore(no_scale, "inc")


def test_pbrs_truth_needs_a_truth_and_a_valid_scale(tmp_path):
    with pytest.raises(ConfigError, match="needs the env's ground truth"):
        load_config("smoke", overrides=["run.method=pbrs-truth", "env.entry_point=examples.point_reach:PointReachEnv",
                                        "env.goal=Move the ball.", "env.episode_steps=50"])
    with pytest.raises(ConfigError, match="truth_scale must be two distances"):
        load_config("smoke", overrides=["run.method=pbrs-truth", "potential.truth_scale=[0.1]"])


@pytest.mark.slow
@pytest.mark.xdist_group("envs")
def test_measure_truth_scale_is_the_mean_reset_distance():
    from common.envs import TRUTH_SCALE_SEED, TaskEnv, measure_truth_scale

    scale = measure_truth_scale("button-press", seed=3, resets=2)
    with TaskEnv("button-press", image_size=1, seed=3, render=False) as env:
        rows = [list(env.reset(seed=TRUTH_SCALE_SEED + 3 + k)[2].values()) for k in range(2)]
    np.testing.assert_allclose(scale, np.mean(rows, axis=0), rtol=1e-9)
    assert all(v > 0 for v in scale)
