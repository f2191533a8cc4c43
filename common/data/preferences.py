"""The potential trainer's data: the image reservoir 𝓘 the label pairs are drawn from (``Reservoir``), and the
preference set 𝓓 of every labelled pair, one durable file per label round (``PreferenceDataset``,
``runs/<RUN>/preferences/round-NNNNNN.npz``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.durable import read_checked, write_atomic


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
        def read(path: Path) -> tuple[np.ndarray, ...]:
            with np.load(path) as d:
                return d["images0"], d["images1"], d["labels"]
        for f in sorted(folder.glob("round-*.npz")):
            self._append(*read_checked(f, read, "the label round"))
        self.rounds = len(self.labels)

    def _append(self, i0: np.ndarray, i1: np.ndarray, y: np.ndarray) -> None:
        self.images0.append(i0)
        self.images1.append(i1)
        self.labels.append(y)
        self._cat = None

    def add(self, i0: np.ndarray, i1: np.ndarray, y: np.ndarray, t0: np.ndarray, t1: np.ndarray,
            answers: list[str], parsed: list[bool], env_step: int = -1) -> None:
        write_atomic(self.folder / f"round-{self.rounds:06d}.npz", lambda f: np.savez(
            f, images0=i0, images1=i1, labels=y, truth0=t0, truth1=t1, answers=np.asarray(answers, dtype=str),
            parsed=np.asarray(parsed or [True] * len(y), bool), env_step=np.int64(env_step)))   # durable: labels cost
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
