"""Who a message is from, and whether what it says could be true: the checks a receiver makes itself,
behind the router's access control (common/protocol/acl.py).

What Zenoh (1.10, Python) tells a subscriber about a sample's sender — nothing it can trust:
  * ``sample.source_info`` (unstable API) is None unless the *sender* passes ``source_info=`` to its
    put, and then it is whatever the sender wrote: one session can put with another publisher's
    ``EntityGlobalId`` (its zid and entity id) and a subscriber cannot tell;
  * ``sample.attachment`` and the payload are the sender's words too;
  * ``sample.timestamp`` is stamped by the router (its zid, not the sender's) when the sender sets none;
  * a query's ``reply.replier_id`` (unstable) is the replying session's say-so, like ``source_info``;
  * the user name a session logged in with (``transport.auth.usrpwd``) stays in the router: it
    applies the access control with it and tells no subscriber. ``session.info`` lists only this
    session's own transports (a client's: its router).
So the one authenticated fact is the access control's: with ``zenoh.credentials`` only a role's
sessions may put on its keys (only actors on ``transitions/*``, only the learner on ``credit`` …) —
but every session of a role is that role: any actor may put on any actor's key, and a second
session with the learner's credentials is "the learner".

What a receiver can check, and does here:
  * consistency with the key: a chunk on ``transitions/<actor>`` names that actor, a Metrics on
    ``metrics/<source>`` that source (transport's ``check=``);
  * one stream per name (``Pins``): a name — an actor id, a metrics source, the learner's Credit, a
    weights producer — is followed in one incarnation (the random id each process draws at start,
    ``Bus.incarnation``) at a time. Another incarnation is taken only after the pinned one has left:
    its process's liveliness token went away (a restarted service always drops its token first: its
    session closes), or its launcher restarted it. Until then it is refused and counted. Under the
    access control only a key's consumers may read the incarnations on it, and only its producers put,
    so a session of a role that does not also take the key (an actor on another actor's transitions)
    cannot borrow the genuine incarnation; without the access control anyone can read it and nothing
    here stops a copy — that is what credentials are for. (The Zenoh session id, ``session.zid()``,
    would add nothing: a chunk carrying it is the sender's word, like its incarnation);
  * bounds (``chunk_problem``): rewards, observations, actions, truths and images within what the task
    declares (common/envs/ ``TaskSpec``), so even a stream that passes the rest cannot put a reward
    of 1e9 into 𝓑.
Pure logic: no transport.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from common.envs import TaskSpec
from common.protocol import keys
from common.protocol.messages import Metrics, TransitionChunk

ACTION_BOUND = 1.0      # every task's actions are in [-1, 1] (common/envs/)
TOLERANCE = 1e-4        # float32 rounding at the edges of a range


class Pins:
    """name → the one incarnation followed for it. ``admit`` pins the first incarnation seen and takes
    only that one, until ``left(name)`` (its token went away, or it was restarted) lets the next new
    incarnation take its place. The pinned one heard again ``RETURN_S`` after it left is back (its
    session lost the router for a while and reconnected: its token is up again) and keeps its name;
    sooner, it is a message that was still on its way. Thread-safe: ``left`` is called from Zenoh's
    liveliness callbacks."""

    RETURN_S = 2.0

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._lock = threading.Lock()
        self._clock = clock
        self._pinned: dict[str, str] = {}
        self._released: dict[str, float] = {}     # name -> when its pinned incarnation left
        self.refused = 0
        self.handovers = 0

    def admit(self, name: str, incarnation: str) -> str | None:
        """None if ``incarnation`` is (now) the one followed for ``name``; else the reason it is not."""
        with self._lock:
            pinned = self._pinned.get(name)
            if pinned == incarnation:
                left = self._released.get(name)
                if left is not None and self._clock() - left > self.RETURN_S:
                    del self._released[name]
                return None
            if pinned is None or name in self._released:
                self.handovers += pinned is not None
                self._pinned[name] = incarnation
                self._released.pop(name, None)
                return None
            self.refused += 1
        return (f"{name} from incarnation {incarnation!r} while {name} of incarnation {pinned!r} is still up "
                "(a name is one process at a time)")

    def left(self, name: str) -> None:
        """The pinned incarnation of ``name`` is gone: the next new one may take its place."""
        with self._lock:
            if name in self._pinned:
                self._released[name] = self._clock()

    def pinned(self, name: str) -> str | None:
        with self._lock:
            return self._pinned.get(name)


def chunk_on_its_key(key: str, chunk: TransitionChunk) -> str | None:
    """A chunk names the actor and run of the key it came on (``pbrs/<run>/transitions/<actor>``)."""
    try:
        expected = keys.transitions(chunk.run, chunk.actor)
    except ValueError as e:
        return f"chunk of run {chunk.run!r}: {e}"
    if key != expected:
        return f"chunk of {chunk.actor!r} in run {chunk.run!r} on {key}: an actor puts on {expected} only"
    return None


def metrics_on_its_key(key: str, m: Metrics) -> str | None:
    """A Metrics message names the source of the key it came on (``pbrs/<run>/metrics/<source>``)."""
    if key.rsplit("/", 1)[-1] != m.source:
        return f"metrics of source {m.source!r} on {key}: a source reports on its own key only"
    return None


def _out_of(name: str, a: np.ndarray, low: float, high: float) -> str | None:
    bad = np.flatnonzero((a < low - TOLERANCE) | (a > high + TOLERANCE)) if a.size else []
    if len(bad):
        i = int(bad[0])
        return f"{name} {float(a.reshape(-1)[i]):.6g} outside [{low:g}, {high:g}] (value {i}, {len(bad)} in all)"
    return None


def chunk_problem(chunk: TransitionChunk, spec: TaskSpec, envs_per_actor: int = 1) -> str | None:
    """Why ``chunk`` cannot be what an actor of this task produced (it is refused whole), or None.

    It comes from one of an actor's ``envs_per_actor`` environments (the run's actors.envs_per_actor);
    the sparse reward r is 1 in the goal state and 0 elsewhere, and says so of ``success``; the dense
    reward lies in the task's declared range; states are finite (the message checks that) and within
    the task's generous declared bound; actions within [-1, 1]; the privileged truths are distances,
    ≥ 0 and within that bound; images uint8 (their shape is the receiver's own check)."""
    if chunk.env >= envs_per_actor:
        return (f"environment {chunk.env} of {chunk.actor}: this run's actors step {envs_per_actor} "
                "(actors.envs_per_actor)")
    r = chunk.reward
    if not np.isin(r, (0.0, 1.0)).all():
        i = int(np.flatnonzero(~np.isin(r, (0.0, 1.0)))[0])
        return f"sparse reward {float(r[i]):.6g} at row {i}: the sparse reward is 0 or 1"
    if not np.array_equal(r == 1.0, chunk.success):
        return "sparse reward disagrees with success (r = 1 exactly in the goal state)"
    if not np.isfinite(chunk.dense_reward).all():
        return "dense_reward has non-finite values"
    low, high = spec.dense_reward_range
    checks = [("dense reward", chunk.dense_reward, low, high),
              ("observation", chunk.obs, -spec.obs_bound, spec.obs_bound),
              ("next observation", chunk.next_obs, -spec.obs_bound, spec.obs_bound),
              ("action", chunk.action, -ACTION_BOUND, ACTION_BOUND),
              ("truth", chunk.next_truth, 0.0, spec.obs_bound), ("start truth", chunk.start_truth, 0.0, spec.obs_bound)]
    for name, a, lo, hi in checks:
        problem = _out_of(name, a, lo, hi)
        if problem is not None:
            return problem
    for name in ("next_image", "start_images"):
        if getattr(chunk, name).dtype != np.uint8:
            return f"{name} is {getattr(chunk, name).dtype}, images are uint8"
    return None
