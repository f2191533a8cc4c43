"""Vectorised actors (actors.envs_per_actor): one process steps n environments with one batched policy
forward per step, each environment its own stream. Without Zenoh: the actor core (``VecActor``) against
n single-environment cores, on real Meta-World environments with rendering; the learner core taking the
streams of one actor process."""

import dataclasses

import numpy as np
import pytest
import torch

from common.algo.sac_nets import Actor
from common.config import load_config
from common.cores.actor import ChunkWriter, VecActor, env_seeds
from common.cores.learner import LearnerCore
from common.envs import Step, TaskEnv
from common.protocol.messages import TransitionChunk, decode, stream_name

pytestmark = [pytest.mark.xdist_group("vec"),   # one worker builds the module's rollouts (the `runs` fixture)
              pytest.mark.slow]            # which takes most of a minute

TASK, SIZE = "button-press", 48         # the smoke profile's image size
EPISODE, CHUNK = 12, 5                  # short episodes: boundaries inside and across chunks
EXPLORE, STEPS = 16, 28                 # uniform random actions for 16 steps, then the policy
FLUSHED = STEPS // CHUNK * CHUNK        # rows sent in chunks (the last 3 wait for the next)
STARTS = -(-FLUSHED // EPISODE)         # episodes opened among them
RUN_SEED, INDEX, N = 3, 1, 3            # actor 1 with 3 environments stands in for single actors 3, 4, 5
ROWS = ("obs", "action", "reward", "dense_reward", "next_obs", "terminated", "truncated", "success",
        "episode", "episode_start", "next_image", "next_truth", "start_images", "start_truth")


def _env(seed: int) -> TaskEnv:
    env = TaskEnv(TASK, image_size=SIZE, seed=seed, render=True)
    env.spec = dataclasses.replace(env.spec, episode_steps=EPISODE)
    return env


def _policy() -> Actor:
    torch.manual_seed(0)
    return Actor(18, 4, -np.ones(4, np.float32), np.ones(4, np.float32), hidden=64, layers=2)


def _collect(actor: str, seeds: list[int], policy: Actor) -> dict[str, list[TransitionChunk]]:
    """STEPS lockstep steps of a VecActor over ``seeds`` (policy version 0, then 1): its chunks by stream."""
    sent: list[bytes] = []
    envs = [_env(s) for s in seeds]
    writers = [ChunkWriter("vec", actor, "inc", CHUNK, max_unacked=100, resend_after_s=10.0, send=sent.append, env=i)
               for i in range(len(seeds))]
    core = VecActor(envs, writers, seeds, policy)
    core.reset()
    try:
        for t in range(STEPS):
            version = 0 if t < EXPLORE else 1
            if core.step(version):
                core.flush(version)
    finally:
        for env in envs:
            env.close()
    assert core.steps == STEPS * len(seeds)
    chunks: dict[str, list[TransitionChunk]] = {}
    for payload in sent:
        c = decode(payload, TransitionChunk)
        chunks.setdefault(c.stream, []).append(c)
    return chunks


def _rows(chunks: list[TransitionChunk]) -> dict[str, np.ndarray]:
    return {name: np.concatenate([getattr(c, name) for c in chunks]) for name in ROWS}


@pytest.fixture(scope="module")
def runs():
    """The vectorised actor's streams, and the single-environment actors' (one stream each)."""
    policy = _policy()
    vec = _collect("actor-1", env_seeds(RUN_SEED, INDEX, N), policy)
    single = [_collect(f"actor-{j}", env_seeds(RUN_SEED, j, 1), policy)
              for j in range(INDEX * N, INDEX * N + N)]
    return vec, single


def test_env_seeds_of_a_vectorised_actor_are_those_of_the_single_actors_it_stands_in_for():
    assert env_seeds(RUN_SEED, INDEX, N) == [3003, 3004, 3005]
    assert [env_seeds(RUN_SEED, j, 1)[0] for j in (3, 4, 5)] == [3003, 3004, 3005]
    assert env_seeds(7, 4, 1) == [7004]                 # n = 1: run.seed · 1000 + index, as before
    with pytest.raises(ValueError, match="another run seed"):
        env_seeds(0, 500, 2)
    with pytest.raises(Exception, match="at most 1000"):
        load_config("smoke", overrides=["actors.count=64", "actors.envs_per_actor=16"])


@pytest.mark.slow
def test_vectorised_actor_produces_the_transitions_of_single_env_actors_with_the_same_seeds(runs):
    vec, single = runs
    assert sorted(vec) == sorted(stream_name("actor-1", "inc", i) for i in range(N))
    for i in range(N):
        mine, theirs = vec[stream_name("actor-1", "inc", i)], single[i][stream_name(f"actor-{INDEX * N + i}", "inc")]
        assert [c.seq for c in mine] == [c.seq for c in theirs] == list(range(STEPS // CHUNK))
        assert all(c.env == i for c in mine) and all(c.env == 0 for c in theirs)
        assert [c.policy_version for c in mine] == [c.policy_version for c in theirs]
        a, b = _rows(mine), _rows(theirs)
        assert a["episode_start"].sum() == b["episode_start"].sum() == STARTS == 3   # boundaries crossed
        # the initial exploration steps: bit for bit, images included
        explore = slice(0, EXPLORE)
        for name in ROWS:
            if name in ("start_images", "start_truth"):
                continue
            assert np.array_equal(a[name][explore], b[name][explore]), f"env {i}: {name} differs while exploring"
        first_starts = int(a["episode_start"][explore].sum())
        assert np.array_equal(a["start_images"][:first_starts], b["start_images"][:first_starts])
        assert np.array_equal(a["start_truth"][:first_starts], b["start_truth"][:first_starts])
        # with the policy: each environment's own noise ε, the same as its single actor's; the batched forward
        # may round the last bit of a row differently from the same row alone (a ~1e-8 difference of actions)
        policy = slice(EXPLORE, None)
        np.testing.assert_allclose(a["action"][policy], b["action"][policy], rtol=0, atol=1e-5)
        np.testing.assert_allclose(a["next_obs"][policy], b["next_obs"][policy], rtol=0, atol=1e-4)
        for name in ("episode", "episode_start", "reward", "success", "truncated"):
            assert np.array_equal(a[name], b[name]), f"env {i}: {name}"
    # the environments differ from one another (each its own seed, its own exploration)
    actions = [_rows(vec[stream_name("actor-1", "inc", i)])["action"] for i in range(N)]
    assert not np.array_equal(actions[0], actions[1]) and not np.array_equal(actions[1], actions[2])


def test_batched_policy_noise_is_per_environment():
    """With the same states, a batched draw gives each row its environment's ε: row i equals the single
    actor's action up to the batched forward's rounding."""
    pi = _policy()
    obs = np.random.default_rng(0).normal(size=(N, 18)).astype(np.float32)
    seeds = [11, 12, 13]
    rngs = [np.random.default_rng(s) for s in seeds]
    eps = np.stack([r.standard_normal(4, dtype=np.float32) for r in rngs])
    batched = pi.act(obs, deterministic=False, eps=eps)
    for i, s in enumerate(seeds):
        alone = pi.act(obs[i], deterministic=False, eps=np.random.default_rng(s).standard_normal(4, dtype=np.float32))
        np.testing.assert_allclose(batched[i], alone, rtol=0, atol=1e-6)
    assert not np.allclose(batched[0], batched[1])


class _StubEnv:
    """Stands in for a TaskEnv where the stream logic needs no simulator."""

    action_low, action_high = -np.ones(4, np.float32), np.ones(4, np.float32)
    truth = {"obj_to_goal": 0.5, "grip_to_obj": 0.2}

    def reset(self):
        return np.zeros(18, np.float32), None, self.truth

    def step(self, action):
        return Step(obs=np.zeros(18, np.float32), reward=0.0, dense_reward=1.0, terminated=False, truncated=False,
                    success=False, image=None, truth=self.truth)


def test_credit_bounded_lag_and_resends_are_per_stream():
    now = [0.0]
    sent: list[bytes] = []
    writers = [ChunkWriter("vec", "actor-0", "inc", 2, max_unacked=2, resend_after_s=5.0, send=sent.append,
                           clock=lambda: now[0], env=i) for i in range(2)]
    core = VecActor([_StubEnv(), _StubEnv()], writers, [0, 1], policy=None)
    core.reset()
    for _ in range(4):
        if core.step(0):
            core.flush(0)
    s0, s1 = stream_name("actor-0", "inc", 0), stream_name("actor-0", "inc", 1)
    chunks = [decode(p, TransitionChunk) for p in sent]
    assert [(c.stream, c.seq) for c in chunks] == [(s0, 0), (s1, 0), (s0, 1), (s1, 1)]
    assert core.blocked                                              # 2 chunks in flight in each stream
    core.acked({s0: 1})                                              # the learner trained on stream 0's
    assert not writers[0].blocked and writers[1].blocked and core.blocked   # lockstep: stream 1 holds all back
    now[0] = 6.0
    assert core.resend_overdue() == [(s1, 0), (s1, 1)] and core.resent == 2
    assert sent[4:] == [sent[1], sent[3]]                            # stream 1's, byte for byte
    core.acked({s1: 0, "actor-9/other": 5})                          # another actor's stream: not ours
    assert not core.blocked and list(writers[1].outbox) == [1]


def test_the_learner_takes_every_stream_of_one_actor_process_and_links_their_episodes(runs, tmp_path):
    vec, _ = runs
    cfg = load_config("smoke", overrides=[f"run.runs_dir={tmp_path}", "run.name=vec", f"env.image_size={SIZE}",
                                          "eval.every_steps=100000", "actors.envs_per_actor=3"])
    core = LearnerCore(cfg, "learner-inc")
    streams = [vec[stream_name("actor-1", "inc", i)] for i in range(N)]
    for chunks in zip(*streams):                       # interleaved, as they arrive
        for c in chunks:
            assert core.ingest(c) is None
    assert core.admission.refused_total == 0 and core.env_steps == N * FLUSHED
    while core.can_update():                           # nothing is owed before the initial exploration steps
        core.update()
    credit = core.credit(force=True)
    assert credit.acked == {stream_name("actor-1", "inc", i): STEPS // CHUNK - 1 for i in range(N)}
    b = core.buffer
    linked = np.flatnonzero(b.prev[: b.size] >= 0)
    assert b.size == N * FLUSHED and len(linked) == b.size - N * STARTS   # all but each episode's first row
    assert np.array_equal(b.next_obs[b.prev[linked]], b.obs[linked])    # s' of the predecessor is s: its own stream
    # an environment this run's actors do not have (envs_per_actor = 3: 0, 1, 2) is refused whole
    problem = core.ingest(streams[0][0].model_copy(update={"env": N, "seq": 99}))
    assert "environment 3 of actor-1" in problem and core.admission.refused["bounds"] == 1 and b.size == N * FLUSHED
