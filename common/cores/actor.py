"""The actor's logic: stepping its environments, rows into chunks, the outbox of unacknowledged chunks,
bounded lag, re-sends.

Algorithm 2, lines 1–6, the data-collection half: a_t ~ π_θ(·|s_t) (uniform random actions until the
first policy), then each env step (s_t, a_t, r_{t+1}, s_{t+1}, the image I_{t+1}) becomes a row;
``chunk_steps`` rows make a TransitionChunk, encoded once and handed to ``send``. At most
``max_unacked`` chunks may be unacknowledged (the learner's Credit says which it has trained on);
the shell waits while ``blocked``. A chunk unacknowledged for ``resend_after_s`` is sent again, byte
for byte — the learner drops duplicates — so a learner restart loses nothing.

``ChunkWriter`` is one environment's stream; ``VecActor`` steps ``actors.envs_per_actor`` environments
in lockstep with one batched policy forward per step, each environment its own stream.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from common.labeling.oracle import truth_vector
from common.protocol.messages import TransitionChunk, encode, stream_name

NO_IMAGE = np.zeros((0, 0, 3), np.uint8)     # sparse and dense render nothing


class ChunkWriter:
    _COLUMNS = ("obs", "action", "reward", "dense", "next_obs", "terminated", "truncated", "success",
                "episode", "start", "next_image", "next_truth", "start_images", "start_truth")

    def __init__(self, run: str, actor: str, incarnation: str, chunk_steps: int, max_unacked: int,
                 resend_after_s: float, send: Callable[[bytes], None], clock: Callable[[], float] = time.monotonic,
                 env: int = 0):
        self.run, self.actor, self.incarnation, self.env = run, actor, incarnation, env
        self.stream = stream_name(actor, incarnation, env)    # what the learner's Credit acknowledges
        self.chunk_steps, self.max_unacked, self.resend_after_s = chunk_steps, max_unacked, resend_after_s
        self._send, self._clock = send, clock
        self.seq = 0                                      # the next chunk's number
        self.outbox: dict[int, tuple[bytes, float]] = {}  # seq -> (payload, last sent)
        self.episode = 0
        self.resent = 0
        self._starting = True       # the next row opens an episode: its s-image is the reset image
        self._start_image, self._start_truth = NO_IMAGE, None
        self._rows: dict[str, list] = {c: [] for c in self._COLUMNS}

    # ------------------------------------------------------------------ rows
    def reset(self, image: np.ndarray | None, truth: dict[str, float]) -> None:
        """A new episode starts from this frame (the reset image I(s_0) and its truth)."""
        self._starting = True
        self._start_image = NO_IMAGE if image is None else image
        self._start_truth = truth_vector(truth)

    def add(self, obs: np.ndarray, action: np.ndarray, step) -> bool:
        """One env step (``step``: a ``common.envs.Step``); True when a chunk's worth of rows waits for
        ``flush``. An episode ends at terminated or truncated: call ``reset`` before the next row."""
        if self._start_truth is None:
            raise ValueError("ChunkWriter.add before the first reset(): the episode's reset frame is needed")
        r = self._rows
        r["obs"].append(obs)
        r["action"].append(action)
        r["reward"].append(step.reward)
        r["dense"].append(step.dense_reward)
        r["next_obs"].append(step.obs)
        r["terminated"].append(step.terminated)
        r["truncated"].append(step.truncated)
        r["success"].append(step.success)
        r["episode"].append(self.episode)
        r["start"].append(self._starting)
        if self._starting:
            r["start_images"].append(self._start_image)
            r["start_truth"].append(self._start_truth)
        r["next_image"].append(NO_IMAGE if step.image is None else step.image)
        r["next_truth"].append(truth_vector(step.truth))
        self._starting = False
        if step.terminated or step.truncated:
            self.episode += 1
        return len(r["obs"]) >= self.chunk_steps

    @property
    def rows(self) -> int:
        return len(self._rows["obs"])

    def flush(self, policy_version: int) -> int:
        """Send the rows as one chunk; its seq."""
        r = self._rows
        if not r["obs"]:
            raise ValueError("flush with no rows")
        image_shape = r["next_image"][0].shape
        chunk = TransitionChunk(
            run=self.run, actor=self.actor, incarnation=self.incarnation, seq=self.seq,
            first_unacked=min(self.outbox, default=self.seq), policy_version=policy_version,
            obs=np.asarray(r["obs"], np.float32), action=np.asarray(r["action"], np.float32),
            reward=np.asarray(r["reward"], np.float32), dense_reward=np.asarray(r["dense"], np.float32),
            next_obs=np.asarray(r["next_obs"], np.float32), terminated=np.asarray(r["terminated"], bool),
            truncated=np.asarray(r["truncated"], bool), success=np.asarray(r["success"], bool),
            episode=np.asarray(r["episode"], np.int64), episode_start=np.asarray(r["start"], bool),
            next_image=np.stack(r["next_image"]),
            start_images=np.stack(r["start_images"]) if r["start_images"] else np.zeros((0, *image_shape), np.uint8),
            next_truth=np.asarray(r["next_truth"], np.float32),
            start_truth=np.asarray(r["start_truth"], np.float32).reshape(-1, 2), env=self.env)
        payload = encode(chunk)
        self._send(payload)
        self.outbox[self.seq] = (payload, self._clock())
        self.seq += 1
        for rows in r.values():
            rows.clear()
        return chunk.seq

    # ------------------------------------------------------------------ credit
    def acked(self, seq: int) -> None:
        """The learner has trained on every chunk up to ``seq`` (cumulative)."""
        for s in [s for s in self.outbox if s <= seq]:
            del self.outbox[s]

    @property
    def blocked(self) -> bool:
        """Bounded lag: too many chunks in flight; wait for Credit before stepping on."""
        return len(self.outbox) >= self.max_unacked

    def due_for_resend(self, now: float | None = None) -> list[int]:
        now = self._clock() if now is None else now
        return [s for s, (_, sent) in self.outbox.items() if now - sent > self.resend_after_s]

    def resend_overdue(self, now: float | None = None) -> list[int]:
        """Send again every chunk unacknowledged for ``resend_after_s``; their seqs."""
        now = self._clock() if now is None else now
        due = self.due_for_resend(now)
        for s in due:
            payload, _ = self.outbox[s]
            self._send(payload)
            self.outbox[s] = (payload, now)
        self.resent += len(due)
        return due


# ---------------------------------------------------------------------------------- environments
SEED_STRIDE = 1000      # run.seed · 1000 + the environment's index: seeds of different runs never meet


def env_seeds(run_seed: int, index: int, envs_per_actor: int) -> list[int]:
    """The seeds of actor ``index``'s environments. An actor with n environments stands in for the
    single-environment actors index·n … index·n + n − 1: its environment i gets the seed actor
    index·n + i would have had (run.seed · 1000 + that index), for its episodes, its exploration actions
    and its policy noise. So a run's environments are the same whatever ``actors.envs_per_actor``
    (with n = 1: run.seed · 1000 + index, as before)."""
    if envs_per_actor < 1 or index < 0:
        raise ValueError(f"actor {index} with {envs_per_actor} environments: need index ≥ 0 and at least one")
    if (index + 1) * envs_per_actor > SEED_STRIDE:
        raise ValueError(f"actor {index} × {envs_per_actor} environments: environment indices past "
                         f"{SEED_STRIDE - 1} would take another run seed's")
    return [run_seed * SEED_STRIDE + index * envs_per_actor + i for i in range(envs_per_actor)]


class VecActor:
    """n environments stepped in lockstep: one batched forward of π_θ per step for all of them, each
    environment its own stream (its ``ChunkWriter``: seqs, episodes, acknowledgements, re-sends).

    Each environment draws its exploration actions and its policy noise ε from its own generator,
    seeded like the environment (``env_seeds``), so environment i behaves as a single-environment actor
    with its seed would — exactly while actions are uniform random (the initial exploration steps); with
    a policy, up to the float rounding of a batched forward (a row of a batched matmul may differ from
    the same row alone in the last bit: ~1e-8 on the actions).

    ``envs``: objects with ``reset() -> (obs, image, truth)``, ``step(action) -> Step``, ``action_low``,
    ``action_high`` (``common.envs.TaskEnv``); ``policy``: a ``common.algo.sac.Actor``."""

    def __init__(self, envs: list, writers: list[ChunkWriter], seeds: list[int], policy):
        if not (len(envs) == len(writers) == len(seeds) >= 1):
            raise ValueError(f"{len(envs)} environments, {len(writers)} writers, {len(seeds)} seeds: one each")
        self.envs, self.writers, self.policy = envs, writers, policy
        self.rngs = [np.random.default_rng(s) for s in seeds]  # exploration actions and ε, per environment
        self.obs: list[np.ndarray] = []
        self.steps = 0                                          # env steps, all environments together

    @property
    def n(self) -> int:
        return len(self.envs)

    def reset(self) -> None:
        """Every environment starts its first episode."""
        self.obs = []
        for env, w in zip(self.envs, self.writers):
            obs, image, truth = env.reset()
            w.reset(image, truth)
            self.obs.append(obs)

    def actions(self, policy_version: int) -> np.ndarray:
        """a_t for every environment, (n, act_dim) float32: uniform random before the first policy
        (version 0), else a_t ~ π_θ(·|s_t) with one forward over the n states."""
        if policy_version == 0:
            return np.stack([rng.uniform(env.action_low, env.action_high).astype(np.float32)
                             for rng, env in zip(self.rngs, self.envs)])
        act_dim = self.policy.act_dim
        eps = np.stack([rng.standard_normal(act_dim, dtype=np.float32) for rng in self.rngs])
        return self.policy.act(np.stack(self.obs), deterministic=False, eps=eps)

    def step(self, policy_version: int) -> bool:
        """One env step in every environment (an ended episode resets at once); True when their chunks
        wait for ``flush`` (the environments step in lockstep, so they fill together)."""
        if not self.obs:
            raise ValueError("VecActor.step before reset()")
        actions = self.actions(policy_version)
        full = False
        for i, (env, w) in enumerate(zip(self.envs, self.writers)):
            step = env.step(actions[i])
            full |= w.add(self.obs[i], actions[i], step)
            if step.terminated or step.truncated:
                obs, image, truth = env.reset()
                w.reset(image, truth)
                self.obs[i] = obs
            else:
                self.obs[i] = step.obs
        self.steps += self.n
        return full

    def flush(self, policy_version: int) -> None:
        """Send every environment's waiting rows, one chunk per stream."""
        for w in self.writers:
            if w.rows:
                w.flush(policy_version)

    def acked(self, acks: dict[str, int]) -> None:
        """The learner's acknowledgements (a Credit's ``acked``: stream → highest seq trained on)."""
        for w in self.writers:
            seq = acks.get(w.stream)
            if seq is not None:
                w.acked(seq)

    @property
    def blocked(self) -> bool:
        """Bounded lag per stream: some environment has ``max_unacked`` chunks in flight, so all wait
        (they step in lockstep)."""
        return any(w.blocked for w in self.writers)

    def resend_overdue(self, now: float | None = None) -> list[tuple[str, int]]:
        """Send again every chunk unacknowledged for ``resend_after_s``; (stream, seq) of each."""
        return [(w.stream, s) for w in self.writers for s in w.resend_overdue(now)]

    @property
    def resent(self) -> int:
        return sum(w.resent for w in self.writers)
