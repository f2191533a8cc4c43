"""At-least-once delivery, made exactly-once at the receiver: chunk numbers per stream.

Actors re-send every chunk the learner has not acknowledged, so a chunk may arrive twice, late or
out of order. ``SeqSet`` remembers which numbers of one stream were taken; ``FirstDelivery``
keeps the first copy of each chunk and counts the rest. Pure logic: no transport.
"""

from __future__ import annotations

from common.messages import TransitionChunk


class SeqSet:
    """The chunk numbers of one stream taken so far: all of 0..low, and those in ``ahead``.

    Chunks may arrive out of order (one sent before its receiver subscribed comes again later);
    ``floor`` is the sender's oldest unacknowledged chunk, so everything below it was already
    taken by someone — a receiver that (re)starts mid-stream does not wait for it."""

    def __init__(self) -> None:
        self.low = -1
        self._ahead: set[int] = set()

    def add(self, seq: int, floor: int = 0) -> bool:
        """Take ``seq``; False if it was taken before."""
        if floor - 1 > self.low:
            self.low = floor - 1
            self._ahead = {s for s in self._ahead if s > self.low}
        if seq <= self.low or seq in self._ahead:
            return False
        self._ahead.add(seq)
        while self.low + 1 in self._ahead:
            self.low += 1
            self._ahead.remove(self.low)
        return True

    def state(self) -> tuple[int, list[int]]:
        return self.low, sorted(self._ahead)

    @classmethod
    def from_state(cls, state: tuple[int, list[int]]) -> SeqSet:
        s = cls()
        s.low, s._ahead = state[0], set(state[1])
        return s


class FirstDelivery:
    """Chunks arrive at least once (actors re-send what was not acknowledged): keep only the first."""

    def __init__(self) -> None:
        self._taken: dict[str, SeqSet] = {}
        self.duplicates = 0

    def restore(self, taken: dict[str, SeqSet]) -> None:
        """Start from chunks taken before a restart (those in a reopened replay)."""
        self._taken = taken

    def is_new(self, chunk: TransitionChunk) -> bool:
        if not self._taken.setdefault(chunk.stream, SeqSet()).add(chunk.seq, chunk.first_unacked):
            self.duplicates += 1
            return False
        return True
