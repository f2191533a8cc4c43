"""common.labeling.oracle: the paper's ground-truth preference rule and the noisy oracle built on it."""

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from common.labeling.oracle import NO_PREFERENCE, Oracle, OracleNoise, SameState, preference, same_state

pytestmark = pytest.mark.xdist_group("envs")     # expert_truths steps the envs that conftest.py task_envs shares


def T(obj, grip):
    return {"obj_to_goal": obj, "grip_to_obj": grip}


# ----------------------------------------------------------------------------- the rule by hand


def test_object_progress_decides_first():
    # the object moved: the image whose object is closer to its goal wins, whatever the gripper
    assert preference(T(0.10, 0.50), T(0.20, 0.01)) == 0
    assert preference(T(0.30, 0.00), T(0.05, 0.90)) == 1


def test_gripper_decides_when_the_object_has_not_moved():
    assert preference(T(0.40, 0.05), T(0.40, 0.20)) == 0
    assert preference(T(0.40, 0.30), T(0.40, 0.10)) == 1
    # "the same state" is |Δ obj_to_goal| <= tol: 0.0005 apart is the same state...
    assert preference(T(0.4000, 0.30), T(0.4005, 0.10)) == 1
    # ...exactly tol apart too (binary-exact numbers), just beyond is not
    assert preference(T(0.5, 0.90), T(0.75, 0.10), same_state_tol=0.25) == 1
    assert preference(T(0.5, 0.90), T(0.7501, 0.10), same_state_tol=0.25) == 0


def test_ties_are_no_preference():
    assert preference(T(0.4, 0.1), T(0.4, 0.1)) == NO_PREFERENCE == -1
    assert preference(T(0.4, 0.1), T(0.4003, 0.1007)) == NO_PREFERENCE
    # a larger tolerance swallows bigger differences
    assert preference(T(0.40, 0.10), T(0.42, 0.13), same_state_tol=0.05) == NO_PREFERENCE
    assert preference(T(0.40, 0.10), T(0.42, 0.13), same_state_tol=0.0) == 0


def test_the_gripper_can_have_a_tolerance_of_its_own():
    """(object, gripper) tolerances: the object's state within 1 mm is the same, the gripper's within 2 cm."""
    tol = (0.001, 0.02)
    assert preference(T(0.400, 0.10), T(0.4005, 0.115), same_state_tol=tol) == NO_PREFERENCE   # 1.5 cm: same
    assert preference(T(0.400, 0.10), T(0.4005, 0.125), same_state_tol=tol) == 0               # 2.5 cm decides
    assert preference(T(0.400, 0.10), T(0.4015, 0.115), same_state_tol=tol) == 0   # 1.5 mm: the object decides
    assert preference(T(0.400, 0.10), T(0.4015, 0.115), same_state_tol=0.02) == NO_PREFERENCE   # one 2 cm for both
    assert same_state(0.003) == SameState(obj=0.003, grip=0.003)
    for bad in (-1.0, (0.001,), (0.001, -0.02), (0.001, math.nan), (0.001, 0.02, 0.1), True, "0.01"):
        with pytest.raises(ValueError, match="same_state_tol"):
            same_state(bad)


def test_the_config_gives_every_reader_both_tolerances():
    from common.config import load_config
    from common.labeling import make_backend

    assert load_config("smoke").labeler.same_state == (0.001, 0.001)       # grip_tol unset: same_state_tol
    cfg = load_config("smoke", overrides=["labeler.grip_tol=0.02"])
    assert cfg.labeler.same_state == (0.001, 0.02)
    assert make_backend(cfg.labeler).oracle.same_state_tol == SameState(0.001, 0.02)


def test_the_rule_is_antisymmetric():
    rng = np.random.default_rng(0)
    for _ in range(500):
        a = T(*rng.choice([0.1, 0.1005, 0.2, 0.3], 2))
        b = T(*rng.choice([0.1, 0.1005, 0.2, 0.3], 2))
        y, y_swapped = preference(a, b), preference(b, a)
        assert (y, y_swapped) in {(0, 1), (1, 0), (-1, -1)}


@pytest.mark.parametrize("bad, fragment", [
    ({"grip_to_obj": 0.1}, "obj_to_goal"),
    ({"obj_to_goal": 0.1}, "grip_to_obj"),
    (T(float("nan"), 0.1), "finite"),
    (T(0.1, float("inf")), "finite"),
    (T("near", 0.1), "number"),
    (T(None, 0.1), "number"),
    (T(True, 0.1), "finite number"),
    ([0.1, 0.2], "mapping"),
])
def test_malformed_truth_is_rejected(bad, fragment):
    with pytest.raises(ValueError, match=fragment):
        preference(bad, T(0.1, 0.1))
    with pytest.raises(ValueError, match=fragment):
        preference(T(0.1, 0.1), bad)
    oracle = Oracle(OracleNoise(no_preference_rate=1.0), seed=0)   # rejected even if not needed
    with pytest.raises(ValueError, match=fragment):
        oracle.label(bad, T(0.1, 0.1))
    with pytest.raises(ValueError, match=f"pair 1: .*{fragment}"):
        oracle.label_batch([(T(0.1, 0.2), T(0.3, 0.4)), (T(0.1, 0.1), bad)])


def test_numpy_numbers_are_accepted():
    assert preference({"obj_to_goal": np.float32(0.1), "grip_to_obj": np.float64(0.2)},
                      {"obj_to_goal": 1, "grip_to_obj": 0}) == 0


@pytest.mark.parametrize("kwargs, field", [
    ({"accuracy": 1.5}, "accuracy"),
    ({"accuracy": -0.1}, "accuracy"),
    ({"accuracy": float("nan")}, "accuracy"),
    ({"order_bias": 2.0}, "order_bias"),
    ({"no_preference_rate": -0.5}, "no_preference_rate"),
    ({"order_bias": "0.5"}, "order_bias"),
    ({"order_bias": 0.7, "no_preference_rate": 0.4}, "order_bias \\+ OracleNoise.no_preference_rate"),
])
def test_noise_settings_are_validated(kwargs, field):
    with pytest.raises(ValueError, match=field):
        OracleNoise(**kwargs)


def test_oracle_settings_are_validated():
    with pytest.raises(ValueError, match="OracleNoise"):
        Oracle({"accuracy": 1.0}, seed=0)
    with pytest.raises(ValueError, match="same_state_tol"):
        Oracle(OracleNoise(), seed=0, same_state_tol=-1.0)
    with pytest.raises(ValueError, match="pair 0"):
        Oracle(OracleNoise(), seed=0).label_batch([T(0.1, 0.1)])
    OracleNoise(order_bias=0.8, no_preference_rate=0.2)   # summing to exactly 1 is allowed


# ----------------------------------------------------------------------------- noise statistics
#
# Each rate below is a binomial proportion over n independent labels; its standard deviation
# is sqrt(p (1 - p) / n). A tolerance of 5 standard deviations fails a correct oracle with
# probability ~6e-7 per check (and the seed is fixed, so the result is reproducible); an oracle
# that got the rate wrong by a few percentage points fails every time.

N = 20_000


def _tolerance(p, n=N):
    return 5 * math.sqrt(p * (1 - p) / n)


def _definite_pairs(n, seed=0):
    """Pairs whose ground-truth label is 0 or 1 (the object moved), both labels equally often."""
    rng = np.random.default_rng(seed)
    objs = rng.uniform(0.0, 1.0, size=(n, 2))
    objs[:, 1] = np.where(np.abs(objs[:, 1] - objs[:, 0]) < 0.01, objs[:, 0] + 0.5, objs[:, 1])
    pairs = [(T(a, 0.1), T(b, 0.1)) for a, b in objs]
    truth = np.array([preference(*p) for p in pairs])
    assert set(truth) == {0, 1}
    return pairs, truth


def test_accuracy_1_is_the_rule():
    pairs, truth = _definite_pairs(2000)
    ties = [(T(0.2, 0.2), T(0.2, 0.2))] * 50
    labels = Oracle(OracleNoise(), seed=3).label_batch(pairs + ties)
    assert labels == list(truth) + [NO_PREFERENCE] * 50


def test_accuracy_0_7_flips_about_30_percent_of_the_labels():
    pairs, truth = _definite_pairs(N)
    labels = np.array(Oracle(OracleNoise(accuracy=0.7), seed=1).label_batch(pairs))
    assert set(labels) <= {0, 1}                       # a flip never invents "no preference"
    flipped = labels != truth
    assert abs(flipped.mean() - 0.3) <= _tolerance(0.3)   # 5σ = 0.016
    # flips go both ways, at the same rate (each truth class has ~N/2 labels)
    for y in (0, 1):
        rate = flipped[truth == y].mean()
        assert abs(rate - 0.3) <= _tolerance(0.3, int((truth == y).sum()))


def test_accuracy_0_flips_every_label_but_keeps_ties():
    pairs, truth = _definite_pairs(500)
    oracle = Oracle(OracleNoise(accuracy=0.0), seed=2)
    assert oracle.label_batch(pairs) == list(1 - truth)
    assert oracle.label(T(0.3, 0.3), T(0.3, 0.3)) == NO_PREFERENCE


def test_order_bias_answers_second_image_regardless():
    # the ground truth always prefers image 1 here, so every 1 is the bias
    pairs = [(T(0.1, 0.1), T(0.9, 0.1))] * N
    labels = np.array(Oracle(OracleNoise(order_bias=0.8), seed=4).label_batch(pairs))
    assert set(labels) == {0, 1}
    assert abs((labels == 1).mean() - 0.8) <= _tolerance(0.8)   # 5σ = 0.014


def test_no_preference_rate_answers_minus_one_regardless():
    pairs, _ = _definite_pairs(N)
    labels = np.array(Oracle(OracleNoise(no_preference_rate=0.15), seed=5).label_batch(pairs))
    assert abs((labels == NO_PREFERENCE).mean() - 0.15) <= _tolerance(0.15)   # 5σ = 0.013


def test_all_noise_sources_combine_in_the_documented_order():
    # truth = 0 for every pair. no-pref r, then bias b, then flips with 1 - a:
    #   P(-1) = r, P(1) = b + (1 - r - b)(1 - a), P(0) = (1 - r - b) a
    r, b, a = 0.1, 0.3, 0.8
    expected = {-1: r, 1: b + (1 - r - b) * (1 - a), 0: (1 - r - b) * a}   # 0.1, 0.42, 0.48
    pairs = [(T(0.1, 0.1), T(0.9, 0.1))] * N
    labels = np.array(Oracle(OracleNoise(accuracy=a, order_bias=b, no_preference_rate=r),
                             seed=6).label_batch(pairs))
    for y, p in expected.items():
        assert abs((labels == y).mean() - p) <= _tolerance(p), y


def test_labels_are_reproducible_and_seeded():
    pairs, _ = _definite_pairs(300)
    noise = OracleNoise(accuracy=0.6, order_bias=0.2, no_preference_rate=0.1)
    first = Oracle(noise, seed=11).label_batch(pairs)
    assert Oracle(noise, seed=11).label_batch(pairs) == first
    one_by_one = Oracle(noise, seed=11)
    assert [one_by_one.label(*p) for p in pairs] == first      # batch == sequential calls
    assert Oracle(noise, seed=12).label_batch(pairs) != first


# ----------------------------------------------------------------------------- expert trajectories


@pytest.fixture(scope="module")
def expert_truths(task_envs):
    """Privileged truth of every frame of scripted-expert rollouts, from reset to the first goal
    state (as the paper's label-accuracy study: expert runs during which the goal is reached).
    Meta-World: metaworld.policies, two episodes; Kitchen: the scripted controller, one."""
    from common.envs import TASKS

    out = {}
    for task, spec in TASKS.items():
        env = task_envs(task)          # shared with tests/test_envs.py (same worker: xdist group "envs")
        episodes = []
        for _ in range(2 if spec.family == "metaworld" else 1):
            obs, _, truth = env.reset()
            truths = [truth]
            for _ in range(200):
                step = env.step(env.expert_action(obs))
                obs = step.obs
                truths.append(step.truth)
                if step.success:
                    break
            assert step.success, f"the scripted expert did not reach the goal of {task}"
            episodes.append(truths)
        out[task] = episodes
    return out


@pytest.mark.slow
def test_oracle_with_accuracy_1_agrees_with_the_rule_on_expert_pairs(expert_truths):
    frames = [t for episode in expert_truths["button-press"] for t in episode]
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(frames), size=(3000, 2))
    pairs = [(frames[i], frames[j]) for i, j in idx]
    labels = Oracle(OracleNoise(accuracy=1.0), seed=0).label_batch(pairs)
    assert labels == [preference(a, b) for a, b in pairs]
    assert {0, 1, NO_PREFERENCE} <= set(labels)        # the sample exercises every branch


def _later_frame_agreement(episodes):
    """Over pairs (i < j) of one episode: the fraction labelled 1 (the later frame, shown as
    image 2, is better), among the pairs whose object progress differs, and among all pairs
    the rule decides (including those the gripper distance decides)."""
    object_pairs = object_agree = decided = decided_agree = 0
    for truths in episodes:
        for i in range(len(truths)):
            for j in range(i + 1, len(truths)):
                y = preference(truths[i], truths[j])
                if y == NO_PREFERENCE:
                    continue
                decided += 1
                decided_agree += y == 1
                if abs(truths[i]["obj_to_goal"] - truths[j]["obj_to_goal"]) > 1e-3:
                    object_pairs += 1
                    object_agree += y == 1
    return object_agree / object_pairs, decided_agree / decided, object_pairs


@pytest.mark.slow
@pytest.mark.parametrize("task", ["button-press", "window-open", "drawer-open", "door-open",
                                  "microwave", "light-switch", "top-burner"])
def test_oracle_prefers_the_later_expert_frame(expert_truths, task):
    object_agreement, decided_agreement, object_pairs = _later_frame_agreement(expert_truths[task])
    assert object_pairs >= 100
    # The object's progress along an expert run is (almost) monotone: >= 95 % of the pairs whose
    # object state differs are labelled "the later frame is better".
    assert object_agreement >= 0.95, (task, object_agreement)
    # Counting the pairs the gripper decides too, the scripted approach paths are not monotone
    # in gripper distance (Meta-World's policies first line up, then move in), so less is asked.
    assert decided_agreement >= 0.8, (task, decided_agreement)


# ----------------------------------------------------------------------------- Fetch (Gymnasium-Robotics)


def _fetch_scripted_truths(task, episodes=10, render=False):
    """The truth of every frame of ``episodes`` seeded runs of the Fetch scripted controller
    (common.envs.experts.FetchExpert), each to its first goal state or the 50-step end; how many reached it."""
    from common.envs import TaskEnv

    out, reached = [], 0
    with TaskEnv(task, image_size=16, seed=0, render=render, goal="(oracle test)") as env:
        for ep in range(episodes):
            obs, _, truth = env.reset(seed=ep)
            truths = [truth]
            for _ in range(env.spec.episode_steps):
                step = env.step(env.expert_action(obs))
                obs = step.obs
                truths.append(step.truth)
                if step.success:
                    reached += 1
                    break
            out.append(truths)
    return out, reached


@pytest.mark.slow
@pytest.mark.xdist_group("envs")
@pytest.mark.parametrize("task", ["fetch-reach-v4", "fetch-push-v4", "fetch-pick-and-place-v4"])
def test_oracle_prefers_the_later_scripted_frame_on_fetch(task):
    """The oracle's rule on Fetch (||achieved − desired goal||, then the gripper to the object) prefers
    the later frame of a scripted run (common.envs.experts.FetchExpert, 10 seeded episodes to the goal) in
    >= 90 % of the decided pairs — measured 1.00 (Reach), 0.92 (Push: its controller first rises off
    the table, moving away from the block for a couple of frames), 1.00 (PickAndPlace) — and in >= 95 %
    of the pairs the block's progress decides (1.00 on all three)."""
    decided_floor = 0.9
    episodes, reached = _fetch_scripted_truths(task)
    assert reached >= 8, f"the scripted controller reached the goal of {task} in {reached} of 10 episodes"
    object_agreement, decided_agreement, object_pairs = _later_frame_agreement(episodes)
    assert object_pairs >= 50 and object_agreement >= 0.95, (task, object_agreement, object_pairs)
    assert decided_agreement >= decided_floor, (task, decided_agreement)
