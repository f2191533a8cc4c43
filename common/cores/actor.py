"""The actor's protocol logic: rows into chunks, the outbox of unacknowledged chunks, bounded lag, re-sends.

Algorithm 2, lines 1–6, the data-collection half: each env step (s_t, a_t, r_{t+1}, s_{t+1}, the
image I_{t+1}) becomes a row; ``chunk_steps`` rows make a TransitionChunk, encoded once and handed
to ``send``. At most ``max_unacked`` chunks may be unacknowledged (the learner's Credit says which
it has trained on); the shell waits while ``blocked``. A chunk unacknowledged for
``resend_after_s`` is sent again, byte for byte — the learner drops duplicates — so a learner
restart loses nothing.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from common.messages import TransitionChunk, encode
from common.oracle import truth_vector

NO_IMAGE = np.zeros((0, 0, 3), np.uint8)     # sparse and dense render nothing


class ChunkWriter:
    _COLUMNS = ("obs", "action", "reward", "dense", "next_obs", "terminated", "truncated", "success",
                "episode", "start", "next_image", "next_truth", "start_images", "start_truth")

    def __init__(self, run: str, actor: str, incarnation: str, chunk_steps: int, max_unacked: int,
                 resend_after_s: float, send: Callable[[bytes], None], clock: Callable[[], float] = time.monotonic):
        self.run, self.actor, self.incarnation = run, actor, incarnation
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
            start_truth=np.asarray(r["start_truth"], np.float32).reshape(-1, 2))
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

    def resend_due(self, now: float | None = None) -> list[int]:
        """Send again every chunk unacknowledged for ``resend_after_s``; their seqs."""
        now = self._clock() if now is None else now
        due = self.due_for_resend(now)
        for s in due:
            payload, _ = self.outbox[s]
            self._send(payload)
            self.outbox[s] = (payload, now)
        self.resent += len(due)
        return due
