"""The evaluator's logic: which env steps are evaluated, and the evaluation the paper reports.

The learner hands out a policy snapshot at exactly each evaluation step (``eval_steps``: every
multiple of ``eval.every_steps`` up to the budget, and the budget itself), taken after the gradient
updates owed for the env steps up to it (common/cores/learner.py). The evaluator evaluates every
snapshot once, in order.

The evaluation: the discounted return Σ_t γ^t r_t on the sparse ground-truth reward, averaged over
episodes, and the success rate (an episode succeeds if it reaches the goal state at any step), with
the deterministic policy; each episode's own figures are kept too. Episode i of every evaluation starts
from the same seeded reset (``episode_seed``), so `make eval` of a saved snapshot gives the run's figures
again. No rendering: the policy acts on the state vector (a video episode is drawn beside it).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def next_eval_step(at_least: int, every_steps: int, budget: int) -> int | None:
    """The first evaluation env step ≥ ``at_least`` (≥ 1): a multiple of ``every_steps``, or the budget
    itself when no multiple is left below it; None past the budget."""
    if at_least > budget:
        return None
    return min(max(1, -(-at_least // every_steps)) * every_steps, budget)


def eval_steps(every_steps: int, budget: int) -> list[int]:
    """Every env step a run of ``budget`` env steps is evaluated at."""
    return [*range(every_steps, budget + 1, every_steps), *([budget] if budget % every_steps else [])]


class EvalSchedule:
    """Each snapshot's env step is evaluated once: a repeat (a restarted learner hands out the one
    at its checkpoint's step again; a restarted evaluator asks for the newest) is skipped."""

    def __init__(self):
        self.last = 0        # env step of the last evaluation
        self.count = 0

    def due(self, env_steps: int) -> bool:
        return env_steps > self.last

    def done(self, env_steps: int) -> None:
        self.count += 1
        self.last = env_steps


FINAL_POLICY = "eval-policy-final.pt"   # checkpoints/: the policy the evaluation at the budget evaluated (make eval)
EVAL_SEED_OFFSET = 10_007      # evaluation episodes never share a start state with the actors' (seed + 0, 1, …)


def episode_seed(run_seed: int, i: int) -> int:
    """The reset seed of evaluation episode ``i``: the same start states at every evaluation of a run (so
    evaluations compare policies, not draws) and in ``make eval`` of its checkpoints."""
    return run_seed + EVAL_SEED_OFFSET + i


def evaluate(env, pi, episodes: int, gamma: float, run_seed: int,
             on_step: Callable[[int, int, object], None] | None = None
             ) -> tuple[dict[str, float], list[dict[str, float]]]:
    """``episodes`` deterministic episodes of ``pi`` (an ``Actor``) in ``env`` (a ``TaskEnv``), episode ``i``
    reset with ``episode_seed(run_seed, i)``: the means, and each episode's ``eval/episode`` (index),
    ``eval/episode_return_discounted``, ``eval/episode_return`` and ``eval/episode_success`` — and the task's
    dense reward summed (``eval/return_dense``: never trained on by sparse methods, a finer view of the policy).
    ``on_step(i, t, step)``: called after every step (t = −1 right after the reset, ``step`` None) — a video."""
    per_episode = []
    for i in range(episodes):
        obs, _, _ = env.reset(seed=episode_seed(run_seed, i))
        if on_step is not None:
            on_step(i, -1, None)
        ret = disc = dense = 0.0
        success, t = False, 0
        while True:
            step = env.step(pi.act(obs, deterministic=True))
            ret += step.reward
            dense += step.dense_reward
            disc += gamma ** t * step.reward
            success |= bool(step.success)
            if on_step is not None:
                on_step(i, t, step)
            t += 1
            obs = step.obs
            if step.terminated or step.truncated:
                break
        per_episode.append({"eval/episode": float(i), "eval/episode_return_discounted": disc,
                            "eval/episode_return": ret, "eval/episode_success": float(success),
                            "eval/episode_return_dense": dense})
    mean = lambda name: float(np.mean([e[name] for e in per_episode]))  # noqa: E731
    return ({"eval/return_discounted": mean("eval/episode_return_discounted"),
             "eval/return": mean("eval/episode_return"), "eval/success_rate": mean("eval/episode_success"),
             "eval/return_dense": mean("eval/episode_return_dense")},
            per_episode)
