"""The learner's logic: replay buffer 𝓑, SAC on the shaped reward, Φ relabel, credit, policy cadence.

Algorithm 2, lines 7–10, with Algorithm 1's relabel step:
  - every transition chunk goes into 𝓑 with Φ(s), Φ(s') under the newest potential;
  - 𝒩_π = updates_per_step gradient updates per env step, on R' = r + γΦ(s') − Φ(s) (Eq. 1, 2),
    Φ = λσ(r_ψ), Φ = 0 at terminal states (Eq. 5);
  - a new potential version → Φ recomputed for every stored transition, in slices between updates;
  - a chunk is acknowledged (Credit) once its updates are done, which holds the actors back;
  - under the ``sync`` schedule, collection may not pass round n's env step b_n until potential
    version n is relabelled over the whole buffer (the gate): chunks past it are held;
  - disk-backed replay (``sac.replay_storage``): a chunk is acknowledged only once a replay commit
    holds it, so a restarted learner reopens 𝓑 with every acknowledged transition (see ``commit``);
  - at each evaluation step m (every multiple of ``eval.every_steps`` and the budget) collection
    stops at exactly m until the updates owed for the steps up to m are done; then ``eval_snapshot``
    hands out the policy at m for the evaluator, and collection goes on.

Plain values in, plain values out: the shell (services/learner.py) publishes what ``credit()``
and ``policy()`` return (and ``eval_snapshot()``, on its own key), counts what ``ingest`` rejects,
and reports what ``update`` returns.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch

from common.algo.methods import potential_scale
from common.algo.pbrs import TruthPotential
from common.algo.preference import Potential, build_preference_model
from common.algo.sac import SAC
from common.algo.schedule import max_rounds, round_step
from common.config import Config
from common.cores.evaluator import next_eval_step
from common.data.replay import ReplayBuffer, store_settings
from common.durable import MOVE_AWAY, read_checked, read_checked_or_previous, save_atomic
from common.protocol.admission import ChunkAdmission
from common.protocol.delivery import AckLedger
from common.protocol.messages import Credit, TransitionChunk, Weights
from common.protocol.weights import state_dict_of, tensors_of

log = logging.getLogger("learner")


def preference_model(cfg: Config) -> torch.nn.Module:
    """r_ψ as this run's config builds it (untrained)."""
    p = cfg.potential
    return build_preference_model(cfg.env.image_size, p.kernels, p.channels, p.strides, p.model, p.head, p.ensemble,
                                  p.standardize)


def potential_from_weights(w: Weights, cfg: Config, device: str) -> Potential:
    """VLM-PBRS: Φ = λσ(r_ψ) (Eq. 5); RL-VLM-F: the learned reward σ(r_ψ) itself (common/algo/methods.py)."""
    return potential_from_state(state_dict_of(w), cfg, device)


def potential_from_state(state: dict, cfg: Config, device: str) -> Potential:
    model = preference_model(cfg)
    model.load_state_dict(state)
    return Potential(model, potential_scale(cfg.run.method, cfg.potential.lam), device)


class LearnerCore:
    def __init__(self, cfg: Config, incarnation: str, clock=time.monotonic):
        self.cfg, self.incarnation, self._clock = cfg, incarnation, clock
        s = cfg.sac
        self.device = cfg.resolved_device()
        self.task = cfg.task_spec()       # a user's env: the sizes the launcher measured (the run's config)
        st = store_settings(cfg)          # state and action sizes from the task table (actions in [-1, 1])
        obs_dim, act_dim, store = st["obs_dim"], st["act_dim"], st["folder"]
        self.buffer = ReplayBuffer(st["capacity"], obs_dim, act_dim, st["image_shape"], s.gamma, cfg.run.seed,
                                   reward_mode=cfg.method.reward_mode, folder=store, slack=st["slack"])
        # every chunk's gate (common/protocol/admission.py): shapes, the task's bounds, one process per actor name
        # (the shell releases a name when its token goes), the sender's bounded lag (actors.max_unacked_chunks)
        b = self.buffer
        self.admission = ChunkAdmission(
            self.task, cfg.actors.envs_per_actor,
            {"obs": b.obs.shape[1:], "action": b.action.shape[1:], "image": b.image_shape},
            window=cfg.actors.max_unacked_chunks, max_rows=b.slack if b.folder is not None else None)
        self.streams = self.admission.streams
        self.sac = SAC(obs_dim, act_dim, -np.ones(act_dim, np.float32), np.ones(act_dim, np.float32),
                       hidden=s.hidden, layers=s.layers, actor_lr=s.actor_lr,
                       critic_lr=s.critic_lr, alpha_lr=s.alpha_lr, init_temperature=s.init_temperature,
                       gamma=s.gamma, tau=s.tau, target_update_every=s.target_update_every,
                       device=self.device, seed=cfg.run.seed, matmul_precision=s.matmul_precision)
        self.env_steps = 0
        self.updates_owed = 0.0                       # 𝒩_π accrued by env steps, not yet done
        self.policy_version = 0
        self.policy_msg: Weights | None = None        # the newest policy (served to late joiners)
        self._published_at = -1                       # sac.updates when the newest policy was made
        self.over_budget = 0                          # env steps that arrived after run.steps: dropped
        self.sync = cfg.uses_labels and cfg.potential.schedule == "sync"
        self.max_rounds = max_rounds(cfg.potential.query_budget, cfg.potential.queries_per_round)
        self.held: deque[TransitionChunk] = deque()   # chunks past the gate, in arrival order (sync)
        self.held_since = 0.0
        self._held_by = "gate"                        # what holds them: the sync "gate" or an "eval" step
        self.waits = {"gate": 0.0, "eval": 0.0}       # time collection stood held, by what held it
        self.ledger = AckLedger()                     # what a Credit acknowledges: trained, pending, partly in
        self.commits = {False: 0, True: 0}            # replay commits (disk-backed): plain, durable (checkpoints)
        self.commit_s = {False: 0.0, True: 0.0}       # ... and their time
        self.restored_size, self._restored_episodes = 0, 0   # 𝓑 as reopened: its size, episode ids below this
        self._sampled_restored = float("nan")         # share of the last batch from before the restart
        self._relabel_state: tuple[int, dict] | None = None   # the potential being relabelled in: version, weights
        self.relabel_started = 0.0
        self.ckpt: Path = cfg.files.learner_checkpoint
        self.ckpt_previous: Path = cfg.files.learner_checkpoint_previous     # the one before, kept
        self.fell_back: str | None = None      # why the resume took ckpt_previous (ckpt empty or unreadable)
        self.next_checkpoint = cfg.run.checkpoint_every_steps
        if cfg.method.potential_scale == "truth":    # pbrs-truth: Φ = λ·p(truth), fixed (version 1), no r_ψ
            if len(cfg.potential.truth_scale) != 2:
                raise ValueError("run.method=pbrs-truth needs potential.truth_scale [D_obj, D_grip] (the launcher "
                                 "measures it before any service starts: common.envs.measure_truth_scale)")
            self.buffer.use_truth_potential(TruthPotential(cfg.potential.lam, cfg.potential.truth_scale))
        self.resumed = self._restore()
        # a resumed learner hands out the snapshot at its checkpoint's step again (the evaluator skips repeats)
        self.next_eval: int | None = next_eval_step(self.env_steps, cfg.eval.every_steps, cfg.run.steps)
        self.eval_msg: Weights | None = None          # the newest evaluation snapshot (served to late joiners)
        self.eval_count = 0

    # ------------------------------------------------------------------ state
    def _restore(self) -> bool:
        state = None
        if self.ckpt.exists():
            state, fault = read_checked_or_previous(
                self.ckpt, self.ckpt_previous, lambda p: torch.load(p, map_location=self.device, weights_only=False),
                "the learner's checkpoint")
            if fault is not None:   # SAC's state a checkpoint older; the replay's commit keeps the counters
                self.fell_back = (f"{str(fault).removesuffix(MOVE_AWAY)}: SAC resumed from the previous checkpoint "
                                  f"{self.ckpt_previous} ({state['env_steps']} env steps)")
                log.warning("%s", self.fell_back)
        if state is not None:
            self.sac.load_state_dict(state["sac"])
            self.env_steps, self.policy_version = state["env_steps"], state["policy_version"]
        saved = self.buffer.extra          # the learner's side of the last replay commit (disk-backed)
        if saved is not None:
            if state is not None and self.buffer.inserted < state.get("replay_inserted", 0):
                log.warning("the replay in %s is older than %s (%d transitions inserted, the checkpoint saw %d): "
                            "they come from different runs?", self.buffer.folder, self.ckpt, self.buffer.inserted,
                            state["replay_inserted"])
            self._restore_replay(saved)
        if state is None and saved is None:
            return False
        self.next_checkpoint = self.env_steps + self.cfg.run.checkpoint_every_steps
        log.info("resumed from %s: %d env steps, %d updates (%.0f owed), policy v%d, %s", self.ckpt, self.env_steps,
                 self.sac.updates, self.updates_owed, self.policy_version,
                 f"replay reopened: {self.buffer.size} transitions, Φ v{self.buffer.version}" if saved is not None
                 else "replay starts empty (sac.replay_storage=memory)")
        return True

    def _restore_replay(self, saved: dict) -> None:
        """Counters, credit and dedupe state as of the last replay commit (never older than the SAC checkpoint).

        SAC updates done after the checkpoint are lost with the process: they are owed again, so the
        replay ratio holds and the pending chunks are acknowledged after as many updates as before."""
        self.env_steps, self.over_budget = saved["env_steps"], saved["over_budget"]
        self.updates_owed = saved["updates_owed"] + max(0, saved["updates"] - self.sac.updates)
        self.policy_version = max(self.policy_version, saved["policy_version"])
        # what 𝓑 holds (trained, pending, partly in); held chunks were never acknowledged and come again
        self.admission.delivery.restore(self.ledger.restore(saved))
        if self.buffer.version > 0 and not self.cfg.method.potential_scale == "truth":
            # Φ for the transitions still to come: the stored version's potential
            p = read_checked(self._potential_file(self.buffer.version),
                             lambda f: torch.load(f, map_location=self.device, weights_only=True), "the stored potential")
            self.buffer.restore_potential(p["version"], potential_from_state(p["state_dict"], self.cfg, self.device))
        self.restored_size, self._restored_episodes = self.buffer.size, self.buffer.next_episode_id

    def _potential_file(self, version: int) -> Path:
        return self.buffer.folder / f"potential-v{version}.pt"

    def commit(self, durable: bool = False) -> None:
        """Disk-backed replay: write 𝓑's bookkeeping with this learner's credit and dedupe state, atomically.

        Called before every Credit that acknowledges more (so an acknowledged chunk is always in a
        commit), before inserts would outrun the buffer's slack, after a relabel completes, and at each
        checkpoint (``durable``: flushed to the disk, before the SAC state is saved). A restart reopens
        exactly this; chunks taken after it were not acknowledged, so actors send them again."""
        if self.buffer.folder is None:
            return
        t0 = time.perf_counter()
        self.buffer.commit({"env_steps": self.env_steps, "updates": self.sac.updates, "updates_owed": self.updates_owed,
                            "policy_version": self.policy_version, "over_budget": self.over_budget,
                            **self.ledger.state()}, durable=durable)
        self.commits[durable] += 1
        self.commit_s[durable] += time.perf_counter() - t0

    def checkpoint(self) -> None:
        self.commit(durable=True)       # the replay first: it is never older than the SAC state
        save_atomic({"sac": self.sac.state_dict(), "env_steps": self.env_steps,
                     "policy_version": self.policy_version, "replay_inserted": self.buffer.inserted}, self.ckpt,
                    previous=self.ckpt_previous)

    def claim_checkpoint(self) -> bool:
        """True once per run.checkpoint_every_steps env steps (and the next checkpoint moves on): the caller
        that gets True writes the checkpoint."""
        if self.env_steps < self.next_checkpoint:
            return False
        self.next_checkpoint += self.cfg.run.checkpoint_every_steps
        return True

    # ------------------------------------------------------------------ inputs
    def ingest(self, chunk: TransitionChunk) -> str | None:
        """Take a chunk (or hold it behind the gate); the reason it is refused, or None.

        Refused whole: shapes other than this run's; anything outside the task's declared bounds (a
        sparse reward r ∉ {0, 1}, a state past the task's bound, …: common/protocol/provenance.py); a chunk
        under an actor name whose earlier process is still up (another incarnation: an impostor, or a
        successor whose predecessor's token has not gone yet — its re-sends come again)."""
        problem = self.admission.check(chunk)
        if problem is not None:
            return problem
        if not self.admission.is_new(chunk):
            return None                 # a re-send we already have: the next Credit acknowledges it again
        done = self.ledger.partial.get((chunk.stream, chunk.seq), 0)
        if done:                        # partly in 𝓑 before a restart (its rest was held): the rest
            chunk = chunk.rows(done)
        if self.held:                   # behind a gate: keep the arrival order
            self._hold(chunk)
            return None
        rest = self._take(chunk)
        if rest is not None:
            self._hold(rest)
        return None

    def gate(self) -> int | None:
        """Sync schedule (Algorithm 1): the env step b_v that collection may not pass until potential
        version v + 1 is relabelled over the whole buffer (v = the version relabelled so far)."""
        if not self.sync or self.buffer.version >= self.max_rounds:
            return None
        return round_step(self.buffer.version, self.cfg.sac.initial_exploration_steps,
                          self.cfg.potential.label_every_steps)

    def _take(self, chunk: TransitionChunk) -> TransitionChunk | None:
        """Put as much of ``chunk`` into 𝓑 as the budget, the gate and the next evaluation step allow;
        return the rest to hold."""
        budget, gate = self.cfg.run.steps, self.gate()
        limit = min(x for x in (budget, gate, self.next_eval) if x is not None)
        room = limit - self.env_steps
        if self.env_steps >= budget:    # past the budget: never trained on, never acknowledged (actors wait)
            self.over_budget += chunk.steps
            return None
        self._held_by = "gate" if limit == gate else "eval"     # what holds a rest returned below
        if room <= 0:
            return chunk
        head = chunk.rows(0, room)      # the budget holds even with no launcher to stop the run
        if self.buffer.needs_commit(head.steps):
            self.commit()
        self.buffer.add(chunk.stream, head)
        n = head.steps
        learning_from = self.cfg.sac.initial_exploration_steps
        learning_steps = max(0, self.env_steps + n - max(learning_from, self.env_steps))
        self.env_steps += n
        self.updates_owed += learning_steps * self.cfg.sac.updates_per_step   # replay ratio 𝒩_π per env step
        key = (chunk.stream, chunk.seq)
        if head is not chunk and self.env_steps < budget:
            self.ledger.partial[key] = self.ledger.partial.get(key, 0) + n
            return chunk.rows(room)     # the rest waits; the chunk is acknowledged once it is in
        if head is not chunk:
            self.over_budget += chunk.steps - n
        self.ledger.wait_for(chunk.stream, chunk.seq, chunk.first_unacked, self.sac.updates + int(self.updates_owed))
        return None

    def _hold(self, chunk: TransitionChunk) -> None:
        if not self.held:
            self.held_since = self._clock()
        self.held.append(chunk)

    def release(self) -> None:
        """Take held chunks, in arrival order, as far as the (new) gate and evaluation step allow."""
        if not self.held:
            return
        now = self._clock()
        self.waits[self._held_by] += now - self.held_since     # the wait so far, to what held it
        self.held_since = now
        while self.held:
            rest = self._take(self.held.popleft())
            if rest is not None:
                self.held.appendleft(rest)
                return

    def on_potential(self, w: Weights) -> None:
        if w.version == self.buffer.version > 0 and not self.buffer.relabel_pending:
            log.info("potential v%d received: the reopened replay holds its Φ already", w.version)
            return
        fn = potential_from_weights(w, self.cfg, self.device)
        self.buffer.begin_relabel(w.version, fn)
        self._relabel_state = (w.version, state_dict_of(w))
        self.relabel_started = self._clock()
        log.info("potential v%d received: recomputing Φ over %d stored transitions", w.version, self.buffer.size)

    # ------------------------------------------------------------------ work
    def idle(self) -> bool:
        """Nothing to do until a chunk or a potential arrives."""
        return not self.can_update() and not self.buffer.relabel_pending

    def can_update(self) -> bool:
        return self.updates_owed >= 1 and self.buffer.size >= self.cfg.sac.batch_size

    def update(self) -> dict[str, float]:
        """One SAC gradient update on a batch from 𝓑; its losses and temperature."""
        b = self.buffer.sample(self.cfg.sac.batch_size)
        if self._restored_episodes:         # how much of the batch predates the restart
            ids = self.buffer.episode_id[self.buffer.last_sampled]
            self._sampled_restored = float((ids < self._restored_episodes).mean())
        t = lambda a: torch.from_numpy(a).to(self.device, non_blocking=True)  # noqa: E731
        info = self.sac.update(t(b.obs), t(b.action), t(b.reward), t(b.next_obs), t(b.terminated))
        self.updates_owed -= 1
        return info

    def relabel_slice(self) -> tuple[int, dict[str, float]] | None:
        """Recompute Φ for the next slice of 𝓑. When the relabel completed: the env step it completed
        at (before held chunks go in) and its metrics."""
        if not self.buffer.relabel_step(self.cfg.sac.relabel_batch):
            return None
        took = self._clock() - self.relabel_started
        if self.buffer.folder is not None:      # the potential of the new Φ beside them, then a commit naming it
            version, state = self._relabel_state
            save_atomic({"version": version, "state_dict": state}, self._potential_file(version))
            self.commit()
            for f in self.buffer.folder.glob("potential-v*.pt"):
                if f != self._potential_file(version):
                    f.unlink(missing_ok=True)
        log.info("relabelled %d transitions with potential v%d in %.2fs", self.buffer.size, self.buffer.version, took)
        done = self.env_steps, {"potential/relabelled_version": float(self.buffer.version),
                                "potential/relabel_s": took, "potential/relabelled": float(self.buffer.size)}
        if self.held:
            self.release()        # Algorithm 1: collection goes on once the buffer is relabelled
        return done

    # ------------------------------------------------------------------ outputs
    def credit(self, force: bool = False) -> Credit | None:
        """The Credit to publish: when chunks became acknowledged (their updates are done), or ``force``."""
        changed = self.ledger.settle(self.sac.updates, draining=not self.can_update())
        if not (changed or force):
            return None
        if changed:
            self.commit()     # acknowledged only once a replay commit holds it (disk-backed)
        return Credit(acked=dict(self.ledger.acked), env_steps=self.env_steps, updates=self.sac.updates,
                      incarnation=self.incarnation)

    def eval_snapshot(self) -> Weights | None:
        """The policy at evaluation step m, once collection stands at exactly m and every update owed
        for the steps up to m that can be done is done (a buffer smaller than a batch owes them on);
        then collection goes on. None while none is due."""
        if self.next_eval is None or self.env_steps < self.next_eval or self.can_update():
            return None
        self.eval_count += 1
        self.eval_msg = Weights(kind="policy", version=self.eval_count, env_steps=self.env_steps,
                                incarnation=self.incarnation, tensors=tensors_of(self.sac.policy_state_dict()),
                                meta={"eval": 1, "updates": self.sac.updates, "policy_version": self.policy_version})
        self.next_eval = next_eval_step(self.env_steps + 1, self.cfg.eval.every_steps, self.cfg.run.steps)
        self.release()
        return self.eval_msg

    def policy_due(self) -> bool:
        """A policy to publish: a resumed learner's at once, the first after the first update, then
        one every ``sac.policy_publish_every`` updates."""
        u = self.sac.updates
        if u == self._published_at:
            return False
        if self.policy_msg is None:
            return self.resumed or u > 0
        return u % self.cfg.sac.policy_publish_every == 0

    def policy(self) -> Weights:
        """The next policy version π_θ (the shell publishes it)."""
        self.policy_version += 1
        self._published_at = self.sac.updates
        self.policy_msg = Weights(kind="policy", version=self.policy_version, env_steps=self.env_steps,
                                  incarnation=self.incarnation, tensors=tensors_of(self.sac.policy_state_dict()),
                                  meta={"updates": self.sac.updates})
        if self.policy_version == 1:
            self.checkpoint()   # a restart must never reuse version numbers receivers already hold
        return self.policy_msg

    def report(self, info: dict[str, float], updates_per_s: float) -> dict[str, float]:
        values = {"learner/updates": float(self.sac.updates), "learner/updates_per_s": updates_per_s,
                  "learner/env_steps": float(self.env_steps), "replay/size": float(self.buffer.size),
                  "potential/version": float(self.buffer.version), "learner/relabels": float(self.buffer.relabels),
                  "learner/policy_version": float(self.policy_version),
                  "learner/duplicate_chunks": float(self.admission.duplicates),
                  "learner/steps_over_budget": float(self.over_budget),
                  "learner/gate_wait_s": self._waited("gate"), "learner/eval_wait_s": self._waited("eval"),
                  "learner/eval_snapshots": float(self.eval_count),
                  # 1: this resume's learner.pt was empty or unreadable and SAC took the one before it
                  "learner/resumed_from_previous_checkpoint": float(self.fell_back is not None),
                  "learner/held_chunks": float(len(self.held)),
                  "learner/refused_out_of_bounds": float(self.admission.refused["bounds"] + self.admission.refused["shape"]),
                  "learner/refused_impostor": float(self.admission.refused["impostor"]),
                  "learner/refused_outside_window": float(self.admission.refused["window"]),
                  "replay/restored": float(self.restored_size), "replay/sampled_restored": self._sampled_restored,
                  "replay/commits": float(self.commits[False] + self.commits[True]),
                  "replay/commit_ms": self._commit_ms(False), "replay/checkpoint_commit_ms": self._commit_ms(True)}
        values.update({f"sac/{k}": float(v) for k, v in info.items()})
        values.update(self.shaping_figures())
        return {k: v for k, v in values.items() if v == v}     # NaN: not measured

    def shaping_figures(self) -> dict[str, float]:
        """PBRS on the last batch SAC trained on: mean Φ(s'), mean |F| with F = γΦ(s') − Φ(s) (Eq. 1), and
        the share of its transitions whose |F| < 1e-3 (a flat Φ shapes nothing there). Empty otherwise."""
        idx = self.buffer.last_sampled
        if self.buffer.reward_mode != "pbrs" or len(idx) == 0 or self.buffer.version == 0:
            return {}
        phi_s, phi_next = self.buffer.potentials(idx)
        f = np.abs(self.cfg.sac.gamma * phi_next - phi_s)
        return {"shaping/phi_mean": float(phi_next.mean()), "shaping/abs_f_mean": float(f.mean()),
                "shaping/flat_share": float((f < 1e-3).mean())}

    def _commit_ms(self, durable: bool) -> float:
        """Mean time of a plain commit, or of a durable one (at checkpoints); NaN before the first."""
        n = self.commits[durable]
        return 1e3 * self.commit_s[durable] / n if n else float("nan")

    def _waited(self, by: str) -> float:
        """Seconds collection stood held by ``by`` ("gate" or "eval"), the current hold included."""
        current = self._clock() - self.held_since if self.held and self._held_by == by else 0.0
        return self.waits[by] + current
