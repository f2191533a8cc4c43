"""Φ quality, live (common/algo/phi_quality.py): Spearman's ρ between r_ψ and progress along a held-out
expert trajectory, and the held-out preference accuracy — by hand, then on a TrainerCore trained on
real button-press renders with oracle labels of accuracy a = 1 and a = 0.5, without Zenoh."""

import tempfile

import numpy as np
import pytest
import torch

from common.algo.phi_quality import (
    ACCURACY,
    MAX_IMAGES,
    SPEARMAN,
    SPEARMAN_APPROACH,
    SPEARMAN_OBJECT,
    DemoPool,
    PhiQuality,
    average_ranks,
    heldout_accuracy,
    preference_scores,
    spearman,
    truth_pairs,
    truth_wins,
)
from common.algo.preference import build_preference_model
from common.config import load_config
from common.cores.actor import ChunkWriter
from common.cores.potential import TrainerCore
from common.envs.experts import NoExpert
from common.labeling.oracle import NO_PREFERENCE, Oracle, OracleNoise, preference, truth_mapping
from common.protocol.messages import Credit, LabelReply, TransitionChunk, decode


# ----------------------------------------------------------------------------- Spearman by hand
def test_spearman_of_monotone_and_reversed_values():
    t = np.arange(10)
    assert spearman(np.exp(t), t) == pytest.approx(1.0)          # any increasing function: ρ = 1
    assert spearman(-t ** 3, t) == pytest.approx(-1.0)           # any decreasing one: ρ = −1
    # one swap of neighbours in 5: ρ = 1 − 6·Σd² / (n(n²−1)) = 1 − 6·2/120 = 0.9
    assert spearman([1, 2, 4, 3, 5], [1, 2, 3, 4, 5]) == pytest.approx(0.9)
    assert np.isnan(spearman(np.ones(5), t[:5]))                 # a constant r_ψ has no ranks: undefined
    with pytest.raises(ValueError, match="against"):
        spearman([1, 2], [1, 2, 3])


@pytest.mark.slow
def test_ties_get_average_ranks_as_scipy():
    assert average_ranks([10, 20, 20, 30]).tolist() == [1.0, 2.5, 2.5, 4.0]
    assert average_ranks([3, 3, 3]).tolist() == [2.0, 2.0, 2.0]
    # ties on both sides, by hand: x ranks (1.5, 1.5, 3, 4), y ranks (1, 2.5, 2.5, 4) → ρ = 4.5 / √(4.5·4.5) ...
    x, y = [1, 1, 2, 3], [1, 2, 2, 3]
    rx, ry = np.array([1.5, 1.5, 3, 4]) - 2.5, np.array([1, 2.5, 2.5, 4]) - 2.5
    assert spearman(x, y) == pytest.approx((rx * ry).sum() / np.sqrt((rx ** 2).sum() * (ry ** 2).sum()))
    try:
        import scipy.stats as scipy_stats  # here, not at collection: every test worker would pay for it
    except ImportError:                          # the hand-computed cases above still ran
        scipy_stats = None
    if scipy_stats is not None:
        rng = np.random.default_rng(0)
        for _ in range(50):
            a, b = rng.integers(0, 5, 30), rng.integers(0, 5, 30)     # many ties
            assert average_ranks(a) == pytest.approx(scipy_stats.rankdata(a))
            assert spearman(a, b) == pytest.approx(scipy_stats.spearmanr(a, b).statistic, abs=1e-12)


# ----------------------------------------------------------------------------- held-out accuracy by hand
def _truths(obj, grip):
    return [{"obj_to_goal": float(o), "grip_to_obj": float(g)} for o, g in zip(obj, grip)]


def test_the_ceiling_is_the_rules_own_progress_rho():
    # the rule improves at every step: its ranking is the step order, the ceiling 1
    steady = _truths([0.5, 0.5, 0.5, 0.3, 0.1], [0.3, 0.2, 0.1, 0.1, 0.1])
    np.testing.assert_array_equal(truth_wins(steady), [-4, -2, 0, 2, 4])
    assert PhiQuality(np.zeros((5, 8, 8, 3), np.uint8), range(5), steady).ceiling == pytest.approx(1.0)
    # the expert backs off from the handle to push (grip 0.1 → 0.2 at step 2, object unmoved), then pushes:
    # step 2 is worse than step 1 under the rule, so the rule's own ρ against the step index is below 1
    backoff = _truths([0.5, 0.5, 0.5, 0.3, 0.1], [0.3, 0.1, 0.2, 0.2, 0.2])
    wins = truth_wins(backoff)
    np.testing.assert_array_equal(wins, [-4, 0, -2, 2, 4])       # by hand: 1 beats 0 and 2; 2 beats 0 only
    assert PhiQuality(np.zeros((5, 8, 8, 3), np.uint8), range(5), backoff).ceiling == pytest.approx(0.9)
    # pairs of one state (within the tolerance) are neither a win nor a loss
    np.testing.assert_array_equal(truth_wins(_truths([0.2, 0.2], [0.1, 0.1])), [0, 0])


def test_phi_quality_splits_rho_where_the_object_starts_to_move():
    # approach: the gripper nears the handle (object still); then the object moves to its goal
    truths = _truths([0.5, 0.5, 0.5, 0.5, 0.4, 0.3, 0.2, 0.1], [0.4, 0.3, 0.2, 0.1, 0.1, 0.1, 0.1, 0.1])
    q = PhiQuality(np.zeros((8, 8, 8, 3), np.uint8), range(8), truths)
    np.testing.assert_array_equal(q.moved, [False] * 4 + [True] * 4)
    # an r_ψ that learned "the gripper where the handle was": right on the approach, backwards after
    scores = np.array([1, 2, 3, 4, 3.5, 3, 2.5, 2], float)
    m = q.metrics(scores)
    assert m[SPEARMAN_APPROACH] == pytest.approx(1.0) and m[SPEARMAN_OBJECT] == pytest.approx(-1.0)
    assert -1 < m["potential/progress_spearman"] < 1
    # a trajectory whose object never moves has no object phase to score
    still = PhiQuality(np.zeros((4, 8, 8, 3), np.uint8), range(4), _truths([0.5] * 4, [0.4, 0.3, 0.2, 0.1]))
    m = still.metrics(np.arange(4.0))
    assert m[SPEARMAN_APPROACH] == pytest.approx(1.0) and np.isnan(m[SPEARMAN_OBJECT])


def test_heldout_accuracy_of_hand_made_models():
    # 5 images: the gripper approaches (steps 0-2, object unmoved), then the object moves to the goal
    truths = _truths([0.5, 0.5, 0.5, 0.3, 0.1], [0.3, 0.2, 0.1, 0.1, 0.1])
    truths.append(dict(truths[4]))                       # a 6th image in the same state as the 5th
    images = np.arange(6, dtype=np.uint8).reshape(6, 1, 1, 1).repeat(3, -1)   # pixel value = index
    q = PhiQuality(images, np.arange(6), truths)
    # every pair but (4, 5) has a truth (later is better); (4, 5) is NO_PREFERENCE and left out
    assert len(q.y) == 6 * 5 // 2 - 1 and (q.y == 1).all()
    assert not ((q.i == 4) & (q.j == 5)).any()

    def index(imgs):                                     # a "model" whose r_ψ is the image's index
        return imgs[:, 0, 0, 0].astype(float)

    assert q.score(index)[ACCURACY] == 1.0 and q.score(index)[SPEARMAN] == pytest.approx(1.0)
    assert q.score(lambda imgs: -index(imgs))[ACCURACY] == 0.0
    assert q.score(lambda imgs: np.zeros(len(imgs)))[ACCURACY] == 0.5     # all ties: chance, not 0
    # a model that ranks image 0 above everything: wrong on exactly the 5 pairs (0, j)
    top0 = q.score(lambda imgs: np.where(index(imgs) == 0, 99.0, index(imgs)))
    assert top0[ACCURACY] == pytest.approx(1 - 5 / 14)
    # direct: pairs (0,1) y=0 and (1,2) y=1; scores prefer 1 over 0 (wrong) and 2 over 1 (right)
    assert heldout_accuracy([0.0, 1.0, 2.0], np.array([0, 1]), np.array([1, 2]), np.array([0, 1])) == 0.5
    assert np.isnan(heldout_accuracy([1.0], np.zeros(0, int), np.zeros(0, int), np.zeros(0, int)))


def test_truth_pairs_follow_the_oracle_rule_and_the_cap():
    rng = np.random.default_rng(1)
    truths = _truths(rng.choice([0.1, 0.2], 40), rng.uniform(0, 1, 40))
    truths[7] = dict(truths[3])                            # one pair in the same state: no truth
    i, j, y = truth_pairs(truths, max_pairs=10_000)
    assert (i < j).all() and len(i) == 40 * 39 // 2 - 1
    for a, b, label in zip(i, j, y):
        assert label == preference(truths[a], truths[b]) != NO_PREFERENCE
    ci, cj, cy = truth_pairs(truths, max_pairs=500, seed=3)
    assert len(cy) == 500 and len(set(zip(ci.tolist(), cj.tolist()))) == 500      # distinct pairs, capped
    assert (truth_pairs(truths, max_pairs=500, seed=3)[0] == ci).all()              # seeded: the same pairs


def test_preference_scores_are_the_models_output_in_eval_mode():
    torch.manual_seed(0)
    net = build_preference_model(48, [5, 3, 3, 3], [4, 4, 4, 4], [3, 2, 2, 2])
    images = np.random.default_rng(0).integers(0, 256, (7, 48, 48, 3), dtype=np.uint8)
    net.train()
    scores = preference_scores(net, images, batch=3)         # in batches of 3: 3 + 3 + 1
    assert net.training                                      # its mode is given back
    with torch.no_grad():
        direct = net.eval()(torch.from_numpy(images)).double().numpy()
    assert scores == pytest.approx(direct, abs=1e-6)


# ----------------------------------------------------------------------------- on real renders, no Zenoh
SEEDS = range(8)


def _cfg(runs_dir, seed=0, *overrides):
    return load_config("smoke", overrides=[f"run.runs_dir={runs_dir}", "run.name=core", f"run.seed={seed}", *overrides])


def _rollout_chunks(cfg, n_expert=3, n_random=1, steps=80):
    """Button-press episodes as an actor sends them (a real ChunkWriter): ``n_expert`` scripted-expert
    episodes (they reach the goal at about step 57 and stay there) and ``n_random`` of uniform random
    actions, rendered at the run's image size from the actors' seed 0, never the held-out one."""
    from common.envs import TaskEnv

    sent: list[bytes] = []
    w = ChunkWriter("core", "actor-0", "inc", cfg.actors.chunk_steps, 10 ** 6, 1e9, send=sent.append)
    rng = np.random.default_rng(0)
    with TaskEnv("button-press", image_size=cfg.env.image_size, seed=0) as env:
        for episode in range(n_expert + n_random):
            obs, image, truth = env.reset()
            w.reset(image, truth)
            for t in range(steps):
                a = env.expert_action(obs) if episode < n_expert else rng.uniform(-1, 1, 4).astype(np.float32)
                step = env.step(a)
                step.truncated = t == steps - 1                 # a short episode
                if w.add(obs, a, step) or step.truncated:
                    w.flush(0)
                obs = step.obs
    return [decode(p, TransitionChunk) for p in sent]


@pytest.fixture(scope="module")
def renders():
    with tempfile.TemporaryDirectory() as d:
        cfg = _cfg(d)
        yield _rollout_chunks(cfg), PhiQuality.from_config(cfg)


def _smoke_run(chunks, quality, accuracy, seed, runs_dir):
    """A smoke-sized run of the trainer core: every label round of the smoke profile (b_n = 400, 700, …
    < 2000: 6 rounds of M = 10 pairs, 𝒩_r = 10 updates each) with oracle labels of accuracy a. The
    untrained r_ψ's ρ, then each version's ρ and held-out accuracy, from ``quality``."""
    torch.manual_seed(seed)                                        # r_ψ's initial weights
    core = TrainerCore(_cfg(runs_dir, seed), "test", phi_quality=quality)
    for c in chunks:
        assert core.ingest(c) is None
    untrained = quality.score(core.model)[SPEARMAN]
    oracle = Oracle(OracleNoise(accuracy=accuracy), seed=seed)
    history = []
    while True:
        core.on_credit(Credit(acked={}, env_steps=core.round_at(), updates=0))
        if not core.due():
            break
        request = core.make_request()
        labels = oracle.label_batch([(truth_mapping(a), truth_mapping(b))
                                     for a, b in zip(request.truth0, request.truth1)])
        core.complete_round(request, LabelReply(request_id=request.request_id, labels=labels, backend="oracle"))
        history.append((core.quality[SPEARMAN], core.quality[ACCURACY]))
        assert SPEARMAN not in core.report() and core.quality["potential/heldout_score_s"] < 1.0   # once per version
    return untrained, history


def test_a_demo_pair_share_of_each_rounds_pairs_has_both_frames_from_the_demo_pool(tmp_path):
    """potential.demo_pair_share (ours): a pair is replaced whole with that probability — both frames demo
    frames, each with its own truth — and labels/demo_pairs counts them; the other pairs keep 𝓘's frames."""
    core = TrainerCore(_cfg(tmp_path, 0, "potential.demo_share=0", "potential.demo_pair_share=0.5",
                            "potential.queries_per_round=400"), "test")
    size = core.cfg.env.image_size
    core.reservoir.offer(np.zeros((50, size, size, 3), np.uint8), np.full((50, 2), 0.5, np.float32))
    core.demos = _demo_pool(20, size)
    r = core.make_request()
    demo0, demo1 = r.images0[:, 0, 0, 0] >= 100, r.images1[:, 0, 0, 0] >= 100
    np.testing.assert_array_equal(demo0, demo1)                       # whole pairs, never one frame of one
    np.testing.assert_array_equal(r.truth0[demo0, 0], r.images0[demo0, 0, 0, 0].astype(np.float32) - 95)
    np.testing.assert_array_equal(r.truth1[demo1, 0], r.images1[demo1, 0, 0, 0].astype(np.float32) - 95)
    assert (r.truth0[~demo0] == 0.5).all() and (r.truth1[~demo1] == 0.5).all()
    n = len(demo0)
    assert abs(demo0.mean() - 0.5) <= 4 * np.sqrt(0.25 / n)
    report = core.report()
    assert report["labels/demo_pairs"] == demo0.sum() == core.demo_pairs_asked
    assert report["labels/demo_frames"] == 0                           # no frame drawn one by one


def test_a_demo_pair_window_draws_both_frames_of_a_pair_close_together_in_one_episode(tmp_path):
    """potential.demo_pair_window W (ours): a whole demo pair's second frame is 1 to W steps from its first in
    the same episode — never the same frame, never across episodes — and every step within W occurs."""
    core = TrainerCore(_cfg(tmp_path, 0, "potential.demo_episodes=1", "potential.demo_share=0",
                            "potential.demo_pair_share=1", "potential.demo_pair_window=3",
                            "potential.queries_per_round=1000"), "test")      # the pool is set below
    size = core.cfg.env.image_size
    core.reservoir.offer(np.zeros((50, size, size, 3), np.uint8), np.full((50, 2), 0.5, np.float32))
    pool = _demo_pool(40, size)
    pool.episode_of = np.repeat(np.arange(4), 10)                     # 4 episodes of 10 frames
    core.demos = pool
    r = core.make_request()
    k0, k1 = r.images0[:, 0, 0, 0].astype(int) - 100, r.images1[:, 0, 0, 0].astype(int) - 100
    assert len(k0) == 1000 and (k0 >= 0).all() and (k1 >= 0).all()   # every pair from the pool
    assert (pool.episode_of[k0] == pool.episode_of[k1]).all()
    gap = k1 - k0
    assert set(np.unique(gap)) == {-3, -2, -1, 1, 2, 3}
    assert ((k0 % 10 == 0) & (gap < 0)).sum() == 0 and ((k0 % 10 == 9) & (gap > 0)).sum() == 0   # the ends
    far = TrainerCore(_cfg(tmp_path / "far", 0, "potential.demo_share=0", "potential.demo_pair_share=1",
                           "potential.queries_per_round=1000"), "test")
    far.reservoir.offer(np.zeros((50, size, size, 3), np.uint8), np.full((50, 2), 0.5, np.float32))
    far.demos = pool
    r = far.make_request()
    assert (np.abs(r.images1[:, 0, 0, 0].astype(int) - r.images0[:, 0, 0, 0].astype(int)) > 3).mean() > 0.5   # W 0: uniform


@pytest.mark.system      # renders real rollouts (the fast suite keeps the unit tests above)
def test_the_heldout_trajectory_is_a_successful_expert_rollout(renders):
    _, q = renders
    traj = q.trajectory
    assert traj.reached_goal and 40 < traj.length < 120               # button-press: ~57 steps
    assert len(q.images) <= MAX_IMAGES and q.images.shape[1:] == (48, 48, 3)
    assert q.steps[0] == 0 and q.steps[-1] == traj.length and (np.diff(q.steps) > 0).all()
    assert 100 < len(q.y) <= 500                                       # labelled pairs, capped


@pytest.mark.system      # 16 smoke-sized trainings on real renders: the whole suite, not the inner loop
def test_progress_spearman_rises_with_a_perfect_oracle_and_not_with_coin_flips(renders, tmp_path):
    chunks, q = renders
    perfect = [_smoke_run(chunks, q, 1.0, s, tmp_path / f"a1-{s}") for s in SEEDS]
    coin = [_smoke_run(chunks, q, 0.5, s, tmp_path / f"a05-{s}") for s in SEEDS]
    assert all(len(h) == 6 for _, h in perfect + coin)               # the smoke profile's 6 rounds
    rho1 = np.array([h[-1][0] for _, h in perfect])
    acc1 = np.array([h[-1][1] for _, h in perfect])
    rho05 = np.array([h[-1][0] for _, h in coin])
    acc05 = np.array([h[-1][1] for _, h in coin])
    print("ρ a=1:", rho1.round(2), "acc", acc1.round(2), "| ρ a=0.5:", rho05.round(2), "acc", acc05.round(2))
    # a = 1: every seed's r_ψ ranks the held-out trajectory by progress, however it started
    assert (rho1 > 0.5).all() and (acc1 > 0.75).all()
    assert rho1.mean() > np.mean([u for u, _ in perfect]) + 0.3           # it rose: training did it
    # a = 0.5: the labels are coin flips and carry nothing, so the direction r_ψ takes along the
    # trajectory is random and sign-symmetric — but one run's ρ is NOT near 0: any r_ψ, even untrained,
    # is a smooth function of the image, and the expert's images change smoothly, so a single run's ρ
    # spreads over about ±0.8 (when this test was written: ρ −0.79 … 0.77, sd ≈ 0.55 over these 8 seeds;
    # the untrained r_ψ's ρ ranges as widely). The mean over 8 seeds then has sd ≈ 0.55/√8 ≈ 0.2:
    # |mean| < 0.35 is about 1.8 sd, while labels that leaked the truth would put it near the a = 1
    # mean (≈ 0.9). The accuracy likewise around ½ (per seed sd ≈ 0.19, of the mean ≈ 0.07: 0.15 ≈ 2 sd).
    assert abs(rho05.mean()) < 0.35 and abs(acc05.mean() - 0.5) < 0.15
    assert rho1.mean() - rho05.mean() > 0.5


def test_core_reports_only_defined_values_and_nothing_without_a_trajectory(tmp_path):
    plain = TrainerCore(_cfg(tmp_path / "plain"), "test")
    assert plain.score_quality() == {} and SPEARMAN not in plain.report()
    # identical held-out images: r_ψ is constant on them, so ρ is undefined (left out, not NaN) and
    # every pair is a tie (accuracy ½)
    truths = _truths([0.5, 0.4, 0.3], [0.1, 0.1, 0.1])
    core = TrainerCore(_cfg(tmp_path / "flat"), "test",
                       phi_quality=PhiQuality(np.zeros((3, 48, 48, 3), np.uint8), [0, 1, 2], truths))
    core.quality[SPEARMAN] = 0.9                                   # a previous version's value
    values = core.score_quality()
    assert SPEARMAN not in values and SPEARMAN not in core.quality and SPEARMAN not in core.report()
    assert values[ACCURACY] == core.quality[ACCURACY] == 0.5 and ACCURACY not in core.report()


class _Brightness(torch.nn.Module):
    """A hand-made r_ψ: the mean pixel value (sign ±1)."""

    def __init__(self, sign: float):
        super().__init__()
        self.sign = sign

    def forward(self, images):
        return self.sign * images.float().mean(dim=(1, 2, 3))


def test_new_pairs_accuracy_is_r_psi_on_the_rounds_labels_before_training_on_them(tmp_path):
    from common.cores.potential import NEW_PAIRS
    from common.protocol.messages import LabelRequest

    core = TrainerCore(_cfg(tmp_path), "test")
    size = core.cfg.env.image_size
    levels = np.array([10, 200, 50, 120, 90, 30], np.uint8)              # image 0 of each pair
    others = np.array([60, 100, 20, 250, 180, 40], np.uint8)             # image 1

    def img(v):
        return np.broadcast_to(v[:, None, None, None], (len(v), size, size, 3)).copy()

    request = LabelRequest(run="core", request_id="r", task="button-press", goal="Press a button.",
                           images0=img(levels), images1=img(others), truth0=np.zeros((6, 2), np.float32),
                           truth1=np.zeros((6, 2), np.float32), env_step=0)
    brighter = np.where(others > levels, 1, 0).astype(np.int8)           # labels: the brighter image is better
    labels = brighter.copy()
    labels[[0, 2]] = [-1, 1 - brighter[2]]                             # one no-preference, one against the rule
    core.score_new_pairs(request, labels)
    assert NEW_PAIRS not in core.stats                                   # version 0: r_ψ untrained, not scored
    core.version = 1
    core.model = _Brightness(+1.0)
    core.score_new_pairs(request, labels)
    assert core.stats[NEW_PAIRS] == pytest.approx(4 / 5)                 # 5 decisive labels, the brightness model agrees with 4
    core.model = _Brightness(-1.0)
    core.score_new_pairs(request, labels)
    assert core.stats[NEW_PAIRS] == pytest.approx(1 / 5)
    core.score_new_pairs(request, np.full(6, -1, np.int8))               # no decisive label: left out, not NaN
    assert NEW_PAIRS not in core.stats and NEW_PAIRS not in core.report()


def test_r_psi_is_compared_with_the_truth_potential_on_the_reservoir_once_per_version(tmp_path):
    """potential/truth_pair_agreement and potential/truth_spearman: r_ψ on 𝓘's images against their truth."""
    from common.algo.phi_quality import TRUTH_AGREEMENT, TRUTH_SPEARMAN

    core = TrainerCore(_cfg(tmp_path, 0, "potential.truth_scale=[1.0, 1.0]"), "test")
    size = core.cfg.env.image_size
    obj = np.linspace(0.9, 0.1, 40)                       # the object nearer its goal in each later image
    images = np.broadcast_to((255 * (1 - obj)).astype(np.uint8)[:, None, None, None], (40, size, size, 3)).copy()
    core.reservoir.offer(images, np.stack([obj, np.full(40, 0.3)], axis=1).astype(np.float32))
    core.model = _Brightness(+1.0)                        # brighter = nearer the goal: the truth's order
    values = core.score_quality()
    assert values[TRUTH_AGREEMENT] == 1.0 and values[TRUTH_SPEARMAN] == pytest.approx(1.0)
    core.model = _Brightness(-1.0)
    values = core.score_quality()
    assert values[TRUTH_AGREEMENT] == 0.0 and values[TRUTH_SPEARMAN] == pytest.approx(-1.0)
    assert TRUTH_AGREEMENT not in core.report() and TRUTH_AGREEMENT in core.version_metrics()
    no_scale = TrainerCore(_cfg(tmp_path / "b", 0), "test")      # no scale: the pair agreement only
    no_scale.reservoir.offer(images, np.stack([obj, np.full(40, 0.3)], axis=1).astype(np.float32))
    no_scale.model = _Brightness(+1.0)
    assert set(no_scale.score_quality()) == {TRUTH_AGREEMENT, "potential/heldout_score_s"}


def test_saturation_counts_flat_and_saturated_steps():
    from common.algo.phi_quality import FLAT_STEPS, MEDIAN_ABS_F, SATURATED, saturation

    f = np.array([-20.0, -19.0, 0.0, 0.5, 30.0])          # Φ = 0.9σ(f): ≈0, ≈0, 0.45, 0.56, ≈0.9
    s = saturation(f, 0.9)
    assert s[MEDIAN_ABS_F] == 19.0 and s[SATURATED] == pytest.approx(3 / 5)
    assert s[FLAT_STEPS] == pytest.approx(1 / 4)          # only −20 → −19 changes Φ by < 1e-3


def _demo_pool(n: int, size: int) -> DemoPool:
    """A demo pool of ``n`` frames whose pixels and truth carry their index (so a drawn frame is recognised)."""
    images = np.broadcast_to((np.arange(n, dtype=np.uint8) + 100)[:, None, None, None], (n, size, size, 3)).copy()
    truth = np.stack([np.arange(n, dtype=np.float32) + 5, np.zeros(n, np.float32)], axis=1)
    return DemoPool(images=images, truth=truth, episodes=1, reached_goal=1, render_s=0.0)


@pytest.mark.parametrize("share", [0.0, 0.25, 1.0])
def test_a_demo_share_of_each_rounds_frames_comes_from_the_demo_pool_with_its_truth(tmp_path, share):
    """potential.demo_share (ours): each frame of a round's pairs is a demo frame with that probability, carrying
    its own truth (what the oracle labels); the reservoir's frames are the rest; labels/demo_frames counts them."""
    core = TrainerCore(_cfg(tmp_path, 0, f"potential.demo_share={share}", "potential.queries_per_round=400"), "test")
    size = core.cfg.env.image_size
    core.reservoir.offer(np.zeros((50, size, size, 3), np.uint8), np.full((50, 2), 0.5, np.float32))   # 𝓘: dark frames
    assert "labels/demo_frames" not in core.report()                  # no pool: nothing said
    core.demos = _demo_pool(20, size)
    request = core.make_request()
    frames = np.concatenate([request.images0, request.images1])
    truth = np.concatenate([request.truth0, request.truth1])
    from_demo = frames[:, 0, 0, 0] >= 100
    # each demo frame's truth is its own (pixel value − 100 + 5), each reservoir frame's the reservoir's
    np.testing.assert_array_equal(truth[from_demo, 0], frames[from_demo, 0, 0, 0].astype(np.float32) - 95)
    assert (truth[~from_demo] == 0.5).all()
    assert core.report()["labels/demo_frames"] == from_demo.sum() == core.demo_frames_asked
    n = len(frames)                                                    # 800 frames: the share within 4 sd
    assert abs(from_demo.mean() - share) <= 4 * np.sqrt(share * (1 - share) / n) + 1e-9
    if 0 < share < 1:
        assert len(np.unique(frames[from_demo, 0, 0, 0])) > 10          # drawn over the whole pool


@pytest.mark.system      # renders real rollouts
def test_the_demo_pool_is_noisy_expert_episodes_of_the_runs_task(tmp_path):
    cfg = _cfg(tmp_path, 3, "potential.demo_episodes=2", "potential.demo_noise=0.3")
    pool = DemoPool.from_config(cfg)
    assert pool.episodes == 2 and pool.images.shape[1:] == (48, 48, 3) and len(pool.images) == len(pool.truth)
    assert len(pool.images) > 2 * 40                                   # every frame of two button-press episodes
    assert pool.reached_goal >= 1                                      # noise 0.3 still presses the button
    assert len(pool.episode_of) == len(pool.images) and set(pool.episode_of) == {0, 1}
    assert (np.diff(pool.episode_of) >= 0).all()                       # each episode's frames together, in order
    obj = pool.truth[:, 0]
    assert obj.min() < obj.max()                                       # the button moved: the object's phase is in it
    clean = DemoPool.from_config(_cfg(tmp_path, 3, "potential.demo_episodes=2", "potential.demo_noise=0"))
    assert len(clean.images) != len(pool.images) or not np.array_equal(clean.images, pool.images)   # the noise acts
    with pytest.raises(NoExpert):
        DemoPool.from_config(load_config("smoke", overrides=[
            "env.task=user", "env.entry_point=tests.user_hooks:LineEnv", "env.episode_steps=20",
            "env.goal=Move the dot to the right.", "env.truth=tests.user_hooks:line_truth", "potential.demo_episodes=1"]))
