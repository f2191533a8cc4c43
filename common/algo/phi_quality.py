"""Φ quality, live: how well the current r_ψ orders a held-out expert trajectory (issue #11, item 4).

Once, at trainer start, the task's scripted expert (common/envs/ ``expert_action``) is rolled out
from a seed no actor uses and its images are rendered as the actors render them. After every
potential version the trainer scores r_ψ on them and reports

* ``potential/progress_spearman`` — Spearman's ρ between r_ψ(I_t) and the step index t along the
  trajectory (its progress). Φ = λσ(r_ψ) is monotone in r_ψ, so Φ has the same ranks and the same ρ;
  r_ψ itself is ranked (σ saturates in float32 and would make ties).
* ``potential/heldout_accuracy`` — preference accuracy on held-out labelled pairs (I_i, I_j) of that
  trajectory: the truth is the oracle's rule (``common.labeling.oracle.preference`` on the env's truth, pairs
  with no preference left out), r_ψ prefers the image with the higher r_ψ. A tie counts ½: a model
  that cannot tell two images apart is at chance, not always wrong or always right.

ρ near 1 and accuracy near 1 say the labels teach a potential that rises along a successful
trajectory; ρ near 0 and accuracy near ½ say they teach nothing (a VLM no better than a coin).

* saturation, on the same images (``saturation``): ``potential/heldout_median_abs_f`` (median |r_ψ|),
  ``potential/heldout_saturated_share`` (images with Φ = λσ(r_ψ) within 0.01 of 0 or λ) and
  ``potential/heldout_flat_step_share`` (consecutive kept images whose Φ differs by less than 1e-3).
  A Φ that orders the trajectory but is flat along most of it shapes almost nothing: read them beside ρ.

Against the truth potential over what the run has seen (``truth_agreement``, once per version, on
up to ``TRUTH_IMAGES`` images of the trainer's reservoir 𝓘 and their truth):
``potential/truth_pair_agreement`` — over up to ``TRUTH_PAIRS`` random pairs of them that the oracle's
rule decides, the share r_ψ orders as the rule does (a tie ½); ``potential/truth_spearman`` — ρ between
r_ψ and the ``pbrs-truth`` potential λ·p(s) (common/algo/pbrs.py ``truth_progress``) on the same images. They
say, round by round, how far a run's Φ is from the truth's on the states the policy actually visits.

* ``potential/progress_spearman_ceiling`` — reported once: the ρ a potential that ranks the held-out
  images exactly as the oracle's rule does would reach (each image scored by how many of the others
  the rule prefers it to; ``truth_wins``). The expert does not make progress under the rule at every
  step (it moves away from the handle to push it, lifts before it reaches…), so the ceiling is below
  1 — e.g. about 0.8 on button-press — and a run's ρ is to be read against it.

The rollout runs until the expert first reaches the goal (or the episode ends), and at most
``MAX_IMAGES`` images of it, evenly spaced in time, are kept; at most ``MAX_PAIRS`` pairs. At those
sizes one score is a single small forward pass and a few vector operations.

Pure functions and one small class; no Zenoh.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from common.labeling.oracle import NO_PREFERENCE, object_decides, pair_truth, preference, truth_vector

log = logging.getLogger("phi_quality")

SPEARMAN = "potential/progress_spearman"
ACCURACY = "potential/heldout_accuracy"
CEILING = "potential/progress_spearman_ceiling"
# ρ over the held-out frames before the object moves (the approach, where the gripper decides the rule) and over
# those after (the object's progress decides): r_ψ may order the one and not the other — what exploration reached
SPEARMAN_APPROACH = "potential/progress_spearman_approach"
SPEARMAN_OBJECT = "potential/progress_spearman_object"
PHASE_MIN_FRAMES = 3
MAX_IMAGES = 60
MAX_PAIRS = 500
TRUTH_IMAGES = 512
TRUTH_PAIRS = 2000
MEDIAN_ABS_F, SATURATED, FLAT_STEPS = ("potential/heldout_median_abs_f", "potential/heldout_saturated_share",
                                      "potential/heldout_flat_step_share")
TRUTH_AGREEMENT, TRUTH_SPEARMAN = "potential/truth_pair_agreement", "potential/truth_spearman"
HELDOUT_SEED_OFFSET = 10_000      # the held-out rollout's seed: run.seed + this (actors use run.seed·1000 + index)
DEMO_SEED_OFFSET = 20_000         # the k-th demo episode's (potential.demo_episodes): run.seed + this + k


# ----------------------------------------------------------------------------- pure functions
def average_ranks(x: Sequence[float] | np.ndarray) -> np.ndarray:
    """1-based ranks, tied values sharing the mean of their ranks (scipy.stats.rankdata 'average')."""
    x = np.asarray(x, np.float64).ravel()
    order = np.argsort(x, kind="mergesort")
    sorted_x = x[order]
    # runs of equal values: [start, end) in sorted order
    starts = np.flatnonzero(np.r_[True, sorted_x[1:] != sorted_x[:-1]])
    ends = np.r_[starts[1:], len(x)]
    ranks = np.empty(len(x), np.float64)
    for s, e in zip(starts, ends):
        ranks[order[s:e]] = (s + 1 + e) / 2.0       # mean of the ranks s+1 … e
    return ranks


def spearman(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> float:
    """Spearman's ρ: the Pearson correlation of the average ranks; NaN when either side is constant
    (or has fewer than 2 values), as scipy.stats.spearmanr returns."""
    rx, ry = average_ranks(x), average_ranks(y)
    if len(rx) != len(ry):
        raise ValueError(f"spearman of {len(rx)} values against {len(ry)}")
    if len(rx) < 2:
        return float("nan")
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denom = np.sqrt((rx * rx).sum() * (ry * ry).sum())
    if denom == 0:
        return float("nan")
    return float(np.clip((rx * ry).sum() / denom, -1.0, 1.0))


def truth_pairs(truths: Sequence[Mapping[str, float]], *, same_state_tol: float | Sequence[float] = 1e-3,
                max_pairs: int = MAX_PAIRS, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Held-out labelled pairs (i, j, y), i < j: y the oracle's ground truth for (image 1 = I_i,
    image 2 = I_j) — 0: I_i better, 1: I_j better; pairs with no preference are left out. At most
    ``max_pairs``, drawn uniformly (seeded) from all the pairs that have a truth."""
    n = len(truths)
    rows = [(i, j, preference(truths[i], truths[j], same_state_tol=same_state_tol))
            for i in range(n) for j in range(i + 1, n)]
    rows = [r for r in rows if r[2] != NO_PREFERENCE]
    if len(rows) > max_pairs:
        keep = np.sort(np.random.default_rng(seed).choice(len(rows), size=max_pairs, replace=False))
        rows = [rows[k] for k in keep]
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    i, j, y = (np.asarray(c, np.int64) for c in zip(*rows))
    return i, j, y


def truth_wins(truths: Sequence[Mapping[str, float]], *, same_state_tol: float | Sequence[float] = 1e-3) -> np.ndarray:
    """Each image's score under the oracle's rule: the number of other images it is preferred to, minus
    the number preferred to it (a Copeland score; the rule is pairwise, so this ranks by it exactly
    where it is transitive and sensibly where its same-state tolerance makes it not)."""
    n = len(truths)
    wins = np.zeros(n, np.float64)
    for i in range(n):
        for j in range(i + 1, n):
            y = preference(truths[i], truths[j], same_state_tol=same_state_tol)
            if y != NO_PREFERENCE:
                better, worse = (i, j) if y == 0 else (j, i)
                wins[better] += 1
                wins[worse] -= 1
    return wins


def heldout_accuracy(scores: Sequence[float] | np.ndarray, i: np.ndarray, j: np.ndarray, y: np.ndarray) -> float:
    """The fraction of pairs (i, j, y) whose preferred image under the scores (higher r_ψ) is the
    truth's; a tie counts ½. NaN without pairs."""
    if len(y) == 0:
        return float("nan")
    s = np.asarray(scores, np.float64)
    s0, s1 = s[np.asarray(i)], s[np.asarray(j)]
    y = np.asarray(y)
    right = np.where(y == 0, s0 > s1, s1 > s0)
    tie = s0 == s1
    return float(np.where(tie, 0.5, right.astype(np.float64)).mean())


def saturation(scores: Sequence[float] | np.ndarray, lam: float) -> dict[str, float]:
    """How flat Φ = λσ(r_ψ) is over scores in time order: median |r_ψ|, the share of Φ within 0.01 of 0 or λ,
    and the share of consecutive steps where Φ changes by less than 1e-3 (NaN with one score)."""
    from common.algo.pbrs import potential

    f = np.asarray(scores, np.float64)
    phi = potential(f, lam).astype(np.float64)
    return {MEDIAN_ABS_F: float(np.median(np.abs(f))),
            SATURATED: float(np.mean((phi < 0.01) | (phi > lam - 0.01))),
            FLAT_STEPS: float(np.mean(np.abs(np.diff(phi)) < 1e-3)) if len(phi) > 1 else float("nan")}


def truth_agreement(scores: np.ndarray, truth: np.ndarray, *, same_state_tol: float | Sequence[float] = 1e-3,
                    scale: Sequence[float] = (), pairs: int = TRUTH_PAIRS, seed: int = 0) -> dict[str, float]:
    """r_ψ's ``scores`` of images against their truth rows (n, 2): the pair agreement with the oracle's rule
    (over up to ``pairs`` random pairs the rule decides; a tie ½) and, given the truth potential's
    ``scale``, Spearman's ρ with λ·p(s) (λ does not change ranks). Empty with fewer than 2 images."""
    from common.algo.pbrs import truth_progress

    n = len(scores)
    if n < 2:
        return {}
    rng = np.random.default_rng(seed)
    a, b = rng.integers(0, n, size=(2, pairs))
    keep = a != b
    a, b = a[keep], b[keep]
    rows = [(i, j, y) for i, j, y in zip(a, b, pair_truth(truth[a], truth[b], same_state_tol))
            if y is not None and y != NO_PREFERENCE]
    out = {}
    if rows:
        i, j, y = (np.asarray(c, np.int64) for c in zip(*rows))
        out[TRUTH_AGREEMENT] = heldout_accuracy(scores, i, j, y)
    if len(scale) == 2:
        out[TRUTH_SPEARMAN] = spearman(scores, truth_progress(truth, scale))
    return {k: v for k, v in out.items() if np.isfinite(v)}


@torch.no_grad()
def preference_scores(model: nn.Module, images: np.ndarray, device: str = "cpu", batch: int = 256) -> np.ndarray:
    """r_ψ(I) for each uint8 image (N, H, W, 3), in eval mode (BatchNorm of ResNet-18 uses its running
    statistics), without gradients; the model's train/eval mode is restored afterwards."""
    was_training = model.training
    model.eval()
    try:
        out = np.empty(len(images), np.float64)
        for k in range(0, len(images), batch):
            x = torch.from_numpy(np.ascontiguousarray(images[k:k + batch])).to(device)
            out[k:k + len(x)] = model(x).double().cpu().numpy()
        return out
    finally:
        model.train(was_training)


# ----------------------------------------------------------------------------- the held-out trajectory
@dataclass
class ExpertTrajectory:
    images: np.ndarray               # (n, H, W, 3) uint8, I(s_t) for the kept t
    steps: np.ndarray                # (n,) the step index t of each image (0: the reset image)
    truths: list[dict[str, float]]   # the env's truth at each kept image
    reached_goal: bool               # the expert succeeded before the episode ended
    length: int                      # env steps rolled out
    render_s: float                  # wall time of building the env and rolling it out


def render_expert_trajectory(task, image_size: int, seed: int, *, shadows: bool = False,
                             max_images: int = MAX_IMAGES, noise: float = 0.0) -> ExpertTrajectory:
    """Roll the scripted expert from ``reset`` until it first reaches the goal (or the episode ends),
    rendering every state as the actors do (TaskEnv's camera, markers hidden); keep at most
    ``max_images`` images, evenly spaced in time, the first (reset) and last always among them. ``noise``:
    the standard deviation of Gaussian noise added to each expert action (clipped to the action space)."""
    from common.envs import TaskEnv  # MuJoCo and the simulators load here, not on import

    t0 = time.perf_counter()
    images, truths = [], []
    reached = False
    rng = np.random.default_rng(seed)
    with TaskEnv(task, image_size=image_size, seed=seed, render=True, shadows=shadows) as env:
        obs, image, truth = env.reset()
        images.append(image)
        truths.append(truth)
        for _ in range(env.spec.episode_steps):
            action = env.expert_action(obs)
            if noise > 0:
                action = np.clip(action + rng.normal(0.0, noise, action.shape), -1.0, 1.0)
            step = env.step(action)
            obs = step.obs
            images.append(step.image)
            truths.append(step.truth)
            if step.success:
                reached = True
                break
    length = len(images) - 1
    keep = np.unique(np.round(np.linspace(0, length, min(max_images, length + 1))).astype(np.int64))
    return ExpertTrajectory(images=np.stack([images[k] for k in keep]), steps=keep,
                            truths=[truths[k] for k in keep], reached_goal=reached, length=length,
                            render_s=time.perf_counter() - t0)


@dataclass
class DemoPool:
    """Frames of noisy scripted-expert episodes that label rounds draw a share of their pairs from
    (``potential.demo_episodes``; ours): never SAC's data, only what the labeler is asked about."""
    images: np.ndarray               # (n, H, W, 3) uint8
    truth: np.ndarray                # (n, 2) float32: each frame's truth vector, as chunks carry it
    episodes: int
    reached_goal: int                # of the episodes, how many reached the goal
    render_s: float
    episode_of: np.ndarray | None = None   # (n,) each frame's episode (frames in order within one)

    @classmethod
    def from_config(cls, cfg) -> DemoPool:
        """``potential.demo_episodes`` episodes of the run's task with action noise ``potential.demo_noise``,
        seeds run.seed + DEMO_SEED_OFFSET + k (no actor's, not the held-out trajectory's); every frame kept.
        NoExpert where the task has no scripted expert."""
        p = cfg.potential
        trajectories = [render_expert_trajectory(cfg.task_spec(), cfg.env.image_size, cfg.run.seed + DEMO_SEED_OFFSET + k,
                                                 shadows=cfg.env.shadows, max_images=10**6, noise=p.demo_noise)
                        for k in range(p.demo_episodes)]
        return cls(images=np.concatenate([t.images for t in trajectories]),
                   truth=np.array([truth_vector(tr) for t in trajectories for tr in t.truths], np.float32),
                   episodes=len(trajectories), reached_goal=sum(t.reached_goal for t in trajectories),
                   render_s=sum(t.render_s for t in trajectories),
                   episode_of=np.concatenate([np.full(len(t.images), k) for k, t in enumerate(trajectories)]))

    def choose(self, n: int, share: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Which of ``n`` frames a demo frame replaces (each with probability ``share``) and which demo frame
        each of them gets, drawn uniformly: ``mix`` without the images, so a caller can skip drawing the
        frames that will be replaced."""
        take = rng.random(n) < share
        return take, rng.integers(0, len(self.images), int(take.sum()))

    def put(self, images: np.ndarray, truth: np.ndarray, take: np.ndarray,
            k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Copies of ``images`` and ``truth`` with the rows ``take`` marks replaced by demo frames ``k``."""
        images, truth = images.copy(), truth.copy()
        images[take], truth[take] = self.images[k], self.truth[k]
        return images, truth

    def mix(self, images: np.ndarray, truth: np.ndarray, share: float,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, int]:
        """``images`` and ``truth`` with each frame replaced, with probability ``share``, by a demo frame drawn
        uniformly; and how many were."""
        take, k = self.choose(len(images), share, rng)
        return (*self.put(images, truth, take, k), int(take.sum()))

    def choose_pairs(self, n: int, share: float, rng: np.random.Generator, window: int = 0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Which of ``n`` pairs two demo frames replace whole (each with probability ``share``), and the demo
        frames of each side: both uniform over the pool (``window`` 0), or the first uniform and the second
        1 to ``window`` steps from it in the same episode (``potential.demo_pair_window``)."""
        take = rng.random(n) < share
        m = int(take.sum())
        k0 = rng.integers(0, len(self.images), m)
        if window <= 0:
            return take, k0, rng.integers(0, len(self.images), m)
        if self.episode_of is None:
            raise ValueError("demo_pair_window needs each frame's episode (DemoPool.episode_of)")
        ep = self.episode_of
        first = np.searchsorted(ep, ep[k0], side="left")          # the episode's frames: [first, last]
        last = np.searchsorted(ep, ep[k0], side="right") - 1
        step = rng.integers(1, window + 1, m) * rng.choice(np.array([-1, 1]), m)
        k1 = np.where((k0 + step < first) | (k0 + step > last), k0 - step, k0 + step)   # the other way at an end
        return take, k0, np.clip(k1, first, last)

    def mix_pairs(self, images0: np.ndarray, truth0: np.ndarray, images1: np.ndarray, truth1: np.ndarray,
                  share: float, rng: np.random.Generator, window: int = 0
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """The pairs with each one replaced whole, with probability ``share``, by two demo frames (both further
        along than exploration gets, so the label orders the object's phase; ``choose_pairs`` says how they
        are drawn); and how many were."""
        take, k0, k1 = self.choose_pairs(len(images0), share, rng, window)
        return (*self.put(images0, truth0, take, k0), *self.put(images1, truth1, take, k1), int(take.sum()))


class PhiQuality:
    """The held-out images and their truth; ``score(model)`` the two metrics for one r_ψ."""

    def __init__(self, images: np.ndarray, steps: Sequence[int], truths: Sequence[Mapping[str, float]], *,
                 same_state_tol: float | Sequence[float] = 1e-3, max_pairs: int = MAX_PAIRS, seed: int = 0, lam: float = 0.9):
        if not (len(images) == len(steps) == len(truths)):
            raise ValueError(f"{len(images)} images, {len(steps)} steps and {len(truths)} truths")
        self.images = np.ascontiguousarray(images)
        self.steps = np.asarray(steps, np.int64)          # progress along the trajectory
        self.truths = list(truths)                        # each image's truth (obj_to_goal, grip_to_obj)
        obj = np.array([float(t["obj_to_goal"]) for t in self.truths])
        self.moved = object_decides(obj, obj[:1], same_state_tol) if len(obj) else np.zeros(0, bool)   # its phase
        self.i, self.j, self.y = truth_pairs(truths, same_state_tol=same_state_tol, max_pairs=max_pairs, seed=seed)
        self.ceiling = spearman(truth_wins(truths, same_state_tol=same_state_tol), self.steps)   # ρ of the rule itself
        self.trajectory: ExpertTrajectory | None = None   # how it was made, when from the expert
        self.lam = lam                                    # λ of Φ = λσ(r_ψ), for the saturation figures

    @classmethod
    def from_expert(cls, task, image_size: int, seed: int, *, shadows: bool = False,
                    same_state_tol: float | Sequence[float] = 1e-3, max_images: int = MAX_IMAGES,
                    max_pairs: int = MAX_PAIRS, lam: float = 0.9) -> PhiQuality:
        """``task``: a name or a ``TaskSpec`` (a run's, ``cfg.task_spec()``)."""
        traj = render_expert_trajectory(task, image_size, seed, shadows=shadows, max_images=max_images)
        task = getattr(task, "name", task)
        q = cls(traj.images, traj.steps, traj.truths, same_state_tol=same_state_tol, max_pairs=max_pairs, seed=seed,
                lam=lam)
        q.trajectory = traj
        log.info("held-out expert trajectory for Φ quality: %s seed %d, %d env steps (%s), %d images of %d px, "
                 "%d labelled pairs; the oracle rule's own progress ρ (the ceiling) %.2f; rendered in %.2fs", task,
                 seed, traj.length, "reached the goal" if traj.reached_goal else "did NOT reach the goal",
                 len(traj.images), image_size, len(q.y), q.ceiling, traj.render_s)
        if not traj.reached_goal:
            log.warning("the scripted expert did not reach the goal of %s within an episode: the held-out "
                        "trajectory's progress is not a full success", task)
        return q

    @classmethod
    def from_config(cls, cfg) -> PhiQuality:
        """The run's held-out trajectory: its task, image size and shadows, seed run.seed + 10,000
        (no actor's), the labeler's same-state tolerance for the truth."""
        return cls.from_expert(cfg.task_spec(), cfg.env.image_size, cfg.run.seed + HELDOUT_SEED_OFFSET,
                               shadows=cfg.env.shadows, same_state_tol=cfg.labeler.same_state,
                               lam=cfg.potential.lam)

    def metrics(self, scores: Sequence[float] | np.ndarray) -> dict[str, float]:
        """Both metrics for r_ψ's scores on the held-out images (NaN where undefined), and its saturation."""
        scores = np.asarray(scores, np.float64)
        out = {SPEARMAN: spearman(scores, self.steps),                    # ρ(r_ψ, t) = ρ(Φ, t)
               ACCURACY: heldout_accuracy(scores, self.i, self.j, self.y),
               **saturation(scores, self.lam)}
        for key, keep in ((SPEARMAN_APPROACH, ~self.moved), (SPEARMAN_OBJECT, self.moved)):
            out[key] = spearman(scores[keep], self.steps[keep]) if keep.sum() >= PHASE_MIN_FRAMES else float("nan")
        return out

    def score(self, model: nn.Module | Callable[[np.ndarray], np.ndarray], device: str = "cpu") -> dict[str, float]:
        """Both metrics for a preference model r_ψ (an nn.Module, or any function images → scores)."""
        if isinstance(model, nn.Module):
            scores = preference_scores(model, self.images, device)
        else:
            scores = np.asarray(model(self.images), np.float64)
        return self.metrics(scores)
