"""Algorithm 1's label schedule: at which env steps labelling and r_ψ training happen.

After the initial exploration, Algorithm 1 labels at every iteration with ``iteration % K == 0``:
the first round right where the initial exploration ends (iteration 0), then every K env steps.
Round n (n = 0, 1, …) is at env step b_n = initial + n·K and makes potential version n + 1. A run
of T env steps has a round at every b_n < T — ⌈(T − initial) / K⌉ rounds, counting the first one
at the boundary — or fewer when the query budget N runs out first (⌈N / M⌉ rounds at most).

``potential.schedule``:
  * ``sync`` (Algorithm 1, the default): at b_n collection pauses — the learner takes no
    transition past b_n (and acknowledges none, so actors stop within
    ``actors.max_unacked_chunks`` chunks) until version n + 1 is trained, published and
    relabelled over the whole buffer. The env-step clock is the learner's (its Credit).
  * ``async`` (throughput): the next round is due K env steps after the previous one finished,
    and the actors never wait; with a slow labeler a run gets fewer rounds on a staler Φ.
"""

from __future__ import annotations

import math


def first_round(initial_exploration_steps: int, k: int) -> int:
    """b_0: the end of the initial exploration (K without one: there is no image at step 0)."""
    return initial_exploration_steps if initial_exploration_steps > 0 else k


def round_step(n: int, initial_exploration_steps: int, k: int) -> int:
    """b_n = initial + n·K: the env step of label round n (0-based), which makes potential version n + 1."""
    return first_round(initial_exploration_steps, k) + n * k


def max_rounds(query_budget: int, queries_per_round: int) -> int:
    """Rounds the query budget N allows at M queries each."""
    return math.ceil(query_budget / queries_per_round)


def rounds_in_run(steps: int, initial_exploration_steps: int, k: int, query_budget: int,
                  queries_per_round: int) -> int:
    """Label rounds a sync run of ``steps`` env steps has: one at every b_n < steps, within the budget."""
    first = first_round(initial_exploration_steps, k)
    due = 0 if steps <= first else math.ceil((steps - first) / k)
    return min(due, max_rounds(query_budget, queries_per_round))
