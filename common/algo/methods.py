"""The four methods of the paper and a fifth of ours, in one table: everything any service needs to know about a method.

  sparse    the goal reward r only (Table 3: 1M replay)
  dense     the environment's hand-designed reward (Meta-World's own; Kitchen: −distances)
  rl-vlm-f  r + σ(r_ψ(I(s'))): the learned reward used directly (RL-VLM-F, Wang et al. 2024)
  vlm-pbrs  R' = r + γΦ(s') − Φ(s), Φ = λσ(r_ψ) (Eq. 1, 2, 5): the paper's method
  pbrs-truth  the same shaping with Φ = λ·p(s), p a progress measure from the privileged truth the oracle
            reads (common/algo/pbrs.py ``truth_progress``): no labeler, no r_ψ. Ours, not the paper's: the upper
            bound that says whether a learned Φ is the bottleneck or shaping does not help at a budget

Adding a baseline is one row here (plus, for a new reward mode, its branch in ReplayBuffer.sample).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class Method:
    name: str
    uses_labels: bool              # learns r_ψ from preference labels: images, a labeler, a trainer
    reward_mode: str               # what ReplayBuffer.sample returns as reward (common/data/replay.py)
    # Φ = λσ(r_ψ) | the reward σ(r_ψ) | no potential | Φ = λ·p(truth), no r_ψ (common/algo/pbrs.py TruthPotential)
    potential_scale: Literal["lambda", "one", "none", "truth"]
    replay_capacity: int           # Table 3's default replay size for the method
    summary: str


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("sparse", False, "sparse", "none", 1_000_000, "the sparse goal reward only"),
    Method("dense", False, "dense", "none", 1_000_000, "the environment's dense reward"),
    Method("rl-vlm-f", True, "learned", "one", 200_000, "r + σ(r_ψ(s')) used directly as reward"),
    Method("vlm-pbrs", True, "pbrs", "lambda", 200_000, "r + γΦ(s') − Φ(s), Φ = λσ(r_ψ)"),
    # the replay of VLM-PBRS (Table 3), so that only Φ differs between the two
    Method("pbrs-truth", False, "pbrs", "truth", 200_000, "r + γΦ(s') − Φ(s), Φ = λ·p(truth): the upper bound"),
)}

MethodName = Literal["sparse", "dense", "rl-vlm-f", "vlm-pbrs", "pbrs-truth"]
assert set(MethodName.__args__) == set(METHODS), "MethodName and METHODS must list the same methods"


def method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; one of {', '.join(METHODS)}") from None


def potential_scale(name: str, lam: float) -> float:
    """The factor on σ(r_ψ) the learner stores per image: λ for VLM-PBRS (Eq. 5), 1 for RL-VLM-F."""
    scale = method(name).potential_scale
    if scale in ("none", "truth"):
        raise ValueError(f"method {name!r} learns no r_ψ")
    return lam if scale == "lambda" else 1.0
