"""Learner: replay buffer 𝓑, SAC on the shaped reward, full-buffer Φ relabel, policy broadcast.

Algorithm 2, lines 7–10, with Algorithm 1's relabel step:
  - every transition chunk goes into 𝓑 with Φ(s), Φ(s') under the newest potential;
  - 𝒩_π = updates_per_step gradient updates per env step, on R' = r + γΦ(s') − Φ(s) (Eq. 1, 2),
    Φ = λσ(r_ψ), Φ = 0 at terminal states (Eq. 5);
  - a new potential version → Φ recomputed for every stored transition, in slices between updates;
  - a chunk is acknowledged (Credit) once its updates are done, which holds the actors back.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from collections import deque

import numpy as np
import torch

from common import keys
from common.config import Config
from common.envs import action_dim, observation_dim
from common.messages import Credit, TransitionChunk, Weights
from common.preference import Potential, build_preference_model
from common.replay import ReplayBuffer
from common.runtime import fault_point, save_atomic, service_main
from common.sac import SAC
from common.schedule import max_rounds, round_step
from common.transport import Bus, FirstDelivery, LatestWeights, SeqSet, weights_template

log = logging.getLogger("learner")


def _env_dims(cfg: Config) -> tuple[int, int, np.ndarray, np.ndarray]:
    """State and action dimensions from the task alone (actions are in [-1, 1] for every task)."""
    act = action_dim(cfg.env.task)
    return observation_dim(cfg.env.task, cfg.env.observation), act, -np.ones(act, np.float32), np.ones(act, np.float32)


REWARD_MODE = {"sparse": "sparse", "dense": "dense", "vlm-pbrs": "pbrs", "rl-vlm-f": "learned"}


def preference_model(cfg: Config) -> torch.nn.Module:
    """r_ψ as this run's config builds it (untrained)."""
    p = cfg.potential
    return build_preference_model(cfg.env.image_size, p.kernels, p.channels, p.strides, p.model, p.head)


def potential_from_weights(w: Weights, cfg: Config, device: str) -> Potential:
    """VLM-PBRS: Φ = λσ(r_ψ) (Eq. 5); RL-VLM-F: the learned reward σ(r_ψ) itself."""
    model = preference_model(cfg)
    model.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in w.tensors.items()})
    return Potential(model, cfg.potential.lam if cfg.run.method == "vlm-pbrs" else 1.0, device)


class Learner:
    def __init__(self, cfg: Config, bus: Bus):
        self.cfg, self.bus = cfg, bus
        s = cfg.sac
        self.device = cfg.resolved_device()
        obs_dim, act_dim, low, high = _env_dims(cfg)
        size = cfg.env.image_size if cfg.uses_labels else 0      # sparse/dense keep no images
        self.buffer = ReplayBuffer(s.replay_capacity, obs_dim, act_dim, (size, size, 3), s.gamma, cfg.run.seed,
                                   reward_mode=REWARD_MODE[cfg.run.method])
        self.sac = SAC(obs_dim, act_dim, low, high, hidden=s.hidden, layers=s.layers, actor_lr=s.actor_lr,
                       critic_lr=s.critic_lr, alpha_lr=s.alpha_lr, init_temperature=s.init_temperature,
                       gamma=s.gamma, tau=s.tau, target_update_every=s.target_update_every,
                       device=self.device, seed=cfg.run.seed)
        self.env_steps = 0
        self.updates_owed = 0.0                       # 𝒩_π accrued by env steps, not yet done
        self.policy_version = 0
        self.policy_msg: Weights | None = None
        self.delivery = FirstDelivery()
        self.over_budget = 0                          # env steps that arrived after run.steps: dropped
        self.sync = cfg.uses_labels and cfg.potential.schedule == "sync"
        self.max_rounds = max_rounds(cfg.potential.query_budget, cfg.potential.queries_per_round)
        self.held: deque[TransitionChunk] = deque()   # chunks past the gate, in arrival order (sync)
        self.held_since = 0.0
        self.gate_wait_s = 0.0                        # time collection stood at a gate, waiting for Φ
        self.acked: dict[str, int] = {}
        # (stream, seq, sender's first unacked, updates needed before ack)
        self.pending: deque[tuple[str, int, int, int]] = deque()
        self.trained: dict[str, SeqSet] = {}          # per stream: chunks trained on; acks are its contiguous prefix
        self.relabel_started = 0.0
        self.ckpt = cfg.run_dir() / "checkpoints" / "learner.pt"
        self._restore()

    # ------------------------------------------------------------------ state
    def _restore(self) -> None:
        if not self.ckpt.exists():
            return
        state = torch.load(self.ckpt, map_location=self.device, weights_only=False)
        self.sac.load_state_dict(state["sac"])
        self.env_steps, self.policy_version = state["env_steps"], state["policy_version"]
        log.info("resumed from %s: %d env steps, %d updates, policy v%d (replay starts empty)",
                 self.ckpt, self.env_steps, self.sac.updates, self.policy_version)
        self.publish_policy()

    def checkpoint(self) -> None:
        save_atomic({"sac": self.sac.state_dict(), "env_steps": self.env_steps,
                     "policy_version": self.policy_version}, self.ckpt)

    # ------------------------------------------------------------------ inputs
    def ingest(self, chunk: TransitionChunk) -> None:
        stream = chunk.stream
        b = self.buffer
        if (chunk.next_image.shape[1:] != b.image_shape or chunk.obs.shape[1] != b.obs.shape[1]
                or chunk.action.shape[1] != b.action.shape[1]):
            self.bus.reject(stream, f"chunk shapes obs {chunk.obs.shape[1:]}, action {chunk.action.shape[1:]}, "
                                    f"image {chunk.next_image.shape[1:]} do not match this run's "
                                    f"{b.obs.shape[1:]}, {b.action.shape[1:]}, {b.image_shape}")
            return
        if not self.delivery.is_new(chunk):
            return                      # a re-send we already have: the next Credit acknowledges it again
        if self.held:                   # behind a gate: keep the arrival order
            self._hold(chunk)
            return
        rest = self._take(chunk)
        if rest is not None:
            self._hold(rest)

    def gate(self) -> int | None:
        """Sync schedule (Algorithm 1): the env step b_v that collection may not pass until potential
        version v + 1 is relabelled over the whole buffer (v = the version relabelled so far)."""
        if not self.sync or self.buffer.version >= self.max_rounds:
            return None
        return round_step(self.buffer.version, self.cfg.sac.initial_exploration_steps,
                          self.cfg.potential.label_every_steps)

    def _take(self, chunk: TransitionChunk) -> TransitionChunk | None:
        """Put as much of ``chunk`` into 𝓑 as the budget and the gate allow; return the rest to hold."""
        budget, gate = self.cfg.run.steps, self.gate()
        room = min(budget, gate if gate is not None else budget) - self.env_steps
        if self.env_steps >= budget:    # past the budget: never trained on, never acknowledged (actors wait)
            self.over_budget += chunk.steps
            return None
        if room <= 0:
            return chunk
        head = chunk.rows(0, room)      # the budget holds even with no launcher to stop the run
        self.buffer.add(chunk.stream, head.obs, head.action, head.reward, head.next_obs, head.terminated,
                        head.truncated, head.episode, head.episode_start, head.next_image, head.start_images,
                        head.dense_reward)
        n = head.steps
        learning_from = self.cfg.sac.initial_exploration_steps
        learning_steps = max(0, self.env_steps + n - max(learning_from, self.env_steps))
        self.env_steps += n
        self.updates_owed += learning_steps * self.cfg.sac.updates_per_step
        if head is not chunk and self.env_steps < budget:
            return chunk.rows(room)     # the rest waits at the gate; the chunk is acknowledged once it is in
        if head is not chunk:
            self.over_budget += chunk.steps - n
        self.pending.append((chunk.stream, chunk.seq, chunk.first_unacked, self.sac.updates + int(self.updates_owed)))
        return None

    def _hold(self, chunk: TransitionChunk) -> None:
        if not self.held:
            self.held_since = time.monotonic()
        self.held.append(chunk)

    def release(self) -> None:
        """Take held chunks, in arrival order, as far as the (new) gate allows."""
        while self.held:
            rest = self._take(self.held.popleft())
            if rest is not None:
                self.held.appendleft(rest)
                return
        self.gate_wait_s += time.monotonic() - self.held_since

    def on_potential(self, w: Weights) -> None:
        fn = potential_from_weights(w, self.cfg, self.device)
        self.buffer.begin_relabel(w.version, fn)
        self.relabel_started = time.monotonic()
        log.info("potential v%d received: recomputing Φ over %d stored transitions", w.version, self.buffer.size)

    # ------------------------------------------------------------------ work
    def can_update(self) -> bool:
        return self.updates_owed >= 1 and self.buffer.size >= self.cfg.sac.batch_size

    def update(self) -> dict[str, float]:
        b = self.buffer.sample(self.cfg.sac.batch_size)
        t = lambda a: torch.from_numpy(a).to(self.device, non_blocking=True)  # noqa: E731
        info = self.sac.update(t(b.obs), t(b.action), t(b.reward), t(b.next_obs), t(b.terminated))
        self.updates_owed -= 1
        if self.policy_version == 0 or self.sac.updates % self.cfg.sac.policy_publish_every == 0:
            self.publish_policy()
        return info

    def relabel_slice(self) -> None:
        if self.buffer.relabel_step(self.cfg.sac.relabel_batch):
            took = time.monotonic() - self.relabel_started
            # one metrics message per relabel, so every version's relabel is on record
            self.bus.metrics(self.env_steps, {"potential/relabelled_version": float(self.buffer.version),
                                              "potential/relabel_s": took,
                                              "potential/relabelled": float(self.buffer.size)})
            log.info("relabelled %d transitions with potential v%d in %.2fs",
                     self.buffer.size, self.buffer.version, took)
            if self.held:
                self.release()        # Algorithm 1: collection goes on once the buffer is relabelled

    def acknowledge(self) -> bool:
        changed = False
        while self.pending and (self.pending[0][3] <= self.sac.updates or not self.can_update()):
            stream, seq, floor, _ = self.pending.popleft()
            trained = self.trained.setdefault(stream, SeqSet())
            trained.add(seq, floor)
            self.acked[stream] = trained.low      # cumulative: every chunk up to it is trained on
            changed = True
        return changed

    def report(self, info: dict[str, float], updates_per_s: float) -> None:
        values = {"learner/updates": float(self.sac.updates), "learner/updates_per_s": updates_per_s,
                  "learner/env_steps": float(self.env_steps), "replay/size": float(self.buffer.size),
                  "potential/version": float(self.buffer.version), "learner/relabels": float(self.buffer.relabels),
                  "learner/policy_version": float(self.policy_version),
                  "learner/duplicate_chunks": float(self.delivery.duplicates),
                  "learner/steps_over_budget": float(self.over_budget),
                  "learner/gate_wait_s": self.gate_wait_s + (time.monotonic() - self.held_since if self.held else 0.0),
                  "learner/held_chunks": float(len(self.held)), "learner/dropped_chunks": float(self.bus.dropped)}
        values.update({f"sac/{k}": float(v) for k, v in info.items()})
        self.bus.metrics(self.env_steps, {k: v for k, v in values.items() if v == v})   # NaN: not measured

    def publish_credit(self) -> None:
        self.bus.publish(keys.credit(self.cfg.run.name),
                         Credit(acked=dict(self.acked), env_steps=self.env_steps, updates=self.sac.updates))

    def publish_policy(self) -> None:
        self.policy_version += 1
        self.policy_msg = Weights(kind="policy", version=self.policy_version, env_steps=self.env_steps,
                                  incarnation=self.bus.incarnation,
                                  tensors={k: v.numpy() for k, v in self.sac.policy_state_dict().items()},
                                  meta={"updates": self.sac.updates})
        self.bus.publish(keys.policy(self.cfg.run.name), self.policy_msg)
        if self.policy_version == 1:
            self.checkpoint()   # a restart must never reuse version numbers receivers already hold


def main(cfg: Config, args: argparse.Namespace, stop: threading.Event) -> None:
    torch.set_num_threads(cfg.sac.torch_threads)
    run = cfg.run.name
    bus = Bus(cfg.zenoh, run, "learner", **cfg.bus_options())
    learner = Learner(cfg, bus)
    # bounded: actors have at most max_unacked_chunks in flight each (a chunk dropped here is not
    # acknowledged, so it comes again)
    chunks = bus.subscribe_queue(keys.all_transitions(run), TransitionChunk,
                                 maxsize=4 * cfg.actors.count * cfg.actors.max_unacked_chunks + 16)
    potential = (LatestWeights(bus, keys.potential(run), "potential", weights_template(preference_model(cfg).state_dict()))
                 if cfg.uses_labels else None)
    bus.serve_latest(keys.policy(run), lambda: learner.policy_msg)
    if potential is not None:
        potential.fetch()
    t_report, updates_report = time.monotonic(), learner.sac.updates
    next_ckpt = learner.env_steps + cfg.run.checkpoint_every_steps
    info: dict[str, float] = {}
    log.info("learner (%s) on %s: replay %d × %dpx, batch %d, %.2f updates per env step", cfg.run.method,
             learner.device, cfg.sac.replay_capacity, learner.buffer.image_shape[0], cfg.sac.batch_size,
             cfg.sac.updates_per_step)
    try:
        while not bus.should_stop(stop):
            fault_point("learner", "loop")
            w = potential.take_new() if potential is not None else None
            if w is not None:
                learner.on_potential(w)
            # take every chunk that has arrived; wait briefly only when there is nothing to do
            idle = not learner.can_update() and not learner.buffer.relabel_pending
            try:
                learner.ingest(chunks.get(timeout=0.05) if idle else chunks.get_nowait())
                while True:
                    learner.ingest(chunks.get_nowait())
            except queue.Empty:
                pass
            if learner.buffer.relabel_pending:
                learner.relabel_slice()
            if learner.can_update():
                info = learner.update()
            if learner.acknowledge() or idle:
                learner.publish_credit()
            now = time.monotonic()
            if now - t_report >= 5.0:
                learner.report(info, (learner.sac.updates - updates_report) / (now - t_report))
                t_report, updates_report = now, learner.sac.updates
            if learner.env_steps >= next_ckpt:
                learner.checkpoint()
                next_ckpt += cfg.run.checkpoint_every_steps
    finally:
        learner.report(info, float("nan"))   # final figures, so the summary sees the last updates
        if learner.env_steps:
            learner.checkpoint()
        log.info("stopping: %d env steps, %d updates, %d relabels", learner.env_steps,
                 learner.sac.updates, learner.buffer.relabels)
        bus.close()


if __name__ == "__main__":
    service_main("learner", main)
