"""The evaluator's logic: when to evaluate, and the evaluation the paper reports.

The discounted return Σ_t γ^t r_t on the sparse ground-truth reward, averaged over episodes, and
the success rate (an episode succeeds if it reaches the goal state at any step), with the
deterministic policy. No rendering: the policy acts on the state vector.
"""

from __future__ import annotations

import numpy as np


class EvalSchedule:
    """An evaluation for the first policy at or past each multiple of ``every_steps`` env steps."""

    def __init__(self, every_steps: int):
        self.every_steps = every_steps
        self.next_at = every_steps
        self.count = 0

    def due(self, policy_env_steps: int) -> bool:
        return policy_env_steps >= self.next_at

    def done(self, policy_env_steps: int) -> None:
        self.count += 1
        self.next_at = (policy_env_steps // self.every_steps + 1) * self.every_steps


def evaluate(env, pi, episodes: int, gamma: float) -> dict[str, float]:
    """``episodes`` deterministic episodes of ``pi`` (an ``Actor``) in ``env`` (a ``TaskEnv``)."""
    returns, discounted, successes = [], [], []
    for _ in range(episodes):
        obs, _, _ = env.reset()
        ret = disc = 0.0
        success, t = False, 0
        while True:
            step = env.step(pi.act(obs, deterministic=True))
            ret += step.reward
            disc += gamma ** t * step.reward
            success |= bool(step.success)
            t += 1
            obs = step.obs
            if step.terminated or step.truncated:
                break
        returns.append(ret)
        discounted.append(disc)
        successes.append(success)
    return {"eval/return_discounted": float(np.mean(discounted)), "eval/return": float(np.mean(returns)),
            "eval/success_rate": float(np.mean(successes))}
