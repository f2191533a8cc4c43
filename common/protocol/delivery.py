"""At-least-once delivery, made exactly-once at the receiver: chunk numbers per stream.

Actors re-send every chunk the learner has not acknowledged, so a chunk may arrive twice, late or
out of order. ``SeqSet`` remembers which numbers of one stream were taken; ``FirstDelivery``
keeps the first copy of each chunk and counts the rest. Pure logic: no transport.
"""

from __future__ import annotations

from common.protocol.messages import TransitionChunk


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
    """Chunks arrive at least once (actors re-send what was not acknowledged): keep only the first.

    ``window`` (the learner's: the actors' ``max_unacked_chunks``): a stream's sender has at most that
    many chunks unacknowledged, and the receiver acknowledges only chunks it took — so once a stream is
    anchored (its first chunk here, or the first since a restart), a genuine chunk's floor is at most one
    past the numbers taken in a row, and its number less than ``window`` past that. A chunk outside is
    refused (``outside_window``) and never moves the floor: a forger 1,000 numbers ahead on a genuine
    stream cannot make the receiver take that stream's real chunks as duplicates."""

    def __init__(self, window: int | None = None) -> None:
        self._taken: dict[str, SeqSet] = {}
        self._anchored: set[str] = set()
        self.window = window
        self.duplicates = 0
        self.outside_window = 0

    def restore(self, taken: dict[str, SeqSet]) -> None:
        """Start from chunks taken before a restart (those in a reopened replay). Acknowledgements sent
        after that commit are lost with the process: each stream re-anchors on its first chunk."""
        self._taken, self._anchored = taken, set()

    def outside(self, chunk: TransitionChunk) -> str | None:
        """Why ``chunk`` cannot be its stream's (a number or floor past the window), or None."""
        if self.window is None or chunk.stream not in self._anchored:
            return None
        low = self._taken[chunk.stream].low
        if chunk.first_unacked > low + 1 or chunk.seq > low + self.window + 1 or chunk.seq < chunk.first_unacked:
            return (f"chunk {chunk.seq} (floor {chunk.first_unacked}) of {chunk.stream} is outside its window: "
                    f"chunks up to {low} taken, at most {self.window} unacknowledged")
        return None

    def is_new(self, chunk: TransitionChunk) -> bool:
        """Whether ``chunk`` is new (False: a re-send, counted). Check ``outside`` first where a window is set."""
        self._anchored.add(chunk.stream)
        if not self._taken.setdefault(chunk.stream, SeqSet()).add(chunk.seq, chunk.first_unacked):
            self.duplicates += 1
            return False
        return True
