"""The one gate a transition chunk passes before it is used, in the learner (into 𝓑) and the potential
trainer (into 𝓘): ``ChunkAdmission``.

In order, a chunk is refused whole when
  * its shapes are not this run's (``shapes``: the fields the receiver stores);
  * it cannot be what an actor of this task produced (``provenance.chunk_problem``: a sparse reward
    r ∉ {0, 1}, a state past the task's bound, …);
  * another process holds its actor's name (``provenance.Pins``: an impostor, or a successor whose
    predecessor's liveliness token has not gone yet — its re-sends come again);
  * it has more rows than an actor sends (``max_rows``, where the receiver's store needs a bound);
  * its number lies outside its sender's window (``delivery.FirstDelivery``, where ``window`` is set).
An admitted chunk that arrived before is a re-send: ``is_new`` is False and it is counted, not used.
"""

from __future__ import annotations

from common.envs import TaskSpec
from common.protocol.delivery import FirstDelivery
from common.protocol.messages import TransitionChunk
from common.protocol.provenance import Pins, chunk_problem

REASONS = ("shape", "bounds", "impostor", "window")

_SHAPES = {"obs": lambda c: c.obs.shape[1:], "action": lambda c: c.action.shape[1:],
           "image": lambda c: c.next_image.shape[1:]}


class ChunkAdmission:
    """``check(chunk)`` → why it is refused (counted in ``refused[reason]``) or None; then ``is_new(chunk)``.

    ``shapes``: per field (``obs``, ``action``, ``image``) the shape of one row this run stores; a field
    left out is not checked. ``streams`` is the actor-name pinning the shell follows (liveliness);
    ``delivery`` the per-stream record of chunks taken (the learner restores it after a restart)."""

    def __init__(self, task: TaskSpec, envs_per_actor: int, shapes: dict[str, tuple[int, ...]], *,
                 window: int | None = None, max_rows: int | None = None) -> None:
        unknown = set(shapes) - set(_SHAPES)
        if unknown:
            raise ValueError(f"shapes of {sorted(unknown)}: only {', '.join(_SHAPES)} are checked")
        self.task, self.envs_per_actor = task, envs_per_actor
        self.shapes = {k: tuple(v) for k, v in shapes.items()}
        self.max_rows = max_rows
        self.streams = Pins()
        self.delivery = FirstDelivery(window=window)
        self.refused = dict.fromkeys(REASONS, 0)

    def check(self, chunk: TransitionChunk) -> str | None:
        got = {k: tuple(_SHAPES[k](chunk)) for k in self.shapes}
        if got != self.shapes:
            self.refused["shape"] += 1
            return (f"chunk {chunk.stream}/{chunk.seq}: shapes "
                    + ", ".join(f"{k} {got[k]}" for k in self.shapes) + " do not match this run's "
                    + ", ".join(f"{k} {v}" for k, v in self.shapes.items()))
        problem = chunk_problem(chunk, self.task, self.envs_per_actor)
        reason = "bounds"
        if problem is None:
            problem, reason = self.streams.admit(chunk.actor, chunk.incarnation), "impostor"
        if problem is None and self.max_rows is not None and chunk.steps > self.max_rows:
            problem, reason = f"{chunk.steps} rows, more than actors.chunk_steps allows", "bounds"
        if problem is not None:
            self.refused[reason] += 1
            return f"chunk {chunk.stream}/{chunk.seq}: {problem}"
        problem = self.delivery.outside(chunk)
        if problem is not None:         # numbers no genuine sender of this stream can have: never the new floor
            self.refused["window"] += 1
            return problem
        return None

    def is_new(self, chunk: TransitionChunk) -> bool:
        """False for a re-send of a chunk already taken (counted in ``duplicates``). After ``check``."""
        return self.delivery.is_new(chunk)

    @property
    def duplicates(self) -> int:
        return self.delivery.duplicates

    @property
    def refused_total(self) -> int:
        return sum(self.refused.values())
