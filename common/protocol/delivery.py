"""At-least-once delivery, made exactly-once at the receiver: chunk numbers per stream.

Actors re-send every chunk the learner has not acknowledged, so a chunk may arrive twice, late or
out of order. ``SeqSet`` remembers which numbers of one stream were taken; ``FirstDelivery``
keeps the first copy of each chunk and counts the rest; ``AckLedger`` is what the learner has trained
on and so acknowledges. Pure logic: no transport.
"""

from __future__ import annotations

from collections import deque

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


class AckLedger:
    """The learner's side of delivery: what a Credit acknowledges. A chunk taken into 𝓑 waits (``pending``)
    until SAC has done the updates its env steps owe, then joins its stream's ``trained`` set; a stream's
    acknowledgement (``acked``) is the contiguous prefix of that set. ``partial``: chunks partly in 𝓑 (the
    rest held behind the gate or the budget), by (stream, seq), with the rows already in."""

    def __init__(self) -> None:
        self.acked: dict[str, int] = {}
        # (stream, seq, the sender's first unacknowledged, SAC updates needed before the acknowledgement)
        self.pending: deque[tuple[str, int, int, int]] = deque()
        self.trained: dict[str, SeqSet] = {}
        self.partial: dict[tuple[str, int], int] = {}

    def wait_for(self, stream: str, seq: int, first_unacked: int, updates: int) -> None:
        """A chunk wholly in 𝓑, acknowledged once SAC has done ``updates`` updates."""
        self.partial.pop((stream, seq), None)
        self.pending.append((stream, seq, first_unacked, updates))

    def settle(self, updates: int, draining: bool) -> bool:
        """Acknowledge the pending chunks whose updates are done (every one when ``draining``: no update can
        be done now); whether any acknowledgement moved."""
        changed = False
        while self.pending and (self.pending[0][3] <= updates or draining):
            stream, seq, floor, _ = self.pending.popleft()
            trained = self.trained.setdefault(stream, SeqSet())
            trained.add(seq, floor)
            self.acked[stream] = trained.low      # cumulative: every chunk up to it is trained on
            changed = True
        return changed

    def state(self) -> dict:
        """What a replay commit keeps of it."""
        return {"trained": {stream: st.state() for stream, st in self.trained.items()},
                "acked": dict(self.acked), "pending": list(self.pending), "partial": dict(self.partial)}

    def restore(self, saved: dict) -> dict[str, SeqSet]:
        """Back to a commit's ``state()``; what 𝓑 holds by then, per stream (trained, pending, partly in):
        held chunks were never acknowledged, so their senders send them again."""
        self.trained = {stream: SeqSet.from_state(st) for stream, st in saved["trained"].items()}
        self.acked = dict(saved["acked"])
        self.pending = deque(tuple(p) for p in saved["pending"])
        self.partial = dict(saved["partial"])
        taken = {stream: SeqSet.from_state(st) for stream, st in saved["trained"].items()}
        for stream, seq, floor, _ in self.pending:
            taken.setdefault(stream, SeqSet()).add(seq, floor)
        return taken
