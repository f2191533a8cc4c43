"""PBRS (Eq. 1, 2, 5) on hand-computed numbers."""

import math

import numpy as np
import pytest

from common.algo.pbrs import potential, shaped_reward


def test_potential_is_lambda_sigmoid_and_zero_at_terminal():
    logits = np.array([0.0, math.log(3.0), -math.log(3.0), 50.0])
    phi = potential(logits, lam=0.9, terminal=np.array([False, False, False, True]))
    # σ(0) = 1/2, σ(ln 3) = 3/4, σ(−ln 3) = 1/4; terminal → 0
    np.testing.assert_allclose(phi, [0.45, 0.675, 0.225, 0.0], rtol=1e-6)


def test_potential_stays_below_the_goal_reward():
    phi = potential(np.array([1e6, 30.0, -1e6]), lam=0.9)
    assert phi.max() <= 0.9 < 1.0
    assert phi.min() >= 0.0


def test_shaped_reward_hand_computed():
    # r = 0, Φ(s) = 0.225, Φ(s') = 0.675, γ = 0.99 → 0.99·0.675 − 0.225 = 0.44325
    assert shaped_reward(np.array([0.0]), np.array([0.225]), np.array([0.675]), 0.99)[0] == pytest.approx(0.44325)
    # goal step: r = 1, Φ(s) = 0.45, Φ(s') = 0.9·σ(ln 3) = 0.675 → 1 + 0.66825 − 0.45
    assert shaped_reward(np.array([1.0]), np.array([0.45]), np.array([0.675]), 0.99)[0] == pytest.approx(1.21825)


def test_shaped_goal_reward_stays_positive_with_lambda_below_one():
    # worst case for entering the goal: Φ(s) at its max λ, Φ(s') terminal = 0
    lam = 0.9
    assert shaped_reward(np.array([1.0]), np.array([lam]), np.array([0.0]), 0.99)[0] == pytest.approx(0.1)


def test_telescoping_return_differs_only_by_start_potential():
    """Σγ^t F_t = γ^T Φ(s_T) − Φ(s_0): with Φ(terminal) = 0 the shaped return is R − Φ(s_0)."""
    rng = np.random.default_rng(0)
    gamma, T = 0.99, 20
    phi = potential(rng.normal(size=T + 1), 0.9, terminal=np.r_[np.zeros(T, bool), True])
    r = rng.integers(0, 2, T).astype(np.float32)
    shaped = shaped_reward(r, phi[:-1], phi[1:], gamma)
    disc = gamma ** np.arange(T)
    assert float((disc * shaped).sum()) == pytest.approx(float((disc * r).sum() - phi[0]), abs=1e-5)
