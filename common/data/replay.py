"""The learner's replay buffer 𝓑 (the potential trainer's 𝓘 and 𝓓: ``common.data.preferences``).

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

In RAM, or disk-backed (``folder``): every per-transition array — images, states, actions, the
episode ids and Φ — is a memory-mapped ``.npy`` file, so resident memory holds only the page
cache's share of them; links (prev/succ) and Φ(s) of first transitions are rebuilt on reopen. The
first images live in a pool file, one entry per episode. ``commit`` writes the bookkeeping (write
index, size, open episodes, the pool's entries, Φ version, sampling RNG, and whatever the caller
adds) atomically; a reopened buffer is exactly the buffer of its last commit. Nothing the last
commit counts is written before the next one: ``slack`` spare slots between the write index and the
oldest committed slot, pool entries reused only after a commit, a relabel writing the spare Φ array.
"""

from __future__ import annotations

import heapq
import logging
import pickle
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from common.algo.pbrs import shaped_reward
from common.durable import read_checked, write_atomic

log = logging.getLogger("replay")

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
    next_truth: np.ndarray | None = None    # (n, 2) [obj_to_goal, grip_to_obj] of s': a truth potential's input
    start_truth: np.ndarray | None = None   # the same for each start image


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
    phi: np.ndarray            # Φ of every slot's s' image under the new version (the spare phi array)
    cursor: int                # the next insertion number to recompute
    end: int                   # insertions from ``end`` on got the new Φ when they went in
    first: dict[int, float] = field(default_factory=dict)   # pool entry -> its Φ under the new version


META = "meta.pkl"


def boot_id() -> str:
    """This machine's boot (Linux): a commit not flushed to the disk is trusted only within the boot that wrote it."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def store_bytes(slots: int, obs_dim: int, act_dim: int, image_shape: tuple[int, ...]) -> int:
    """Bytes of the per-transition arrays of a store with ``slots`` slots (the first-image pool comes on top:
    one image per live episode, small beside these)."""
    per_slot = 4 * (2 * obs_dim + act_dim) + 4 + 4 + 1 + 1 + int(np.prod(image_shape)) + 8 + 2 * 4
    return slots * per_slot


def disk_problem(folder: Path, slots: int, obs_dim: int, act_dim: int, image_shape: tuple[int, ...]) -> str | None:
    """Why a new store of this size cannot go in ``folder`` (its files are sparse: a disk that fills up
    later kills the writer with SIGBUS, so the whole size must be free at the start), or None."""
    import shutil

    need = store_bytes(slots, obs_dim, act_dim, image_shape)
    probe = Path(folder)
    while not probe.exists():
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if need <= free:
        return None
    return (f"the replay on disk needs {need / 1e9:.1f} GB in {folder} and {free / 1e9:.1f} GB are free: free space, "
            f"put the run elsewhere (run.runs_dir), lower sac.replay_capacity or env.image_size, or use "
            f"sac.replay_storage=memory")


def store_settings(cfg) -> dict:
    """The learner's replay as ``cfg`` (a ``common.config.Config``) makes it: ReplayBuffer's size arguments;
    ``folder`` None unless disk-backed (``sac.replay_storage=disk``: memory-mapped in the run folder,
    reopened after a restart). The slack holds a chunk's rows at least (one add); more only spaces
    the commits that inserts force."""
    from common.envs import action_dim, observation_dim

    task, s = cfg.task_spec(), cfg.sac
    size = cfg.env.image_size if cfg.uses_labels else 0      # sparse/dense keep no images
    disk = s.replay_storage == "disk"
    return {"capacity": s.replay_capacity, "obs_dim": observation_dim(task, cfg.env.observation),
            "act_dim": action_dim(task), "image_shape": (size, size, 3),
            "folder": cfg.files.replay if disk else None,
            "slack": max(1024, 4 * cfg.actors.chunk_steps) if disk else 0}


def store_problem(cfg) -> str | None:
    """Why this run's replay cannot be made on disk (not enough free space for a new store), or None."""
    st = store_settings(cfg)
    if st["folder"] is None or (Path(st["folder"]) / META).exists():
        return None
    return disk_problem(st["folder"], st["capacity"] + st["slack"], st["obs_dim"], st["act_dim"], st["image_shape"])


# every file in a disk-backed store's folder: its arrays, its commits, and the learner's copy of the
# potential r_ψ its Φ values came from (common/cores/learner.py, potential-v<version>.pt)
STORE_SUFFIXES = (".npy", ".pkl", ".tmp", ".pt")


def remove_store(folder: Path) -> int | None:
    """Delete a finished run's disk-backed replay; the bytes its files held on the disk (they are
    sparse: less than their size), or None when ``folder`` holds anything a store does not write
    (left as it is) or is absent."""
    folder = Path(folder)
    if not folder.is_dir():
        return None
    files = list(folder.iterdir())
    if any(not f.is_file() or f.suffix not in STORE_SUFFIXES for f in files):
        return None
    used = sum(f.stat().st_blocks * 512 for f in files)
    for f in files:
        f.unlink()
    folder.rmdir()
    return used


class ReplayBuffer:
    def __init__(self, capacity: int, obs_dim: int, act_dim: int, image_shape: tuple[int, int, int],
                 gamma: float, seed: int = 0, reward_mode: str = "pbrs", folder: Path | None = None,
                 slack: int = 0):
        """reward_mode — what ``sample`` returns as reward:
        sparse: r; dense: the env's dense reward; pbrs: r + γΦ(s') − Φ(s) (VLM-PBRS);
        learned: r + v(s') where v is the stored learned value (RL-VLM-F: σ(r_ψ(I(s')))).

        folder — None: every array in RAM. A folder: the per-transition arrays are memory-mapped
        files in it, reopened (with everything ``commit`` last wrote) when the folder holds a store;
        ``slack`` extra slots (≥ the rows of one ``add``) keep every slot the last commit counts as
        live unwritten until the next commit, so a crash between commits loses nothing committed."""
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        if reward_mode not in REWARD_MODES:
            raise ValueError(f"reward_mode {reward_mode!r}; one of {', '.join(REWARD_MODES)}")
        self.reward_mode = reward_mode
        if len(image_shape) != 3 or image_shape[-1] != 3:
            raise ValueError(f"image_shape must be (H, W, 3) (0 × 0 × 3 when no images are kept), got {image_shape}")
        if folder is not None and slack < 1:
            raise ValueError("a disk-backed replay needs slack >= 1 slots (at least the rows of one add)")
        self.capacity, self.gamma = capacity, gamma
        self.image_shape = tuple(image_shape)
        self.folder = None if folder is None else Path(folder)
        self.slack = slack if folder is not None else 0
        self.slots = n = capacity + self.slack          # physical slots; insertion k lives in slot k % slots
        meta = self._read_meta()
        if meta is not None and not meta["durable"] and meta["boot"] != boot_id():
            # written by another boot (or machine) and never flushed: its newest slots may not be on the
            # disk. Start empty (the learner still resumes SAC from its checkpoint).
            log.warning("the replay in %s was committed in another boot and not flushed to the disk: starting "
                        "it empty", self.folder)
            (self.folder / META).unlink()
            meta = None
        self._maps: dict[str, np.memmap] = {}
        self.layout = {"capacity": capacity, "slots": n, "obs_dim": obs_dim, "act_dim": act_dim,
                       "image_shape": self.image_shape, "reward_mode": reward_mode}
        if meta is not None and meta["layout"] != self.layout:
            raise ValueError(f"the replay in {self.folder} was made for {meta['layout']}, this run's config wants "
                             f"{self.layout}: use the same settings, or remove that folder to start empty")
        if self.folder is not None and meta is None:
            problem = disk_problem(self.folder, n, obs_dim, act_dim, self.image_shape)
            if problem:
                raise ValueError(problem)
        # written once per insertion (memory-mapped when disk-backed)
        self.obs = self._array("obs", (n, obs_dim), np.float32)
        self.next_obs = self._array("next_obs", (n, obs_dim), np.float32)
        self.action = self._array("action", (n, act_dim), np.float32)
        self.reward = self._array("reward", (n,), np.float32)
        self.dense_reward = self._array("dense_reward", (n,), np.float32)
        self.terminated = self._array("terminated", (n,), bool)
        self.truncated = self._array("truncated", (n,), bool)
        self.next_image = self._array("next_image", (n, *image_shape), np.uint8)
        self.episode_id = self._array("episode_id", (n,), np.int64, fill=-1)
        # λσ(r_ψ(I(s'))): two arrays, the current version's and the spare a relabel writes
        self._phi = [self._array("phi-0", (n,), np.float32), self._array("phi-1", (n,), np.float32)]
        self._phi_index = 0
        # in RAM, rebuilt on reopen from the arrays above
        self.phi_first = np.zeros(n, np.float32)   # Φ(s) where prev == -1
        self.prev = np.full(n, -1, np.int64)
        self.succ = np.full(n, -1, np.int64)
        self._last_slot: dict[int, int] = {}             # episode id -> newest slot
        # The image of s of each episode's first live transition (its reset image, or the s' image of
        # its evicted predecessor) lives in the pool, one entry per episode: a fresh entry each time it
        # changes, and (disk-backed) a replaced entry is reused only after the next commit.
        self._pool_gen = self._pool_gen_committed = 0 if meta is None else meta["pool_gen"]
        self._pool = self._array(self._pool_name(self._pool_gen), (0 if meta is None else meta["pool_rows"], *image_shape),
                                 np.uint8)
        self._pool_phi = np.zeros(len(self._pool), np.float32)
        self._pool_of: dict[int, int] = {}               # episode id -> pool entry
        self._free: list[int] = list(range(len(self._pool)))
        self._freed: list[int] = []                      # replaced since the last commit
        self._episode_ids: dict[tuple[str, int], int] = {}   # open episodes of each stream
        self._next_episode_id = 0
        self.pos = 0
        self.size = 0
        self.inserted = 0
        self.version = 0          # potential version that the Φ arrays hold (0: Φ ≡ 0)
        self.relabels = 0
        self._job: _Relabel | None = None
        self._fn: PotentialFn | None = None
        self._on_truth = False    # Φ from each row's truth, not its image (``use_truth_potential``)
        self._rng = np.random.default_rng(seed)
        self.last_sampled = np.zeros(0, np.int64)   # the slots of the last sample
        self._committed = (0, 0)  # (insertions, current phi array) at the last commit
        self.extra: dict | None = None   # what the caller committed beside the buffer (None: a new store)
        if meta is not None:
            self._reopen(meta)

    @property
    def phi_raw(self) -> np.ndarray:
        return self._phi[self._phi_index]

    @property
    def next_episode_id(self) -> int:
        """Episode ids below it are taken (by transitions in the buffer or evicted from it)."""
        return self._next_episode_id

    @property
    def tail(self) -> int:
        """Slot of the oldest live transition."""
        return (self.pos - self.size) % self.slots

    def live_slots(self) -> np.ndarray:
        """The live slots, oldest first."""
        return (self.tail + np.arange(self.size)) % self.slots

    # ---------------------------------------------------------------- insertion
    def add(self, stream: str, rows: Transitions) -> None:
        """Append consecutive transitions of one stream (an actor incarnation); ``rows`` is a
        :class:`Transitions` or anything with its fields (a ``TransitionChunk``)."""
        obs, action, reward, next_obs = rows.obs, rows.action, rows.reward, rows.next_obs
        terminated, truncated, episode, episode_start = rows.terminated, rows.truncated, rows.episode, rows.episode_start
        next_image, start_images, dense_reward = rows.next_image, rows.start_images, rows.dense_reward
        n = len(obs)
        if self.folder is not None and self.inserted + n - self._committed[0] > self.slack:
            raise RuntimeError(f"{self.inserted - self._committed[0]} + {n} insertions since the last commit "
                               f"exceed the slack of {self.slack} slots: commit first")
        if self._on_truth:        # pbrs-truth: Φ of each state from its truth row
            if rows.next_truth is None or rows.start_truth is None:
                raise ValueError("a truth potential needs each row's next_truth and start_truth")
            phi_next = self._phi_of(self._fn, rows.next_truth, n)
            phi_start = self._phi_of(self._fn, rows.start_truth, len(start_images))
        else:
            phi_next = self._phi_of(self._fn, next_image, n)
            phi_start = self._phi_of(self._fn, start_images, len(start_images))
        job = self._job
        job_next = job_start = None
        if job is not None:
            job_next = job.fn(next_image)
            job_start = job.fn(start_images) if len(start_images) else np.zeros(0, np.float32)
        k = 0
        for i in range(n):
            j = self.pos
            if self.size == self.capacity:
                self._evict(self.tail)
            key = (stream, int(episode[i]))
            if episode_start[i] or key not in self._episode_ids:
                eid = self._episode_ids[key] = self._next_episode_id
                self._next_episode_id += 1
                if episode_start[i]:
                    self._pool_put(eid, start_images[k], phi_start[k], None if job is None else job_start[k])
                    k += 1
            eid = self._episode_ids[key]
            last = self._last_slot.get(eid, -1)
            self.prev[j], self.succ[j] = last, -1
            if last >= 0:
                self.succ[last] = j
            else:
                p = self._pool_of.get(eid)
                self.phi_first[j] = 0.0 if p is None else self._pool_phi[p]
            self._last_slot[eid] = j
            self.episode_id[j] = eid
            self.obs[j], self.action[j], self.reward[j], self.next_obs[j] = obs[i], action[i], reward[i], next_obs[i]
            self.terminated[j], self.truncated[j] = terminated[i], truncated[i]
            self.dense_reward[j] = dense_reward[i] if dense_reward is not None else 0.0
            self.next_image[j] = next_image[i]
            self.phi_raw[j] = phi_next[i]
            if job is not None:
                job.phi[j] = job_next[i]
            if terminated[i] or truncated[i]:
                self._episode_ids.pop(key, None)    # the stream's next row starts a new episode
            self.pos = (j + 1) % self.slots
            self.size = min(self.size + 1, self.capacity)
            self.inserted += 1

    def _evict(self, j: int) -> None:
        """Slot j (the oldest transition) leaves the buffer."""
        eid, s = int(self.episode_id[j]), int(self.succ[j])
        job, k = self._job, self.inserted - self.size           # k: slot j's insertion number
        # its Φ under a relabel in progress, if already computed (else the relabel's end computes it)
        job_phi = job.phi[j] if job is not None and (k < job.cursor or k >= job.end) else None
        if s >= 0:
            # the successor becomes the episode's first live transition: keep the image of its s
            self._pool_put(eid, self.next_image[j], self.phi_raw[j], job_phi)
            self.prev[s] = -1
            self.phi_first[s] = self.phi_raw[j]
        elif self._last_slot.get(eid) == j and not (self.terminated[j] or self.truncated[j]):
            # episode still running in its stream: the next row's s is this image
            self._pool_put(eid, self.next_image[j], self.phi_raw[j], job_phi)
            del self._last_slot[eid]
        else:
            p = self._pool_of.pop(eid, None)
            if p is not None:
                self._release(p)
            if self._last_slot.get(eid) == j:
                del self._last_slot[eid]

    # ---------------------------------------------------------------- the first-image pool
    def _pool_put(self, eid: int, image: np.ndarray, phi: float, job_phi: float | None) -> None:
        if not self._free:
            self._grow_pool()
        p = heapq.heappop(self._free)          # the lowest free entry: the pool's files stay compact
        self._pool[p] = image
        self._pool_phi[p] = phi
        if job_phi is not None:
            self._job.first[p] = float(job_phi)
        old = self._pool_of.get(eid)
        self._pool_of[eid] = p
        if old is not None:
            self._release(old)

    def _release(self, p: int) -> None:
        if self._job is not None:
            self._job.first.pop(p, None)
        if self.folder is None:
            heapq.heappush(self._free, p)
        else:
            self._freed.append(p)           # the last commit may still name it

    def _grow_pool(self) -> None:
        """Double the pool (disk-backed: into a new file; the old one stays until the next commit)."""
        old = self._pool
        rows = max(16, 2 * len(old))
        self._maps.pop(self._pool_name(self._pool_gen), None)
        self._pool_gen += 1
        self._pool = self._array(self._pool_name(self._pool_gen), (rows, *self.image_shape), np.uint8, new=True)
        self._pool[:len(old)] = old
        self._pool_phi = np.concatenate([self._pool_phi, np.zeros(rows - len(old), np.float32)])
        for p in range(len(old), rows):
            heapq.heappush(self._free, p)

    @staticmethod
    def _pool_name(gen: int) -> str:
        return f"first-images-{gen}"

    @staticmethod
    def _phi_of(fn: PotentialFn | None, images: np.ndarray, n: int) -> np.ndarray:
        if fn is None or n == 0:
            return np.zeros(n, np.float32)
        return np.asarray(fn(images), np.float32)

    def use_truth_potential(self, fn: PotentialFn) -> None:
        """``pbrs-truth``: Φ of every state is ``fn`` of its truth row (common/algo/pbrs.py ``TruthPotential``),
        fixed for the whole run — version 1 from the first transition on, never relabelled. A reopened
        store made under it (version 1) takes ``fn`` back for the transitions still to come."""
        if self._job is not None or self.version not in (0, 1) or (self.version == 0 and self.inserted):
            raise ValueError(f"a truth potential fixes Φ from the first transition on; this replay already holds "
                             f"{self.inserted} insertions under potential v{self.version}")
        self._fn, self.version, self._on_truth = fn, 1, True

    # ---------------------------------------------------------------- relabel
    def begin_relabel(self, version: int, fn: PotentialFn) -> None:
        """Start recomputing Φ for every stored transition under potential ``version``, into the spare Φ array.

        A newer version replaces a relabel still in progress."""
        if self._on_truth:
            raise ValueError("this replay's Φ is the fixed truth potential: it is never relabelled")
        spare = 1 - self._phi_index
        if self.folder is not None and self._committed[1] == spare:
            raise RuntimeError("the last commit still names the spare Φ array: commit after a relabel completes")
        self._job = _Relabel(version, fn, self._phi[spare], cursor=self.inserted - self.size, end=self.inserted)

    @property
    def relabel_pending(self) -> bool:
        return self._job is not None

    def relabel_step(self, max_images: int) -> bool:
        """Recompute Φ for up to ``max_images`` more transitions, oldest first; True when the relabel completed.

        Slices are cut by insertion number, so a buffer of any slot count relabels in the same batches."""
        job = self._job
        if job is None:
            return False
        lo = max(job.cursor, self.inserted - self.size)      # evicted meanwhile: skipped
        hi = min(lo + max_images, job.end)
        if hi > lo:
            a, b = lo % self.slots, (hi - 1) % self.slots + 1
            if a < b:
                job.phi[a:b] = job.fn(self.next_image[a:b])
            else:                                            # the slice wraps past the last slot
                idx = np.arange(lo, hi) % self.slots
                job.phi[idx] = job.fn(self.next_image[idx])
        job.cursor = max(hi, lo)
        if job.cursor < job.end:
            return False
        # first images not computed under the new version yet (in episode order: same batches everywhere),
        # in slices as well: what is left of this call's max_images, the rest on the next calls
        missing = [p for _, p in sorted(self._pool_of.items()) if p not in job.first]
        budget = max_images - (hi - lo)
        if missing:
            if budget <= 0:
                return False
            take = missing[:budget]
            job.first.update(zip(take, map(float, job.fn(self._pool[np.asarray(take)]))))
            if len(missing) > budget:
                return False
        for p in self._pool_of.values():
            self._pool_phi[p] = job.first[p]
        self._phi_index = 1 - self._phi_index                # job.phi is now the current array
        live = self.live_slots()
        firsts = live[self.prev[live] < 0]
        self.phi_first[firsts] = self._first_phi_of(firsts)
        self._fn, self.version, self._job = job.fn, job.version, None
        self.relabels += 1
        return True

    def _first_phi_of(self, slots: np.ndarray) -> np.ndarray:
        refs = [self._pool_of.get(int(e), -1) for e in self.episode_id[slots]]
        return np.array([self._pool_phi[p] if p >= 0 else 0.0 for p in refs], np.float32)

    def restore_potential(self, version: int, fn: PotentialFn) -> None:
        """After a reopen: the potential the stored Φ were computed with, for the transitions still to come."""
        if version != self.version:
            raise ValueError(f"the store holds Φ of potential v{self.version}, not v{version}")
        self._fn = fn

    # ---------------------------------------------------------------- sampling
    def potentials(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Φ(s), Φ(s')) for slots ``idx``; Φ(s') = 0 at terminal states (Eq. 5)."""
        prev = self.prev[idx]
        phi_raw = self.phi_raw
        phi_s = np.where(prev >= 0, phi_raw[np.maximum(prev, 0)], self.phi_first[idx])
        phi_next = np.where(self.terminated[idx], 0.0, phi_raw[idx]).astype(np.float32)
        return phi_s.astype(np.float32), phi_next

    def sample(self, batch_size: int) -> Batch:
        if self.size == 0:
            raise ValueError("cannot sample from an empty buffer")
        # uniform over the live transitions, drawn by age, so every slot count samples the same ones
        idx = (self.tail + self._rng.integers(0, self.size, batch_size)) % self.slots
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
        self.last_sampled = idx
        return Batch(self.obs[idx], self.action[idx], train.astype(np.float32), self.next_obs[idx],
                     self.terminated[idx].astype(np.float32), r)

    def nbytes(self) -> int:
        arrays = (self.obs, self.next_obs, self.action, self.reward, self.dense_reward, self.terminated, self.truncated,
                  self.next_image, *self._phi, self.phi_first, self.prev, self.succ, self.episode_id, self._pool)
        return sum(a.nbytes for a in arrays)

    # ---------------------------------------------------------------- the store on disk
    def _array(self, name: str, shape: tuple[int, ...], dtype, fill=0, new: bool = False) -> np.ndarray:
        size = int(np.prod(shape)) * np.dtype(dtype).itemsize
        if self.folder is None or size == 0:
            return np.full(shape, fill, dtype) if fill else np.zeros(shape, dtype)
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / f"{name}.npy"
        reopen = not new and (self.folder / META).exists()
        if reopen and not path.exists():
            raise ValueError(f"the replay in {self.folder} has no {path.name}: remove that folder to start empty")
        if reopen:
            mm = np.lib.format.open_memmap(path, mode="r+")
            if mm.shape != shape or mm.dtype != np.dtype(dtype):
                raise ValueError(f"{path}: {mm.dtype}{mm.shape}, expected {np.dtype(dtype)}{shape}")
        else:                  # a sparse file: the disk holds only what was written
            mm = np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=shape)
            if fill:
                mm[:] = fill
        self._maps[name] = mm
        return mm.view(np.ndarray)            # plain ndarray over the mapping: no memmap overhead per index

    def _read_meta(self) -> dict | None:
        if self.folder is None or not (self.folder / META).exists():
            return None
        def read(path: Path) -> dict:
            with open(path, "rb") as f:
                return pickle.load(f)
        return read_checked(self.folder / META, read, "the replay's commit")

    def commit(self, extra: dict, durable: bool = False) -> None:
        """Write the buffer's bookkeeping (and the caller's ``extra``) atomically beside the arrays.

        After a crash the buffer reopens exactly as of the last commit: slots and pool entries written
        since are not counted (their contents may be anything). ``durable``: also flush the mappings
        and fsync, so that even a machine crash keeps this commit (a killed process never needs it). A
        commit that was not is reopened only in the boot that wrote it: after a machine crash the
        buffer starts empty."""
        if self.folder is None:
            return
        if durable:
            for mm in self._maps.values():
                mm.flush()
        eids = np.fromiter(self._pool_of.keys(), np.int64, len(self._pool_of))
        refs = np.fromiter(self._pool_of.values(), np.int64, len(self._pool_of))
        meta = {"layout": self.layout, "pos": self.pos, "size": self.size, "inserted": self.inserted,
                "version": self.version, "relabels": self.relabels, "phi_index": self._phi_index,
                "next_episode_id": self._next_episode_id, "episode_ids": dict(self._episode_ids),
                "pool_gen": self._pool_gen, "pool_rows": len(self._pool), "pool_eids": eids, "pool_refs": refs,
                "pool_phi": self._pool_phi[refs], "rng": self._rng.bit_generator.state, "extra": extra,
                "durable": durable, "boot": boot_id()}
        write_atomic(self.folder / META, lambda f: pickle.dump(meta, f, protocol=pickle.HIGHEST_PROTOCOL),
                     durable=durable)
        for p in self._freed:
            heapq.heappush(self._free, p)
        self._freed.clear()
        self._committed = (self.inserted, self._phi_index)
        if self._pool_gen != self._pool_gen_committed:
            self._remove_stale_pools()

    def needs_commit(self, rows: int) -> bool:
        """Whether ``rows`` more insertions need a commit first (disk-backed: at most ``slack`` between commits)."""
        return self.folder is not None and self.inserted + rows - self._committed[0] > self.slack

    def _remove_stale_pools(self) -> None:
        self._pool_gen_committed = self._pool_gen
        for f in self.folder.glob("first-images-*.npy"):
            if f.name != f"{self._pool_name(self._pool_gen)}.npy":
                f.unlink(missing_ok=True)

    def _reopen(self, meta: dict) -> None:
        """The state of the last commit; links, last slots and Φ(s) of first transitions rebuilt from it."""
        self.pos, self.size, self.inserted = meta["pos"], meta["size"], meta["inserted"]
        self.version, self.relabels, self._phi_index = meta["version"], meta["relabels"], meta["phi_index"]
        self._next_episode_id, self._episode_ids = meta["next_episode_id"], dict(meta["episode_ids"])
        self._pool_of = dict(zip(meta["pool_eids"].tolist(), meta["pool_refs"].tolist()))
        self._pool_phi = np.zeros(len(self._pool), np.float32)
        self._pool_phi[meta["pool_refs"]] = meta["pool_phi"]
        used = set(self._pool_of.values())
        self._free = [p for p in range(len(self._pool)) if p not in used]
        heapq.heapify(self._free)
        self._rng.bit_generator.state = meta["rng"]
        self.extra = meta["extra"]
        # prev/succ: consecutive live slots of one episode, in insertion order
        live = self.live_slots()
        eids = self.episode_id[live]
        order = np.argsort(eids, kind="stable")
        slots, e = live[order], eids[order]
        same = e[1:] == e[:-1]
        self.prev[slots[1:][same]] = slots[:-1][same]
        self.succ[slots[:-1][same]] = slots[1:][same]
        lasts = live[self.succ[live] < 0]
        self._last_slot = dict(zip(self.episode_id[lasts].tolist(), lasts.tolist()))
        firsts = live[self.prev[live] < 0]
        self.phi_first[firsts] = self._first_phi_of(firsts)
        self._committed = (self.inserted, self._phi_index)
        self._remove_stale_pools()

    def close(self) -> None:
        """Flush the mappings and let them go (the store stays as of the last commit)."""
        for mm in self._maps.values():
            mm.flush()
        self._maps.clear()
