"""The potential trainer's logic: image reservoir 𝓘, label rounds, preference set 𝓓, r_ψ training.

Algorithm 1, lines 9–17: at the end of the initial exploration and then every K env steps
(common/algo/schedule.py; the clock is the learner's Credit, so a restarted trainer keeps it), sample M
image pairs (σ⁰, σ¹) uniformly from 𝓘, get labels y for them, store (σ⁰, σ¹, y) in 𝓓 (persisted
in the run folder before anything else happens), train r_ψ for 𝒩_r minibatches with the
Bradley–Terry cross-entropy (Eq. 3; or MAE, Eq. 4), and make the new weights. Querying stops at
the budget N. A restarted trainer reloads 𝓓 and r_ψ from the run folder.

The shell (services/potential_trainer.py) asks the labeler for the request ``make_request``
returns, on a worker thread, and hands the reply to ``complete_round``.

Φ quality (common/algo/phi_quality.py): given a held-out expert trajectory (``phi_quality``, which the
shell renders once at start), every new version is scored on it — ρ(r_ψ, progress) and the held-out
preference accuracy — into ``quality``, which the shell reports once per version.
"""

from __future__ import annotations

import logging
import math
import time
import uuid

import numpy as np
import torch

from common.algo.phi_quality import (
    ACCURACY,
    SPEARMAN,
    TRUTH_IMAGES,
    DemoPool,
    PhiQuality,
    preference_scores,
    truth_agreement,
)
from common.algo.preference import build_preference_model, calibrate, fit_preferences, preference_accuracy
from common.algo.schedule import first_round, round_step
from common.config import Config
from common.data.preferences import PreferenceDataset, Reservoir
from common.durable import read_checked, save_atomic
from common.labeling.oracle import object_decides, pair_truth
from common.protocol.admission import ChunkAdmission
from common.protocol.messages import Credit, LabelReply, LabelRequest, MessageRejected, TransitionChunk, Weights
from common.protocol.provenance import Pins
from common.protocol.weights import tensors_of

log = logging.getLogger("potential_trainer")

NEW_PAIRS = "potential/new_pairs_accuracy"


class TrainerCore:
    def __init__(self, cfg: Config, incarnation: str, phi_quality: PhiQuality | None = None):
        self.cfg, self.incarnation = cfg, incarnation
        p = cfg.potential
        size = cfg.env.image_size
        self.device = cfg.resolved_device()
        self.model = build_preference_model(size, p.kernels, p.channels, p.strides, p.model, p.head,
                                            p.ensemble, p.standardize).to(self.device)   # r_ψ (p.ensemble members)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=p.lr)   # one Adam over every member
        self.reservoir = Reservoir(p.reservoir_size, (size, size, 3), cfg.run.seed + 17)
        self.rng = np.random.default_rng(cfg.run.seed + 29)
        self.dataset = PreferenceDataset(cfg.files.preferences)
        self.ckpt = cfg.files.potential_checkpoint
        self.version = 0
        self.weights: Weights | None = None
        self.env_steps = 0              # the run's clock: env steps the learner has taken (its Credit)
        self.sync = p.schedule == "sync"
        self.next_round_at = first_round(cfg.sac.initial_exploration_steps, p.label_every_steps)   # async only
        self.task = cfg.task_spec()       # with env.goal: a task outside the paper's table
        self.goal = self.task.goal
        # every chunk's gate, as the learner's (common/protocol/admission.py): the image shape 𝓘 stores, the
        # task's bounds, one process per actor name
        self.admission = ChunkAdmission(self.task, cfg.actors.envs_per_actor, {"image": self.reservoir.images.shape[1:]})
        self.streams = self.admission.streams
        self.learner = Pins()           # the one learner whose Credit is the clock
        # labels/truth_agreement, computed here from the pairs this trainer asked and the truth it holds
        # for them (not the labeler's own figure): among decisive labels y ∈ {0, 1} of pairs whose truth
        # has a preference (common/labeling/oracle.py ``preference``), the fraction that agrees with it
        self.truth_agree, self.truth_decisive = 0, 0
        # labels/object_decided_share: of the pairs asked whose truth is known, the share where the object's
        # distance differs between the two frames (the rule's first key decides: labels that teach r_ψ the
        # object's progress, not only the gripper's). 0 for long says exploration never moved the object.
        self.object_decided, self.truth_pairs = 0, 0
        self.stats: dict[str, float] = {}    # the latest round's figures (r_ψ's training, new-pairs accuracy)
        self.label_counts = {0: 0, 1: 0, -1: 0, "none": 0}   # "none": the answer held no label
        self.phi_quality = phi_quality     # the held-out expert trajectory r_ψ is scored on; None: not scored
        self.demos: DemoPool | None = None   # potential.demo_episodes' frames, a share of every round's (ours)
        self.demo_frames_asked = 0
        self.demo_pairs_asked = 0
        self.quality: dict[str, float] = {}   # the latest version's Φ-quality metrics (and the scoring time)
        if self.ckpt.exists():
            state = read_checked(self.ckpt, lambda p: torch.load(p, map_location=self.device, weights_only=False),
                                 "r_ψ's checkpoint")
            self.model.load_state_dict(state["model"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.version, self.next_round_at = state["version"], state["next_round_at"]
            self._make_weights()
            log.info("resumed r_ψ v%d with %d labelled pairs", self.version, self.dataset.count)

    # ------------------------------------------------------------------ inputs
    def ingest(self, chunk: TransitionChunk) -> str | None:
        """The chunk's images into 𝓘; the reason it is refused, or None."""
        problem = self.admission.check(chunk)
        if problem is not None:
            return problem
        if not self.admission.is_new(chunk):
            return None
        self.reservoir.offer(chunk.start_images, chunk.start_truth)     # 𝓘 ← 𝓘 ∪ {I}
        self.reservoir.offer(chunk.next_image, chunk.next_truth)
        return None

    def on_credit(self, credit: Credit) -> None:
        """The learner's env steps: the K clock. Only the followed learner's (MessageRejected otherwise)."""
        problem = self.learner.admit("learner", credit.incarnation)
        if problem is not None:
            raise MessageRejected(f"credit: {problem}")
        self.env_steps = max(self.env_steps, credit.env_steps)

    # ------------------------------------------------------------------ rounds
    def round_at(self) -> int:
        """The env step the next label round is due at (sync: b_n of Algorithm 1; async: K after the last)."""
        p = self.cfg.potential
        if self.sync:
            return round_step(self.version, self.cfg.sac.initial_exploration_steps, p.label_every_steps)
        return self.next_round_at

    @property
    def calls_per_pair(self) -> int:
        """VLM calls a pair costs: 2 with ``labeler.order=both`` (asked in both orders), else 1. The budget
        — M per round, N in all — is in calls, so a debiased round asks M/2 pairs."""
        return 2 if self.cfg.labeler.order == "both" else 1

    def due(self) -> bool:
        c = self.calls_per_pair
        return (self.round_at() <= self.env_steps < self.cfg.run.steps     # a round at b_n < T only
                and self.reservoir.size >= 2 and c * (self.dataset.count + 1) <= self.cfg.potential.query_budget)

    def make_request(self) -> LabelRequest:
        """M pairs (σ⁰, σ¹) sampled uniformly from 𝓘, copied out of the reservoir (which goes on filling)."""
        p = self.cfg.potential
        c = self.calls_per_pair
        m = min(p.queries_per_round, p.query_budget - c * self.dataset.count) // c      # M calls → M / c pairs
        i, j = self.reservoir.sample_pairs(m)
        r = self.reservoir
        (images0, truth0), (images1, truth1) = (r.images[i], r.truth[i]), (r.images[j], r.truth[j])
        if self.demos is not None and p.demo_share > 0:     # ours: a share of the frames from the demo pool
            images0, truth0, n0 = self.demos.mix(images0, truth0, p.demo_share, self.rng)
            images1, truth1, n1 = self.demos.mix(images1, truth1, p.demo_share, self.rng)
            self.demo_frames_asked += n0 + n1
        if self.demos is not None and p.demo_pair_share > 0:   # ours: a share of whole pairs from it
            images0, truth0, images1, truth1, n = self.demos.mix_pairs(images0, truth0, images1, truth1,
                                                                       p.demo_pair_share, self.rng,
                                                                       p.demo_pair_window)
            self.demo_pairs_asked += n
        return LabelRequest(run=self.cfg.run.name, request_id=uuid.uuid4().hex, task=self.cfg.env.task,
                            goal=self.goal, images0=images0, images1=images1,
                            truth0=truth0, truth1=truth1, env_step=self.env_steps,
                            order=self.cfg.labeler.order)

    @staticmethod
    def reply_problem(request: LabelRequest, reply: LabelReply) -> str | None:
        """Why ``reply`` does not answer ``request`` (then the round asks again), or None."""
        m = len(request.images0)
        if reply.request_id == request.request_id and len(reply.labels) == m:
            return None
        return (f"label reply for {reply.request_id} with {len(reply.labels)} labels, "
                f"expected {request.request_id} with {m}")

    def complete_round(self, request: LabelRequest, reply: LabelReply) -> Weights:
        """𝓓 ← 𝓓 ∪ {(σ⁰, σ¹, y)} (on disk first), train r_ψ, and the new potential version to publish."""
        labels = np.asarray(reply.labels, np.int8)
        self.score_new_pairs(request, labels)       # before r_ψ has seen them
        self.dataset.add(request.images0, request.images1, labels,
                         request.truth0, request.truth1, reply.answers, reply.parsed, env_step=request.env_step)
        for y, ok in zip(reply.labels, reply.parsed or [True] * len(reply.labels)):
            self.label_counts[y if ok else "none"] += 1
        self.count_truth_agreement(request, reply)
        self.train()
        self.next_round_at = self.env_steps + self.cfg.potential.label_every_steps
        self.version += 1
        self._make_weights()
        save_atomic({"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                     "version": self.version, "next_round_at": self.next_round_at}, self.ckpt)
        self.score_quality()
        return self.weights

    @torch.no_grad()
    def score_new_pairs(self, request: LabelRequest, labels: np.ndarray) -> None:
        """``potential/new_pairs_accuracy``: how often the current r_ψ already prefers the image the round's
        new labels prefer, before it trains on them — its accuracy on pairs it has never seen, drawn from
        the same reservoir as its training pairs (with the oracle: whether r_ψ generalises at all; with a
        VLM: whether it predicts the VLM's next answers). Near ½ while the training accuracy is high says
        r_ψ memorises its pairs. Left out when the round has no decisive label or r_ψ is untrained."""
        keep = labels >= 0
        self.stats.pop(NEW_PAIRS, None)
        if self.version == 0 or not keep.any():
            return
        self.model.eval()
        s0 = self.model(torch.from_numpy(np.ascontiguousarray(request.images0[keep])).to(self.device))
        s1 = self.model(torch.from_numpy(np.ascontiguousarray(request.images1[keep])).to(self.device))
        self.stats[NEW_PAIRS] = preference_accuracy(s0, s1, torch.from_numpy(labels[keep].astype(np.int64)).to(self.device))

    def count_truth_agreement(self, request: LabelRequest, reply: LabelReply) -> None:
        """Add a round to labels/truth_agreement: each decisive label y against the truth's preference for
        (σ⁰, σ¹) as this trainer asked it (``truth0``, ``truth1``; a reply of ``order=both`` says its
        labels of the pairs in that order too)."""
        parsed = reply.parsed or [True] * len(reply.labels)
        tol = self.cfg.labeler.same_state
        truths = pair_truth(request.truth0, request.truth1, tol)
        for t0, t1, truth in zip(request.truth0, request.truth1, truths):
            if truth is not None:
                self.truth_pairs += 1
                self.object_decided += int(object_decides(float(t0[0]), float(t1[0]), tol))
        for y, ok, truth in zip(reply.labels, parsed, truths):
            if not ok or y not in (0, 1) or truth is None:     # no label, or a truth that is no distance
                continue
            if truth in (0, 1):
                self.truth_decisive += 1
                self.truth_agree += int(y == truth)

    def score_quality(self) -> dict[str, float]:
        """Score the current r_ψ: on the held-out expert trajectory (ρ(Φ, progress), the held-out preference
        accuracy, Φ's saturation) and against the truth potential on up to ``TRUTH_IMAGES`` images of 𝓘
        (``truth_agreement``), into ``quality`` (a value that is undefined — e.g. ρ of a constant r_ψ — is
        left out rather than reported as NaN). Not in ``report``: the shell reports each version's quality
        once, at the env step of the round that made it, so that a curve of ρ has one point per version,
        not a staircase of repeats."""
        t0 = time.perf_counter()
        values: dict[str, float] = {}
        if self.phi_quality is not None:
            values.update(self.phi_quality.score(self.model, self.device))       # r_ψ on each held-out image
        if self.cfg.has_truth and self.reservoir.size >= 2:
            n = self.reservoir.size
            pick = np.random.default_rng(self.version).choice(n, size=min(n, TRUTH_IMAGES), replace=False)
            scores = preference_scores(self.model, self.reservoir.images[pick], self.device)
            values.update(truth_agreement(scores, self.reservoir.truth[pick], seed=self.version,
                                          same_state_tol=self.cfg.labeler.same_state,
                                          scale=self.cfg.potential.truth_scale))
        values = {k: v for k, v in values.items() if math.isfinite(v)}
        self.quality = {}
        if not values and self.phi_quality is None:
            return {}
        elapsed = time.perf_counter() - t0
        self.quality = {**values, "potential/heldout_score_s": elapsed}
        log.info("r_ψ v%d: held-out progress ρ %s, held-out accuracy %s; against the truth on 𝓘: pair agreement "
                 "%s, ρ %s (%.3fs)", self.version, _fmt(values.get(SPEARMAN)), _fmt(values.get(ACCURACY)),
                 _fmt(values.get("potential/truth_pair_agreement")), _fmt(values.get("potential/truth_spearman")),
                 elapsed)
        return self.quality

    def train(self) -> None:
        """Train r_ψ on the whole of 𝓓 for this round (Eq. 3 or 4), as ``potential.regimen`` says
        (common/algo/preference.py ``fit_preferences``); −1 labels are excluded by the loss."""
        i0, i1, y = self.dataset.arrays()
        p = self.cfg.potential
        self.stats.update(fit_preferences(
            self.model, self.optimizer, i0, i1, y, regimen=p.regimen, batch_size=p.batch_size,
            updates=p.updates_per_round, max_epochs=p.max_epochs, stop_accuracy=p.stop_accuracy, loss=p.loss,
            rng=self.rng, device=self.device, shift=p.augment_shift, loss_on=p.loss_on))
        if p.standardize:      # Φ = λσ((f − μ)/s), μ and s of f over (up to 2,048 of) the images seen
            n = self.reservoir.size
            pick = np.random.default_rng(self.version).choice(n, size=min(n, 2048), replace=False)
            self.stats.update(calibrate(self.model, self.reservoir.images[pick]))

    def _make_weights(self) -> None:
        self.weights = Weights(kind="potential", version=self.version, env_steps=self.env_steps,
                               incarnation=self.incarnation, tensors=tensors_of(self.model.state_dict()),
                               meta={"labels": self.dataset.count, "image_size": self.cfg.env.image_size})

    # ------------------------------------------------------------------ outputs
    def report(self) -> dict[str, float]:
        c = self.label_counts
        return {"labels/count": float(self.dataset.count), "potential/version": float(self.version),
                "labels/image1": float(c[0]), "labels/image2": float(c[1]),
                "labels/no_preference": float(c[-1]), "labels/no_label": float(c["none"]),
                "potential/reservoir": float(self.reservoir.size), "potential/images_seen": float(self.reservoir.seen),
                "potential/refused_chunks": float(self.admission.refused_total),
                **({"labels/truth_agreement": self.truth_agree / self.truth_decisive} if self.truth_decisive else {}),
                **({"labels/object_decided_share": self.object_decided / self.truth_pairs} if self.truth_pairs else {}),
                **({"labels/demo_frames": float(self.demo_frames_asked),
                    "labels/demo_pairs": float(self.demo_pairs_asked)} if self.demos is not None else {})}

    def version_metrics(self) -> dict[str, float]:
        """What the shell reports once per potential version, at its round's env step: r_ψ's training on
        the round (loss, accuracy, epochs), its accuracy on the round's new pairs, and its quality."""
        return {**self.stats, **self.quality}


def _fmt(value: float | None) -> str:
    return "undefined" if value is None else f"{value:.3f}"
