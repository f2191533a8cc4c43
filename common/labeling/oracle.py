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
decide; when that is also within the tolerance there is no preference. The tolerance is one number for
both keys (``labeler.same_state_tol``), or two: ``labeler.grip_tol`` sets the gripper's alone (``SameState``).

Noise (``OracleNoise``), applied per label in this order, with two uniform draws u₁, u₂ per
label (always both, so a label's randomness does not depend on the one before it):
  1. u₁ < no_preference_rate                           → −1  (a "no difference" answer)
  2. u₁ < no_preference_rate + order_bias              → 1   ("the second image", whatever it
                                                              shows: Ovis2's ≥ 80 % habit)
  3. u₁ < no_preference_rate + order_bias + first_image_bias  → 0   ("the first image" regardless:
                                                              Qwen3-VL's lean on two Kitchen tasks)
  4. otherwise the ground-truth label y; if y ∈ {0, 1} and u₂ < 1 − accuracy it is flipped to
     1 − y (the paper's ablation: "labels are randomly flipped with a chance of (1 − a)");
     a ground-truth −1 stays −1.
With the defaults (accuracy 1, no bias, no no-preference answers) the oracle is the rule.

A simulated VLM calibrated to label statistics (``noise_from_stats``; the paper's Table 1 as
``TABLE1`` / ``table1_noise(task)``, ``labeler.profile=table1``). The statistics are those of the
paper's protocol: every ordered pair of a set of images, both orders, so on the pairs whose states
differ the truth is y = 0 for one half and y = 1 for the other. Write P₁, P₂, P_N for the fractions
answering image 1, image 2 and no preference, and A for the accuracy among the answered (0/1)
labels. With noise (r = no_preference_rate, b₂ = order_bias, b₁ = first_image_bias, a = accuracy)
and h = 1 − r − b₁ − b₂ the honest share:

    P_N = r
    P₂  = b₂ + h/2          (an honest answer is "image 2" when y = 1 and right, or y = 0 and wrong:
    P₁  = b₁ + h/2           a/2 + (1 − a)/2 = 1/2 of them, whatever a is)
    A·(1 − r) = (b₁ + b₂)/2 + h·a     (a biased answer is right for the half of pairs whose truth
                                       it happens to name)

Only b₂ − b₁ = P₂ − P₁ is identified, so the smaller bias is 0 (the least noise that explains the
numbers): b₂ = max(0, P₂ − P₁), b₁ = max(0, P₁ − P₂), r = P_N, h = 1 − r − |P₂ − P₁|, and
a = (A·(1 − r) − |P₂ − P₁|/2) / h. Statistics no a ∈ [0, 1] explains are refused. (The paper's
sets also hold the 100 pairs of an image with itself, truth −1, 1 % of them; a VLM answering those
0/1 counts them wrong. The calibration ignores them: it targets pairs whose states differ.)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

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


class SameState(NamedTuple):
    """The rule's two tolerances (metres): within ``obj`` the object is in the same state, within ``grip`` the
    gripper is. ``labeler.same_state_tol`` sets both, ``labeler.grip_tol`` the gripper's alone (ours: the paper
    gives no tolerance; docs/fidelity.md)."""
    obj: float
    grip: float


def same_state(tol: float | Sequence[float]) -> SameState:
    """``tol`` as a validated SameState: one number for both keys, or an (obj, grip) pair."""
    pair = (tol, tol) if isinstance(tol, (int, float, np.floating, np.integer)) else tuple(tol)
    if len(pair) != 2 or not all(isinstance(t, (int, float, np.floating, np.integer)) and not isinstance(t, bool)
                                 and math.isfinite(t) and t >= 0 for t in pair):
        raise ValueError(f"same_state_tol must be a finite number >= 0 or an (object, gripper) pair of them, "
                         f"got {tol!r}")
    return SameState(float(pair[0]), float(pair[1]))


def object_decides(obj0, obj1, same_state_tol: float | Sequence[float]):
    """Whether the rule's first key decides a pair: the object's distance to its goal differs by more than
    the object's tolerance between the two frames (scalars or arrays of obj_to_goal). ``preference``'s first
    test, and what labels/object_decided_share and the Φ-phase split count."""
    return abs(obj0 - obj1) > same_state(same_state_tol).obj


def preference(truth0: Mapping[str, float], truth1: Mapping[str, float], *,
               same_state_tol: float | Sequence[float] = 1e-3) -> int:
    """Ground-truth label for (image 1 = truth0, image 2 = truth1): 0, 1 or NO_PREFERENCE."""
    tol = same_state(same_state_tol)
    obj0, grip0 = _check_truth(truth0, "truth0")
    obj1, grip1 = _check_truth(truth1, "truth1")
    if object_decides(obj0, obj1, tol):      # the object moved: its state decides
        return 0 if obj0 < obj1 else 1
    if abs(grip0 - grip1) > tol.grip:        # same object state: the gripper decides
        return 0 if grip0 < grip1 else 1
    return NO_PREFERENCE


def pair_truth(truth0, truth1, same_state_tol: float | Sequence[float]) -> list[int | None]:
    """Each pair's ground-truth label under the oracle's rule (``preference``), with the run's
    ``labeler.same_state`` (no default: every reader passes the run's); None for a pair whose truth is no
    distance (a VLM run that recorded none: NaN). The one definition the trainer's and the labeler's
    truth agreement, the label study and both label pictures use."""
    out: list[int | None] = []
    for a, b in zip(truth0, truth1):
        try:
            out.append(preference(truth_mapping(a), truth_mapping(b), same_state_tol=same_state_tol))
        except ValueError:
            out.append(None)
    return out


@dataclass(frozen=True)
class OracleNoise:
    accuracy: float = 1.0            # a: each 0/1 label flipped with probability 1 − a
    order_bias: float = 0.0          # probability of answering 1 ("second image") regardless
    no_preference_rate: float = 0.0  # probability of answering −1 regardless
    first_image_bias: float = 0.0    # probability of answering 0 ("first image") regardless

    def __post_init__(self) -> None:
        for name in ("accuracy", "order_bias", "no_preference_rate", "first_image_bias"):
            value = getattr(self, name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
                raise ValueError(f"OracleNoise.{name} must be a number in [0, 1], got {value!r}")
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"OracleNoise.{name} must be in [0, 1], got {value!r}")
        if self.order_bias + self.no_preference_rate + self.first_image_bias > 1.0 + 1e-12:
            raise ValueError("OracleNoise.order_bias + OracleNoise.no_preference_rate (+ first_image_bias) must "
                             f"be <= 1, got {self.order_bias} + {self.no_preference_rate} + {self.first_image_bias}")


def noise_from_stats(prefers_1: float, prefers_2: float, no_preference: float, accuracy: float) -> OracleNoise:
    """The noise whose labels have these statistics on an order-balanced pair set (algebra: module
    docstring). The first three are counts or fractions (normalised by their sum); ``accuracy`` is
    among the answered labels, as the paper's Table 1 reports it."""
    total = prefers_1 + prefers_2 + no_preference
    if min(prefers_1, prefers_2, no_preference) < 0 or total <= 0 or not 0.0 <= accuracy <= 1.0:
        raise ValueError(f"label statistics must be counts >= 0 with a positive sum and an accuracy in [0, 1], "
                         f"got {prefers_1}, {prefers_2}, {no_preference}, {accuracy}")
    p1, p2, r = prefers_1 / total, prefers_2 / total, no_preference / total
    skew = abs(p2 - p1)
    honest = 1.0 - r - skew
    if honest <= 1e-12:
        raise ValueError(f"every label is explained by bias alone (P1 {p1:.3f}, P2 {p2:.3f}, no preference "
                         f"{r:.3f}): no accuracy can be calibrated")
    a = (accuracy * (1.0 - r) - skew / 2) / honest
    if not -1e-9 <= a <= 1 + 1e-9:
        raise ValueError(f"no accuracy a in [0, 1] gives these statistics (a would be {a:.3f}): accuracy "
                         f"{accuracy} with {p2:.3f} / {p1:.3f} answering image 2 / image 1")
    return OracleNoise(accuracy=min(1.0, max(0.0, a)), order_bias=max(0.0, p2 - p1),
                       first_image_bias=max(0.0, p1 - p2), no_preference_rate=r)


# The paper's Table 1: (prefers image 1, prefers image 2, no preference, accuracy excl. no preference)
# over all 10,000 ordered pairs of 100 expert images per task — Ovis2-16B on Meta-World,
# Qwen3-VL-8B-Instruct on Franka Kitchen.
TABLE1: dict[str, tuple[int, int, int, float]] = {
    "button-press": (1906, 8094, 0, 0.594),
    "window-open": (639, 9361, 0, 0.547),
    "drawer-open": (567, 9335, 98, 0.477),
    "door-open": (1117, 8857, 26, 0.485),
    "microwave": (5436, 3951, 613, 0.753),
    "top-burner": (5356, 4081, 563, 0.702),
    "light-switch": (3703, 5590, 707, 0.604),
}


def table1_noise(task: str) -> OracleNoise:
    """The simulated VLM of the paper's Table 1 for ``task`` (``labeler.profile=table1``)."""
    if task not in TABLE1:
        raise ValueError(f"the paper's Table 1 has no row for task {task!r}; rows: {', '.join(TABLE1)}")
    return noise_from_stats(*TABLE1[task])


class Oracle:
    """Seeded, reproducible noisy oracle; see the module docstring for the exact noise order."""

    def __init__(self, noise: OracleNoise, seed: int, *, same_state_tol: float | Sequence[float] = 1e-3):
        if not isinstance(noise, OracleNoise):
            raise ValueError(f"noise must be an OracleNoise, got {type(noise).__name__}")
        self.noise = noise
        self.same_state_tol = same_state(same_state_tol)
        self.rng = np.random.default_rng(seed)

    def label(self, truth0: Mapping[str, float], truth1: Mapping[str, float]) -> int:
        y = preference(truth0, truth1, same_state_tol=self.same_state_tol)  # validates first
        u_answer, u_flip = self.rng.random(2)
        n = self.noise
        if u_answer < n.no_preference_rate:
            return NO_PREFERENCE
        if u_answer < n.no_preference_rate + n.order_bias:
            return 1
        if u_answer < n.no_preference_rate + n.order_bias + n.first_image_bias:
            return 0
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


# ----------------------------------------------------------------------------- labeler.profile / labeler.stats

NOISE_FIELDS = ("accuracy", "order_bias", "no_preference_rate", "first_image_bias")


def calibrated_noise(lab, task: str):
    """The oracle noise of ``labeler.profile`` / ``labeler.stats`` for ``task``, or None; a ValueError
    when the combination is wrong (a VLM backend, both set, or hand-set noise fields beside them)."""
    if lab.profile == "none" and lab.stats is None:
        return None
    what = "labeler.profile" if lab.profile != "none" else "labeler.stats"
    if lab.backend != "oracle":
        raise ValueError(f"{what} calibrates the oracle backend; labeler.backend is {lab.backend!r}")
    if lab.profile != "none" and lab.stats is not None:
        raise ValueError("labeler.profile and labeler.stats both set: give one")
    # (against the defaults, not the fields set: a service reads its run's whole config back from disk)
    hand_set = [f for f in NOISE_FIELDS if getattr(lab, f) != type(lab).model_fields[f].default]
    if hand_set:
        raise ValueError(f"{what} sets the oracle's noise; do not set labeler.{hand_set[0]} too")
    if lab.stats is not None:
        if len(lab.stats) != 4:
            raise ValueError("labeler.stats must be [prefers image 1, prefers image 2, no preference, accuracy], "
                             f"got {len(lab.stats)} numbers")
        return noise_from_stats(*lab.stats)
    return table1_noise(task)
