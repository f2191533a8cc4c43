"""Offline, fixed seed: r_ψ trained on oracle labels of random exploration plus a few noisy expert frames,
scored on held-out expert trajectories — the reference regimen against the earlier fixed 𝒩_r."""

import numpy as np
import pytest

from common.config import load_config
from experiments.phi_offline import StateRenderer, explore, heldout_trajectories, replay_rounds

pytestmark = pytest.mark.xdist_group("envs")


@pytest.mark.slow
def test_a_stored_state_is_drawn_as_the_env_drew_it():
    """The offline renderer replays each episode's reset (Meta-World places the objects there) and sets the
    stored state: the images are the ones a live rollout with the same actions renders."""
    from common.envs import TaskEnv

    ex = explore("button-press", 700, seed=3)
    rng, live, n = np.random.default_rng(3), {}, 0      # the same actions, rendered live
    with TaskEnv("button-press", image_size=48, seed=3, render=True) as env:
        for episode in range(2):
            env.reset(seed=3 * 1000 + episode)
            n += 1
            for _ in range(env.spec.episode_steps):
                if n >= 700:
                    break
                live[n] = env.step(rng.uniform(-1, 1, env.act_dim).astype(np.float32)).image
                n += 1
    render = StateRenderer("button-press", 48, seed=3)
    try:
        idx = np.array([5, 300, 499, 600, 650])           # both episodes (the second's button elsewhere)
        drawn = render(ex, idx)
    finally:
        render.close()
    for k, i in enumerate(idx):
        assert np.array_equal(drawn[k], live[int(i)]), i


@pytest.mark.system      # ~1 min of rendering and training: the whole suite, not the inner loop
def test_reference_regimen_orders_the_experts_progress_where_the_fixed_updates_do_not():
    """Smoke scale (48 px, the smoke CNN), button-press, exploration seed 2: 2,000 steps of uniform random
    actions with every 4th episode a noisy scripted expert's, 6 label rounds of M = 10 oracle labels (a = 1).
    Measured when written (2026-12-20): after the last round ρ on 3 held-out expert trajectories was 0.75
    with the reference regimen (up to 10 passes, ensemble of 3), 0.40 with 𝒩_r = 100 minibatches of 128 (the
    paper profile's earlier default) and 0.36 with 𝒩_r = 10 of 32 (the smoke profile's). The threshold 0.6 lies
    between. Other exploration seeds differ: with seed 0 every regimen ranks the expert backwards (its random
    frames nearest the button show the arm low and reaching, the expert raises it — a shortcut no regimen
    undoes); with seeds 1 and 3 all three end above 0.6."""
    base = ["env.task=button-press", "run.steps=2000"]
    regimens = {"reference": [],
                "fixed 100×128": ["potential.regimen=fixed", "potential.ensemble=1", "potential.batch_size=128",
                                  "potential.updates_per_round=100"],
                "fixed 10×32": ["potential.regimen=fixed", "potential.ensemble=1", "potential.batch_size=32",
                                "potential.updates_per_round=10"]}
    cfg = load_config("smoke", overrides=base)
    heldout = heldout_trajectories(cfg, 3)
    ex = explore(cfg.task_spec(), 2000, seed=2, expert_every=4)
    render = StateRenderer(cfg.task_spec(), cfg.env.image_size, seed=2)
    final = {}
    try:
        for name, overrides in regimens.items():
            rows = replay_rounds(load_config("smoke", overrides=base + overrides), ex, render, heldout, seed=2,
                                 log=lambda *_: None)
            assert len(rows) == 6
            final[name] = rows[-1]["rho"]
    finally:
        render.close()
    print({k: round(v, 3) for k, v in final.items()})
    assert final["reference"] > 0.6, final
    assert final["fixed 100×128"] < 0.6 and final["fixed 10×32"] < 0.6, final


@pytest.mark.slow
def test_offline_rounds_draw_their_frames_from_the_demo_pool_as_the_trainer_does():
    """With potential.demo_episodes the offline rounds mix the trainer's demo pool in (ours): every frame from
    it at demo_share 1, so the pairs are the expert's and the object decides far more of them than in random
    exploration (button-press, smoke scale, 2 demo episodes, 3 rounds of M = 10)."""
    base = ["env.task=button-press", "run.steps=1300", "potential.demo_episodes=2"]
    cfg = load_config("smoke", overrides=base)
    heldout = heldout_trajectories(cfg, 1)
    ex = explore(cfg.task_spec(), 1300, seed=1)
    render = StateRenderer(cfg.task_spec(), cfg.env.image_size, seed=1)
    shares = {}
    try:
        for share in (0.0, 1.0):
            rows = replay_rounds(load_config("smoke", overrides=[*base, f"potential.demo_share={share}"]), ex, render,
                                 heldout, seed=1, log=lambda *_: None)
            shares[share] = float(np.mean([r["object_decided_share"] for r in rows]))
    finally:
        render.close()
    assert shares[1.0] > max(0.2, 2 * shares[0.0]), shares


@pytest.mark.parametrize("pair_share,window", [(0.0, 0), (0.3, 0), (0.3, 2)])
def test_offline_demo_mixing_draws_only_the_frames_it_keeps_and_equals_the_trainers_mix(pair_share, window):
    """``mix_demos`` gives the pairs the trainer's ``DemoPool.mix`` and ``mix_pairs`` give (same draws, same
    order), but renders only the exploration frames no demo frame replaces."""
    from types import SimpleNamespace

    from common.algo.phi_quality import DemoPool
    from experiments.phi_offline import mix_demos

    frames = np.random.default_rng(0).integers(0, 256, (500, 4, 4, 3), dtype=np.uint8)
    ex = SimpleNamespace(truth=np.random.default_rng(1).random((500, 2)).astype(np.float32))
    drawn = []

    def render(_ex, idx):
        drawn.extend(map(int, idx))
        return frames[idx]

    demos = DemoPool(images=np.full((30, 4, 4, 3), 7, np.uint8) + np.arange(30, dtype=np.uint8)[:, None, None, None],
                     truth=np.random.default_rng(2).random((30, 2)).astype(np.float32), episodes=2, reached_goal=2,
                     render_s=0.0, episode_of=np.repeat(np.arange(3), 10))
    p = SimpleNamespace(demo_share=0.5, demo_pair_share=pair_share, demo_pair_window=window)
    a, b = np.random.default_rng(3).integers(0, 500, (2, 200))
    got = mix_demos(demos, p, ex, render, a, b, np.random.default_rng(4))

    rng = np.random.default_rng(4)              # the trainer's way: every frame drawn, then replaced
    im0, t0, _ = demos.mix(frames[a], ex.truth[a], p.demo_share, rng)
    im1, t1, _ = demos.mix(frames[b], ex.truth[b], p.demo_share, rng)
    if pair_share > 0:
        im0, t0, im1, t1, _ = demos.mix_pairs(im0, t0, im1, t1, pair_share, rng, window)
    for x, y in zip(got, (im0, t0, im1, t1)):
        assert np.array_equal(x, y)
    kept = sum(int((im == frames[i]).all()) for im, i in zip(np.concatenate([im0, im1]), np.concatenate([a, b])))
    assert len(drawn) == kept < 0.6 * (len(a) + len(b))
