"""The labeler's one interface: a batch of image pairs in, labels y ∈ {0, 1, −1} out.

Backends live behind ``LabelBackend``; the labeler service, the potential trainer and the
messages do not change when one is added. The oracle sees only the privileged ground truth;
a VLM backend must see only the images and the goal text.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from common.labeling.oracle import NOISE_FIELDS, Oracle, OracleNoise, calibrated_noise, truth_mapping

if TYPE_CHECKING:
    from common.config import LabelerSettings


@dataclass
class PairBatch:
    """M pairs to label, possibly from several runs at once."""

    goal: list[str]
    images0: np.ndarray          # (m, H, W, 3) uint8 — "Image 1"
    images1: np.ndarray          # (m, H, W, 3) uint8 — "Image 2"
    truth0: np.ndarray           # (m, 2) privileged [obj_to_goal, grip_to_obj]; oracle only
    truth1: np.ndarray
    task: list[str] = field(default_factory=list)   # per pair: picks the prompt template (VLM backends)
    run: list[str] = field(default_factory=list)    # per pair: the asking run (logs, metrics)


@dataclass
class Labels:
    labels: list[int]
    answers: list[str] = field(default_factory=list)   # the full VLM answer per pair (VLM backends)
    parsed: list[bool] = field(default_factory=list)   # False: the answer held no label (sent as −1); empty: all parsed
    cached: list[bool] = field(default_factory=list)   # True: from the label cache, the backend was not asked
    failed: list[bool] = field(default_factory=list)   # True: the backend could not answer this pair (also "no label")


class LabelBackend(Protocol):
    name: str
    uses_truth: bool       # False (every VLM backend): the labeler passes NaN for truth0/truth1

    def label(self, batch: PairBatch) -> Labels: ...


class OracleBackend:
    """The paper's oracle: object-to-goal first, gripper-to-object when the object has not moved,
    each label flipped with probability 1 − a (plus optional order bias / no-preference noise)."""

    name = "oracle"
    uses_truth = True      # the only backend that is given the privileged state

    def __init__(self, settings: LabelerSettings):
        self.settings = settings
        self.calibrated = settings.profile != "none" or settings.stats is not None
        noise = OracleNoise(**{f: getattr(settings, f) for f in NOISE_FIELDS})
        self.oracle = Oracle(noise, seed=settings.seed, same_state_tol=settings.same_state)
        self._per_task: dict[str, Oracle] = {}      # labeler.profile: each task its simulated VLM

    def _oracle(self, task: str) -> Oracle:
        if task not in self._per_task:
            s = self.settings
            seed = [s.seed, int.from_bytes(hashlib.sha256(task.encode()).digest()[:4], "little")]
            self._per_task[task] = Oracle(calibrated_noise(s, task), seed=seed, same_state_tol=s.same_state)
        return self._per_task[task]

    def label(self, batch: PairBatch) -> Labels:
        pairs = [(truth_mapping(a), truth_mapping(b)) for a, b in zip(batch.truth0, batch.truth1)]
        if not self.calibrated:
            return Labels(self.oracle.label_batch(pairs))
        tasks = batch.task or [""] * len(pairs)
        labels = [0] * len(pairs)
        for task in dict.fromkeys(tasks):           # each task's pairs, in order, from its own oracle
            idx = [i for i, t in enumerate(tasks) if t == task]
            for i, y in zip(idx, self._oracle(task).label_batch([pairs[i] for i in idx])):
                labels[i] = y
        return Labels(labels)
