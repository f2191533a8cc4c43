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
