"""Potential-based reward shaping (paper Eq. 1, 2 and 5).

    Φ(s)  = 0                    if s is terminal
          = λ σ(r_ψ(s))          otherwise                         (Eq. 5)
    F     = γ Φ(s') − Φ(s)                                          (Eq. 1)
    R'    = R + F                                                   (Eq. 2)

With λ < 1 (the goal reward) the shaped goal reward stays positive.
"""

from __future__ import annotations

import numpy as np


def sigmoid(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return np.where(x >= 0, 1.0 / (1.0 + np.exp(-np.abs(x))), np.exp(-np.abs(x)) / (1.0 + np.exp(-np.abs(x))))


def potential(preference_logit: np.ndarray, lam: float, terminal: np.ndarray | bool = False) -> np.ndarray:
    """Φ = λσ(r_ψ), and 0 at terminal states (Eq. 5)."""
    phi = lam * sigmoid(preference_logit)
    return np.where(np.asarray(terminal, dtype=bool), 0.0, phi).astype(np.float32)


def shaped_reward(reward: np.ndarray, phi_s: np.ndarray, phi_next: np.ndarray, gamma: float) -> np.ndarray:
    """R' = R + γΦ(s') − Φ(s) (Eq. 1, 2). ``phi_next`` must already be 0 where s' is terminal."""
    return (np.asarray(reward, np.float32) + np.float32(gamma) * np.asarray(phi_next, np.float32)
            - np.asarray(phi_s, np.float32)).astype(np.float32)


# ----------------------------------------------------------------------------- the truth potential (ours)
# Φ_truth = λ·p(s) for the ``pbrs-truth`` method: the same privileged distances the paper's oracle reads
# (obj_to_goal, grip_to_obj), turned into a progress measure p ∈ [0, 1]. Not in the paper: an upper bound
# on what a learned Φ can give, and the reference a learned Φ is scored against (docs/fidelity.md).
OBJECT_WEIGHT = 0.75     # the object's share of p; the gripper's is 1 − OBJECT_WEIGHT


def truth_progress(truth: np.ndarray, scale: tuple[float, float] | np.ndarray) -> np.ndarray:
    """p(s) = ¾·(1 − min(1, obj_to_goal / D_obj)) + ¼·(1 − min(1, grip_to_obj / D_grip)) for each row
    of ``truth`` (n, 2) = [obj_to_goal, grip_to_obj]; (D_obj, D_grip) = ``scale``, the mean distances
    at reset (``common.envs.measure_truth_scale``).

    The object comes first, as in the oracle's rule: moving the object all the way to its goal (¾)
    outweighs any gripper position (¼), and with the object untouched p rises as the gripper nears it.
    A distance beyond its reset mean counts as no progress (p's term is 0). Unlike the rule's
    lexicographic order, p is one number, so it can be a potential; it is a pure function of the state."""
    t = np.asarray(truth, np.float64).reshape(-1, 2)
    d_obj, d_grip = (float(v) for v in scale)
    if not (d_obj > 0 and d_grip > 0):
        raise ValueError(f"truth scale must be two distances > 0, got {tuple(scale)}")
    obj = 1.0 - np.clip(t[:, 0] / d_obj, 0.0, 1.0)
    grip = 1.0 - np.clip(t[:, 1] / d_grip, 0.0, 1.0)
    return OBJECT_WEIGHT * obj + (1.0 - OBJECT_WEIGHT) * grip


class TruthPotential:
    """Φ(s) = λ·p(s) over truth rows (n, 2) — the ``pbrs-truth`` method's fixed potential (Eq. 5 with p in
    place of σ(r_ψ)); in [0, λ]. The replay calls it on each transition's truth instead of its image."""

    def __init__(self, lam: float, scale: tuple[float, float] | np.ndarray):
        self.lam, self.scale = float(lam), tuple(float(v) for v in scale)
        truth_progress(np.zeros((1, 2)), self.scale)        # refuses a bad scale now, not at the first chunk

    def __call__(self, truth: np.ndarray) -> np.ndarray:
        return (self.lam * truth_progress(truth, self.scale)).astype(np.float32)
