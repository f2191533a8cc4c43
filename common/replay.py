"""The learner's replay buffer 𝓑 and the potential trainer's image reservoir 𝓘 and preference set 𝓓.

Ring replay buffer with next-state images and a full-buffer Φ relabel.

Each transition stores the image of s' once. The image of s is the image of s' of the
episode's previous transition (``prev`` link), or — for the first live transition of an
episode — one extra image per episode (the reset image, or the image inherited when the
predecessor was overwritten). So Φ(s) and Φ(s') can both be recomputed for every stored
transition, also after the ring has wrapped (RL-VLM-F and BPref relabel only up to the
write index).

Potentials are stored as ``phi_raw[j] = λσ(r_ψ(image of s'_j))`` (not yet zeroed at terminal
states); the shaped reward r + γΦ(s') − Φ(s) (Eq. 1, 2) is formed at sample time with
Φ(s') = 0 where s' is terminal (Eq. 5). ``terminated`` and ``truncated`` are kept apart:
only termination stops bootstrapping.

A relabel runs in slices (``relabel_step``) between gradient updates, so training never
stalls; until it completes, sampling uses the previous potential version throughout.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from common.pbrs import shaped_reward

PotentialFn = Callable[[np.ndarray], np.ndarray]   # uint8 images (n, H, W, 3) -> Φ (n,) float32


REWARD_MODES = ("sparse", "dense", "pbrs", "learned")


class Transitions(NamedTuple):
    """Consecutive rows of one stream, as ``ReplayBuffer.add`` takes them (a TransitionChunk has the same fields)."""
    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray         # the sparse reward r
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    episode: np.ndarray        # the stream's episode number of each row
    episode_start: np.ndarray  # True where a row opens an episode (its s-image is in start_images)
    next_image: np.ndarray     # I(s') per row
    start_images: np.ndarray   # I(s) of each row that opens an episode, in order
    dense_reward: np.ndarray | None = None


class Batch(NamedTuple):
    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray         # the reward SAC trains on (for "pbrs": the shaped reward R', Eq. 2)
    next_obs: np.ndarray
    terminated: np.ndarray     # float32 0/1
    sparse_reward: np.ndarray


@dataclass
class _Relabel:
    version: int
    fn: PotentialFn
    phi: np.ndarray            # Φ of every slot's s' image under the new version
    cursor: int = 0


class ReplayBuffer:
    def __init__(self, capacity: int, obs_dim: int, act_dim: int, image_shape: tuple[int, int, int],
                 gamma: float, seed: int = 0, reward_mode: str = "pbrs"):
        """reward_mode — what ``sample`` returns as reward:
        sparse: r; dense: the env's dense reward; pbrs: r + γΦ(s') − Φ(s) (VLM-PBRS);
        learned: r + v(s') where v is the stored learned value (RL-VLM-F: σ(r_ψ(I(s'))))."""
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        if reward_mode not in REWARD_MODES:
            raise ValueError(f"reward_mode {reward_mode!r}; one of {', '.join(REWARD_MODES)}")
        self.reward_mode = reward_mode
        if len(image_shape) != 3 or image_shape[-1] != 3:
            raise ValueError(f"image_shape must be (H, W, 3) (0 × 0 × 3 when no images are kept), got {image_shape}")
        self.capacity, self.gamma = capacity, gamma
        self.image_shape = tuple(image_shape)
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, act_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.dense_reward = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, bool)
        self.truncated = np.zeros(capacity, bool)
        self.next_image = np.zeros((capacity, *image_shape), np.uint8)
        self.phi_raw = np.zeros(capacity, np.float32)     # λσ(r_ψ(I(s')))
        self.phi_first = np.zeros(capacity, np.float32)   # Φ(s) where prev == -1
        self.prev = np.full(capacity, -1, np.int64)
        self.succ = np.full(capacity, -1, np.int64)
        self.episode_id = np.full(capacity, -1, np.int64)
        # image of s for the first live transition of each episode, and its Φ
        self._first_image: dict[int, np.ndarray] = {}
        self._first_phi: dict[int, float] = {}
        self._episode_ids: dict[tuple[str, int], int] = {}   # open episodes of each stream
        self._next_episode_id = 0
        self._last_slot: dict[int, int] = {}             # episode id -> newest slot
        self.pos = 0
        self.size = 0
        self.inserted = 0
        self.version = 0          # potential version that phi_raw/phi_first hold (0: Φ ≡ 0)
        self.relabels = 0
        self._job: _Relabel | None = None
        self._fn: PotentialFn | None = None
        self._rng = np.random.default_rng(seed)

    # ---------------------------------------------------------------- insertion
    def add(self, stream: str, rows: Transitions) -> None:
        """Append consecutive transitions of one stream (an actor incarnation); ``rows`` is a
        :class:`Transitions` or anything with its fields (a ``TransitionChunk``)."""
        obs, action, reward, next_obs = rows.obs, rows.action, rows.reward, rows.next_obs
        terminated, truncated, episode, episode_start = rows.terminated, rows.truncated, rows.episode, rows.episode_start
        next_image, start_images, dense_reward = rows.next_image, rows.start_images, rows.dense_reward
        n = len(obs)
        phi_next = self._phi(self._fn, next_image, n)
        phi_start = self._phi(self._fn, start_images, len(start_images))
        job_next = job_start = None
        if self._job is not None:
            job_next = self._job.fn(next_image)
            job_start = self._job.fn(start_images) if len(start_images) else np.zeros(0, np.float32)
        k = 0
        for i in range(n):
            j = self.pos
            if self.size == self.capacity:
                self._evict(j)
            key = (stream, int(episode[i]))
            if episode_start[i] or key not in self._episode_ids:
                eid = self._episode_ids[key] = self._next_episode_id
                self._next_episode_id += 1
                if episode_start[i]:
                    self._first_image[eid] = start_images[k].copy()
                    self._first_phi[eid] = float(phi_start[k])
                    if job_start is not None:
                        self._job_first[eid] = float(job_start[k])
                    k += 1
            eid = self._episode_ids[key]
            last = self._last_slot.get(eid, -1)
            self.prev[j], self.succ[j] = last, -1
            if last >= 0:
                self.succ[last] = j
            else:
                self.phi_first[j] = self._first_phi.get(eid, 0.0)
            self._last_slot[eid] = j
            self.episode_id[j] = eid
            self.obs[j], self.action[j], self.reward[j], self.next_obs[j] = obs[i], action[i], reward[i], next_obs[i]
            self.terminated[j], self.truncated[j] = terminated[i], truncated[i]
            self.dense_reward[j] = dense_reward[i] if dense_reward is not None else 0.0
            self.next_image[j] = next_image[i]
            self.phi_raw[j] = phi_next[i]
            if job_next is not None:
                self._job.phi[j] = job_next[i]
            if terminated[i] or truncated[i]:
                self._episode_ids.pop(key, None)    # the stream's next row starts a new episode
            self.pos = (j + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)
            self.inserted += 1

    def _evict(self, j: int) -> None:
        """Slot j (the oldest transition) is about to be overwritten."""
        eid, s = int(self.episode_id[j]), int(self.succ[j])
        if s >= 0:
            # the successor becomes the episode's first live transition: keep the image of its s
            self._first_image[eid] = self.next_image[j].copy()
            self._first_phi[eid] = float(self.phi_raw[j])
            if self._job is not None:
                self._job_first[eid] = float(self._job.phi[j])
            self.prev[s] = -1
            self.phi_first[s] = self.phi_raw[j]
        elif self._last_slot.get(eid) == j and not (self.terminated[j] or self.truncated[j]):
            # episode still running in its stream: the next row's s is this image
            self._first_image[eid] = self.next_image[j].copy()
            self._first_phi[eid] = float(self.phi_raw[j])
            if self._job is not None:
                self._job_first[eid] = float(self._job.phi[j])
            del self._last_slot[eid]
        else:
            self._first_image.pop(eid, None)
            self._first_phi.pop(eid, None)
            if self._last_slot.get(eid) == j:
                del self._last_slot[eid]

    @staticmethod
    def _phi(fn: PotentialFn | None, images: np.ndarray, n: int) -> np.ndarray:
        if fn is None or n == 0:
            return np.zeros(n, np.float32)
        return np.asarray(fn(images), np.float32)

    # ---------------------------------------------------------------- relabel
    def begin_relabel(self, version: int, fn: PotentialFn) -> None:
        """Start recomputing Φ for every stored transition under potential ``version``.

        A newer version replaces a relabel still in progress."""
        self._job = _Relabel(version, fn, np.zeros(self.capacity, np.float32))
        self._job_first: dict[int, float] = {}

    @property
    def relabel_pending(self) -> bool:
        return self._job is not None

    def relabel_step(self, max_images: int) -> bool:
        """Recompute Φ for up to ``max_images`` more slots; return True when the relabel completed."""
        job = self._job
        if job is None:
            return False
        end = min(job.cursor + max_images, self.size)
        if end > job.cursor:
            job.phi[job.cursor:end] = job.fn(self.next_image[job.cursor:end])
            job.cursor = end
        if job.cursor < self.size:
            return False
        # first images of episodes that have none computed under the new version yet
        missing = [e for e in self._first_image if e not in self._job_first]
        if missing:
            phis = job.fn(np.stack([self._first_image[e] for e in missing]))
            self._job_first.update(zip(missing, map(float, phis)))
        self.phi_raw = job.phi
        self._first_phi = {e: self._job_first[e] for e in self._first_image}
        n = self.size
        firsts = np.flatnonzero(self.prev[:n] < 0)
        self.phi_first[firsts] = [self._first_phi.get(int(self.episode_id[j]), 0.0) for j in firsts]
        self._fn, self.version, self._job = job.fn, job.version, None
        self.relabels += 1
        return True

    # ---------------------------------------------------------------- sampling
    def potentials(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Φ(s), Φ(s')) for slots ``idx``; Φ(s') = 0 at terminal states (Eq. 5)."""
        prev = self.prev[idx]
        phi_s = np.where(prev >= 0, self.phi_raw[np.maximum(prev, 0)], self.phi_first[idx])
        phi_next = np.where(self.terminated[idx], 0.0, self.phi_raw[idx]).astype(np.float32)
        return phi_s.astype(np.float32), phi_next

    def sample(self, batch_size: int) -> Batch:
        if self.size == 0:
            raise ValueError("cannot sample from an empty buffer")
        idx = self._rng.integers(0, self.size, batch_size)
        r = self.reward[idx]
        if self.reward_mode == "pbrs":
            phi_s, phi_next = self.potentials(idx)
            train = shaped_reward(r, phi_s, phi_next, self.gamma)           # R' = R + γΦ(s') − Φ(s)
        elif self.reward_mode == "learned":
            train = r + self.phi_raw[idx]                                 # RL-VLM-F: r + σ(r_ψ(s'))
        elif self.reward_mode == "dense":
            train = self.dense_reward[idx]
        else:
            train = r
        return Batch(self.obs[idx], self.action[idx], train.astype(np.float32), self.next_obs[idx],
                     self.terminated[idx].astype(np.float32), r)

    def nbytes(self) -> int:
        arrays = (self.obs, self.next_obs, self.action, self.reward, self.dense_reward, self.terminated, self.truncated, self.next_image,
                  self.phi_raw, self.phi_first, self.prev, self.succ, self.episode_id)
        return sum(a.nbytes for a in arrays) + sum(v.nbytes for v in self._first_image.values())


class Reservoir:
    """Uniform sample over every image ever offered (Vitter's Algorithm R), with its ground truth."""

    def __init__(self, capacity: int, image_shape: tuple[int, ...], seed: int):
        self.images = np.zeros((capacity, *image_shape), np.uint8)
        self.truth = np.zeros((capacity, 2), np.float32)
        self.capacity, self.seen = capacity, 0
        self.rng = np.random.default_rng(seed)

    def offer(self, images: np.ndarray, truth: np.ndarray) -> None:
        for img, tr in zip(images, truth):
            if self.seen < self.capacity:
                j = self.seen
            else:
                j = int(self.rng.integers(0, self.seen + 1))
                if j >= self.capacity:
                    self.seen += 1
                    continue
            self.images[j], self.truth[j] = img, tr
            self.seen += 1

    @property
    def size(self) -> int:
        return min(self.seen, self.capacity)

    def sample_pairs(self, m: int) -> tuple[np.ndarray, np.ndarray]:
        """M pairs of distinct slots, uniform at random."""
        i = self.rng.integers(0, self.size, m)
        j = (i + self.rng.integers(1, self.size, m)) % self.size
        return i, j


class PreferenceDataset:
    """𝓓: labelled pairs, one .npz file per round in ``runs/<run>/preferences/``."""

    def __init__(self, folder: Path):
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.images0: list[np.ndarray] = []
        self.images1: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []
        for f in sorted(folder.glob("round-*.npz")):
            with np.load(f) as d:
                self._append(d["images0"], d["images1"], d["labels"])
        self.rounds = len(self.labels)

    def _append(self, i0: np.ndarray, i1: np.ndarray, y: np.ndarray) -> None:
        self.images0.append(i0)
        self.images1.append(i1)
        self.labels.append(y)
        self._cat = None

    def add(self, i0: np.ndarray, i1: np.ndarray, y: np.ndarray, t0: np.ndarray, t1: np.ndarray,
            answers: list[str], parsed: list[bool], env_step: int = -1) -> None:
        tmp = self.folder / f".round-{self.rounds:06d}.tmp.npz"
        np.savez(tmp, images0=i0, images1=i1, labels=y, truth0=t0, truth1=t1, answers=np.asarray(answers, dtype=str),
                 parsed=np.asarray(parsed or [True] * len(y), bool), env_step=np.int64(env_step))
        tmp.replace(self.folder / f"round-{self.rounds:06d}.npz")
        self._append(i0, i1, y)
        self.rounds += 1

    @property
    def count(self) -> int:
        return int(sum(len(y) for y in self.labels))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._cat is None:
            self._cat = (np.concatenate(self.images0), np.concatenate(self.images1), np.concatenate(self.labels))
            # keep one copy: the rounds now live in the concatenated arrays
            self.images0, self.images1, self.labels = [self._cat[0]], [self._cat[1]], [self._cat[2]]
        return self._cat
