"""The paper's oracle labeler (Sec. "Ablation of VLM preference label accuracy", Appendix
"ground truth preference labels"), with the noise a scripted teacher needs to stand in for a VLM.

Label convention (Sec. "Preference-based learning", prompt templates): for a pair
(image 1, image 2) = (σ⁰, σ¹)

    0   the goal is better achieved in image 1 (``truth0``)
    1   the goal is better achieved in image 2 (``truth1``)
   −1   no preference

Ground-truth rule (``preference``): the state of the target object comes first — the smaller
object-to-goal distance is better; only when the object is in the same state in both images
(|Δ obj_to_goal| ≤ ``same_state_tol``) does the smaller gripper-to-object (handle) distance
decide; when that is also within the tolerance there is no preference.

Noise (``OracleNoise``), applied per label in this order, with two uniform draws u₁, u₂ per
label (always both, so a label's randomness does not depend on the one before it):
  1. u₁ < no_preference_rate                           → −1  (a "no difference" answer)
  2. u₁ < no_preference_rate + order_bias              → 1   ("the second image", whatever it
                                                              shows: Ovis2's ≥ 80 % habit)
  3. otherwise the ground-truth label y; if y ∈ {0, 1} and u₂ < 1 − accuracy it is flipped to
     1 − y (the paper's ablation: "labels are randomly flipped with a chance of (1 − a)");
     a ground-truth −1 stays −1.
With the defaults (accuracy 1, no bias, no no-preference answers) the oracle is the rule.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

NO_PREFERENCE = -1
TRUTH_KEYS = ("obj_to_goal", "grip_to_obj")


def truth_vector(truth: Mapping[str, float]) -> list[float]:
    """The privileged state as the 2-vector messages carry (TRUTH_KEYS order)."""
    return [float(truth[k]) for k in TRUTH_KEYS]


def truth_mapping(vector: Sequence[float]) -> dict[str, float]:
    """The inverse of ``truth_vector``."""
    return dict(zip(TRUTH_KEYS, map(float, vector)))


def _check_truth(truth: Mapping[str, float], which: str) -> tuple[float, float]:
    if not isinstance(truth, Mapping):
        raise ValueError(f"{which} must be a mapping with keys {TRUTH_KEYS}, "
                         f"got {type(truth).__name__}")
    values = []
    for key in TRUTH_KEYS:
        if key not in truth:
            raise ValueError(f"{which} is missing {key!r} (needs {', '.join(TRUTH_KEYS)}; "
                             f"has {', '.join(map(str, truth)) or 'nothing'})")
        raw = truth[key]
        try:
            value = float(raw)
        except (TypeError, ValueError):
            raise ValueError(f"{which}[{key!r}] must be a number, got {raw!r}") from None
        if isinstance(raw, (bool, np.bool_)) or not math.isfinite(value):
            raise ValueError(f"{which}[{key!r}] must be a finite number, got {raw!r}")
        values.append(value)
    return values[0], values[1]


def preference(truth0: Mapping[str, float], truth1: Mapping[str, float], *,
               same_state_tol: float = 1e-3) -> int:
    """Ground-truth label for (image 1 = truth0, image 2 = truth1): 0, 1 or NO_PREFERENCE."""
    if not (math.isfinite(same_state_tol) and same_state_tol >= 0):
        raise ValueError(f"same_state_tol must be a finite number >= 0, got {same_state_tol!r}")
    obj0, grip0 = _check_truth(truth0, "truth0")
    obj1, grip1 = _check_truth(truth1, "truth1")
    if abs(obj0 - obj1) > same_state_tol:        # the object moved: its state decides
        return 0 if obj0 < obj1 else 1
    if abs(grip0 - grip1) > same_state_tol:      # same object state: the gripper decides
        return 0 if grip0 < grip1 else 1
    return NO_PREFERENCE


@dataclass(frozen=True)
class OracleNoise:
    accuracy: float = 1.0            # a: each 0/1 label flipped with probability 1 − a
    order_bias: float = 0.0          # probability of answering 1 ("second image") regardless
    no_preference_rate: float = 0.0  # probability of answering −1 regardless

    def __post_init__(self) -> None:
        for name in ("accuracy", "order_bias", "no_preference_rate"):
            value = getattr(self, name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
                raise ValueError(f"OracleNoise.{name} must be a number in [0, 1], got {value!r}")
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"OracleNoise.{name} must be in [0, 1], got {value!r}")
        if self.order_bias + self.no_preference_rate > 1.0 + 1e-12:
            raise ValueError("OracleNoise.order_bias + OracleNoise.no_preference_rate must be <= 1, "
                             f"got {self.order_bias} + {self.no_preference_rate}")


class Oracle:
    """Seeded, reproducible noisy oracle; see the module docstring for the exact noise order."""

    def __init__(self, noise: OracleNoise, seed: int, *, same_state_tol: float = 1e-3):
        if not isinstance(noise, OracleNoise):
            raise ValueError(f"noise must be an OracleNoise, got {type(noise).__name__}")
        if not (math.isfinite(same_state_tol) and same_state_tol >= 0):
            raise ValueError(f"same_state_tol must be a finite number >= 0, got {same_state_tol!r}")
        self.noise = noise
        self.same_state_tol = float(same_state_tol)
        self.rng = np.random.default_rng(seed)

    def label(self, truth0: Mapping[str, float], truth1: Mapping[str, float]) -> int:
        y = preference(truth0, truth1, same_state_tol=self.same_state_tol)  # validates first
        u_answer, u_flip = self.rng.random(2)
        n = self.noise
        if u_answer < n.no_preference_rate:
            return NO_PREFERENCE
        if u_answer < n.no_preference_rate + n.order_bias:
            return 1
        if y != NO_PREFERENCE and u_flip < 1.0 - n.accuracy:
            return 1 - y
        return y

    def label_batch(self, pairs: Sequence[tuple[Mapping[str, float], Mapping[str, float]]]) -> list[int]:
        """Labels for many pairs; the same as calling ``label`` on each in order. A malformed
        pair raises ValueError before any label of the batch is drawn."""
        for i, pair in enumerate(pairs):
            try:
                truth0, truth1 = pair
            except (TypeError, ValueError):
                raise ValueError(f"pair {i} must be (truth0, truth1), got {pair!r}") from None
            try:
                _check_truth(truth0, "truth0")
                _check_truth(truth1, "truth1")
            except ValueError as e:
                raise ValueError(f"pair {i}: {e}") from None
        return [self.label(t0, t1) for t0, t1 in pairs]
