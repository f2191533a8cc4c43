"""Potential trainer: image reservoir 𝓘, preference queries, r_ψ training, versioned weights.

Algorithm 1, lines 9–17: at the end of the initial exploration and then every K env steps
(common/schedule.py; the clock is the learner's Credit, so a restarted trainer keeps it), sample M
image pairs (σ⁰, σ¹) uniformly from 𝓘, ask the labeler for y, store (σ⁰, σ¹, y) in 𝓓
(persisted in the run folder before anything else happens), train r_ψ for 𝒩_r minibatches
with the Bradley–Terry cross-entropy (Eq. 3; or MAE, Eq. 4), and publish the new weights.
Querying stops at the budget N. A label round is retried until answered: no label is lost.
A restarted trainer reloads 𝓓 and r_ψ from the run folder. The label request waits on a worker
thread, so the loop keeps filling 𝓘 while a slow VLM answers; under ``sync`` the learner holds
collection at the round's env step meanwhile (services/learner.py).
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
import uuid
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from common import keys
from common.config import Config
from common.envs import task_spec
from common.messages import Credit, LabelReply, LabelRequest, TransitionChunk, Weights
from common.preference import LOSSES, build_preference_model, loss_scores, preference_accuracy
from common.runtime import fault_point, save_atomic, service_main
from common.schedule import first_round, round_step
from common.transport import Bus, FirstDelivery

log = logging.getLogger("potential_trainer")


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
            answers: list[str], parsed: list[bool]) -> None:
        tmp = self.folder / f".round-{self.rounds:06d}.tmp.npz"
        np.savez(tmp, images0=i0, images1=i1, labels=y, truth0=t0, truth1=t1, answers=np.asarray(answers, dtype=str),
                 parsed=np.asarray(parsed or [True] * len(y), bool))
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


class PotentialTrainer:
    def __init__(self, cfg: Config, bus: Bus):
        self.cfg, self.bus = cfg, bus
        p = cfg.potential
        size = cfg.env.image_size
        self.device = cfg.resolved_device()
        self.model = build_preference_model(size, p.kernels, p.channels, p.strides, p.model, p.head).to(self.device)   # r_ψ
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=p.lr)
        self.loss_fn = LOSSES[p.loss]
        self.reservoir = Reservoir(p.reservoir_size, (size, size, 3), cfg.run.seed + 17)
        self.rng = np.random.default_rng(cfg.run.seed + 29)
        run_dir = cfg.run_dir()
        self.dataset = PreferenceDataset(run_dir / "preferences")
        self.ckpt = run_dir / "checkpoints" / "potential.pt"
        self.version = 0
        self.weights: Weights | None = None
        self.env_steps = 0              # the run's clock: env steps the learner has taken (its Credit)
        self.delivery = FirstDelivery()
        self.sync = p.schedule == "sync"
        self.next_round_at = first_round(cfg.sac.initial_exploration_steps, p.label_every_steps)   # async only
        self.goal = task_spec(cfg.env.task).goal
        self.stats: dict[str, float] = {}
        if self.ckpt.exists():
            state = torch.load(self.ckpt, map_location=self.device, weights_only=False)
            self.model.load_state_dict(state["model"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.version, self.next_round_at = state["version"], state["next_round_at"]
            self._make_weights()
            log.info("resumed r_ψ v%d with %d labelled pairs", self.version, self.dataset.count)

    def ingest(self, chunk: TransitionChunk) -> None:
        if chunk.next_image.shape[1:] != self.reservoir.images.shape[1:]:
            self.bus.reject(chunk.stream, f"image shape {chunk.next_image.shape[1:]}, this run uses "
                                    f"{self.reservoir.images.shape[1:]}")
            return
        if not self.delivery.is_new(chunk):
            return
        self.reservoir.offer(chunk.start_images, chunk.start_truth)     # 𝓘 ← 𝓘 ∪ {I}
        self.reservoir.offer(chunk.next_image, chunk.next_truth)

    def on_credit(self, credit: Credit) -> None:
        self.env_steps = max(self.env_steps, credit.env_steps)

    def round_at(self) -> int:
        """The env step the next label round is due at (sync: b_n of Algorithm 1; async: K after the last)."""
        p = self.cfg.potential
        if self.sync:
            return round_step(self.version, self.cfg.sac.initial_exploration_steps, p.label_every_steps)
        return self.next_round_at

    def due(self) -> bool:
        return (self.round_at() <= self.env_steps < self.cfg.run.steps     # a round at b_n < T only
                and self.reservoir.size >= 2 and self.dataset.count < self.cfg.potential.query_budget)

    def make_request(self) -> LabelRequest:
        """M pairs (σ⁰, σ¹) sampled uniformly from 𝓘, copied out of the reservoir (which goes on filling)."""
        p = self.cfg.potential
        m = min(p.queries_per_round, p.query_budget - self.dataset.count)
        i, j = self.reservoir.sample_pairs(m)
        r = self.reservoir
        return LabelRequest(run=self.cfg.run.name, request_id=uuid.uuid4().hex, task=self.cfg.env.task,
                            goal=self.goal, images0=r.images[i], images1=r.images[j],
                            truth0=r.truth[i], truth1=r.truth[j])

    def query_labels(self, request: LabelRequest, stop: threading.Event) -> LabelReply | None:
        """Ask the labeler for the request's labels; retry (same pairs) until answered or stopping.
        Runs on a worker thread: the service loop keeps taking chunks meanwhile."""
        m = len(request.images0)
        key = keys.labeler_queries(self.cfg.labeler.name)
        delay = 0.5
        while not self.bus.should_stop(stop):
            reply = self.bus.request(key, request, LabelReply, self.cfg.labeler.timeout_s)
            if reply is not None and reply.request_id == request.request_id and len(reply.labels) == m:
                return reply
            if reply is not None:
                self.bus.reject(key, f"label reply for {reply.request_id} with {len(reply.labels)} labels, "
                                     f"expected {request.request_id} with {m}")
            log.warning("no labels from %s yet; retrying in %.1fs", key, delay)
            stop.wait(delay)
            delay = min(delay * 2, 10.0)
        return None

    def train(self) -> None:
        """𝒩_r minibatch steps on 𝓓 (Eq. 3 or 4); −1 labels are excluded by the loss."""
        i0, i1, y = self.dataset.arrays()
        valid = np.flatnonzero(y >= 0)
        if len(valid) == 0:
            return
        p = self.cfg.potential
        self.model.train()
        losses, accs = [], []
        for _ in range(p.updates_per_round):
            idx = self.rng.choice(valid, size=min(p.batch_size, len(valid)), replace=len(valid) < p.batch_size)
            x0 = torch.from_numpy(i0[idx]).to(self.device)
            x1 = torch.from_numpy(i1[idx]).to(self.device)
            labels = torch.from_numpy(y[idx].astype(np.int64)).to(self.device)
            s0, s1 = self.model(x0), self.model(x1)     # r_ψ(σ⁰), r_ψ(σ¹)
            loss = self.loss_fn(loss_scores(self.model, s0), loss_scores(self.model, s1), labels)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            losses.append(loss.detach())
            accs.append(preference_accuracy(s0.detach(), s1.detach(), labels))
        self.model.eval()
        self.stats["potential/loss"] = float(torch.stack(losses).mean())
        self.stats["potential/train_accuracy"] = float(np.nanmean(accs))

    def _make_weights(self) -> None:
        self.weights = Weights(kind="potential", version=self.version, env_steps=self.env_steps,
                               incarnation=self.bus.incarnation,
                               tensors={k: v.detach().cpu().numpy() for k, v in self.model.state_dict().items()},
                               meta={"labels": self.dataset.count, "image_size": self.cfg.env.image_size})

    def publish(self) -> None:
        self.version += 1
        self._make_weights()
        save_atomic({"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                     "version": self.version, "next_round_at": self.next_round_at}, self.ckpt)
        self.bus.publish(keys.potential(self.cfg.run.name), self.weights)


def main(cfg: Config, args: argparse.Namespace, stop: threading.Event) -> None:
    torch.set_num_threads(cfg.potential.torch_threads)
    run = cfg.run.name
    bus = Bus(cfg.zenoh, run, "potential_trainer", **cfg.bus_options())
    trainer = PotentialTrainer(cfg, bus)
    # bounded: a full queue drops the chunk, counted (𝓘 is a uniform sample anyway; the clock is the learner's)
    chunks = bus.subscribe_queue(keys.all_transitions(run), TransitionChunk, maxsize=64)
    bus.subscribe(keys.credit(run), Credit, trainer.on_credit)
    bus.serve_latest(keys.potential(run), lambda: trainer.weights)
    label_counts = {0: 0, 1: 0, -1: 0, "none": 0}   # "none": the answer held no label
    t_report = time.monotonic()
    log.info("potential trainer: K=%d, M=%d, N=%d, reservoir %d, labeler %r, %s schedule",
             cfg.potential.label_every_steps, cfg.potential.queries_per_round, cfg.potential.query_budget,
             cfg.potential.reservoir_size, cfg.labeler.name, cfg.potential.schedule)
    asking = ThreadPoolExecutor(1, thread_name_prefix="label-round")
    pending: tuple[Future, LabelRequest, float, int] | None = None    # the round waiting for its labels

    def report() -> None:
        bus.metrics(trainer.env_steps, {
            "labels/count": float(trainer.dataset.count), "potential/version": float(trainer.version),
            "labels/image1": float(label_counts[0]), "labels/image2": float(label_counts[1]),
            "labels/no_preference": float(label_counts[-1]), "labels/no_label": float(label_counts["none"]),
            "potential/reservoir": float(trainer.reservoir.size), "potential/images_seen": float(trainer.reservoir.seen),
            "potential/dropped_chunks": float(bus.dropped), "labels/round_pending": float(pending is not None),
            **trainer.stats})

    try:
        while not bus.should_stop(stop):
            fault_point("potential_trainer", "loop")
            try:
                trainer.ingest(chunks.get(timeout=0.1))       # 𝓘 keeps filling while a round waits
                while True:
                    trainer.ingest(chunks.get_nowait())
            except queue.Empty:
                pass
            if pending is None and trainer.due():
                request = trainer.make_request()
                pending = (asking.submit(trainer.query_labels, request, stop), request, time.monotonic(),
                           trainer.env_steps)
                bus.metrics(trainer.env_steps, {"labels/round_started": float(trainer.version)})
            if pending is not None and pending[0].done():
                future, request, t0, at = pending
                pending = None
                reply = future.result()          # a failure in the round is the service's failure
                if reply is None:
                    break
                trainer.dataset.add(request.images0, request.images1, np.asarray(reply.labels, np.int8),
                                    request.truth0, request.truth1, reply.answers, reply.parsed)
                for y, ok in zip(reply.labels, reply.parsed or [True] * len(reply.labels)):
                    label_counts[y if ok else "none"] += 1
                t1 = time.monotonic()
                trainer.train()
                trainer.next_round_at = trainer.env_steps + cfg.potential.label_every_steps
                trainer.publish()
                bus.metrics(at, {"labels/round_env_step": float(at), "labels/round_wait_s": t1 - t0,
                                 "potential/train_s": time.monotonic() - t1})
                log.info("potential v%d at env step %d: %d labels, loss %.3f, train acc %.2f (label %.2fs, "
                         "train %.2fs)", trainer.version, at, trainer.dataset.count,
                         trainer.stats.get("potential/loss", float("nan")),
                         trainer.stats.get("potential/train_accuracy", float("nan")), t1 - t0, time.monotonic() - t1)
                t_report = 0.0   # report now
            now = time.monotonic()
            if now - t_report >= 5.0:
                report()
                t_report = now
    finally:
        asking.shutdown(wait=False, cancel_futures=True)
        report()
        bus.close()


if __name__ == "__main__":
    service_main("potential_trainer", main)
