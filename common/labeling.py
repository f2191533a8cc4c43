"""The labeler's one interface: a batch of image pairs in, labels y ∈ {0, 1, −1} out.

Backends live behind ``LabelBackend``; the labeler service, the potential trainer and the
messages do not change when one is added. The oracle sees only the privileged ground truth;
a VLM backend must see only the images and the goal text.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from common.config import LabelerSettings
from common.oracle import Oracle, OracleNoise


@dataclass
class PairBatch:
    """M pairs to label, possibly from several runs at once."""

    goal: list[str]
    images0: np.ndarray          # (m, H, W, 3) uint8 — "Image 1"
    images1: np.ndarray          # (m, H, W, 3) uint8 — "Image 2"
    truth0: np.ndarray           # (m, 2) privileged [obj_to_goal, grip_to_obj]; oracle only
    truth1: np.ndarray


@dataclass
class Labels:
    labels: list[int]
    answers: list[str] = field(default_factory=list)


class LabelBackend(Protocol):
    name: str

    def label(self, batch: PairBatch) -> Labels: ...


TRUTH_KEYS = ("obj_to_goal", "grip_to_obj")


class OracleBackend:
    """The paper's oracle: object-to-goal first, gripper-to-object when the object has not moved,
    each label flipped with probability 1 − a (plus optional order bias / no-preference noise)."""

    name = "oracle"

    def __init__(self, settings: LabelerSettings):
        noise = OracleNoise(accuracy=settings.accuracy, order_bias=settings.order_bias,
                            no_preference_rate=settings.no_preference_rate)
        self.oracle = Oracle(noise, seed=settings.seed, same_state_tol=settings.same_state_tol)

    def label(self, batch: PairBatch) -> Labels:
        pairs = [(dict(zip(TRUTH_KEYS, map(float, a))), dict(zip(TRUTH_KEYS, map(float, b))))
                 for a, b in zip(batch.truth0, batch.truth1)]
        return Labels(self.oracle.label_batch(pairs))


def make_backend(settings: LabelerSettings) -> LabelBackend:
    if settings.backend == "oracle":
        return OracleBackend(settings)
    raise ValueError(f"unknown labeler backend {settings.backend!r}; known: oracle")
