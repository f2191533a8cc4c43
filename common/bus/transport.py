"""Zenoh plumbing shared by every service: session, typed pub/sub, latest-value serving, presence.

Callbacks never do work: they decode, validate and hand the message to a queue the service
loop drains (Zenoh's own advice). A payload that fails validation is dropped, logged (rate
limited) and counted in ``Bus.rejected`` — it never raises into Zenoh or the service.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import zenoh

from common.bus import credentials
from common.config import ZenohSettings
from common.protocol import acl, keys
from common.protocol.messages import Control, Message, MessageRejected, Metrics, Weights, decode, encode
from common.protocol.provenance import Pins
from common.protocol.weights import WeightsTemplate, check_weights
from common.runtime import EXIT_ORPHANED, EXIT_ROUTER_LOST, ServiceFailure, fail_process

log = logging.getLogger(__name__)
M = TypeVar("M", bound=Message)


def zenoh_config(settings: ZenohSettings, *, mode: str | None = None, listen: list[str] | None = None,
                 role: str | None = None) -> zenoh.Config:
    """A session's Zenoh config. With ``zenoh.credentials`` a client logs in as ``role`` (its service, or an
    actor's own id: common/protocol/acl.py login_of) and a router admits only the roles' users, with the access control
    unless ``zenoh.access_control`` is false; a credentials file that is missing is a CredentialsError
    naming it."""
    conf = zenoh.Config()
    mode = mode or settings.mode
    if settings.credentials:
        if mode == "router":
            entries = credentials.router_settings(settings.credentials, acl=settings.access_control,
                                                  links_to=bool(settings.router_connect),
                                                  serves_links=settings.serve_links)
        elif role is None:
            raise ValueError("zenoh.credentials is set: a session needs its role to log in")
        else:
            entries = credentials.client_settings(settings.credentials, role)
        for path, value in entries.items():
            conf.insert_json5(path, json.dumps(value))
    conf.insert_json5("mode", json.dumps(mode))
    if mode != "router" and settings.connect:
        conf.insert_json5("connect/endpoints", json.dumps(settings.connect))
        # a client waits for its router up to zenoh.router_timeout_s at start (0: forever), then fails
        # like a client that lost it; a peer does not wait (the others may not be up yet)
        wait_ms = int(settings.router_timeout_s * 1000) or -1 if mode == "client" else 0
        conf.insert_json5("connect/timeout_ms", json.dumps(wait_ms))
        conf.insert_json5("connect/exit_on_failure", "false")
    if mode == "router" and settings.router_connect:      # router to router: e.g. a shared labeler's
        conf.insert_json5("connect/endpoints", json.dumps(settings.router_connect))
        conf.insert_json5("connect/timeout_ms", json.dumps(-1))    # a router keeps trying in the background
        conf.insert_json5("connect/exit_on_failure", "false")
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    return conf


class Bus:
    """One service's view of Zenoh: typed publish/subscribe/query plus rejection counting.

    It also watches what the service depends on (a thread, every ``WATCH_S``):
      - the router (client mode): lost → a warning at once, then reconnect attempts for
        ``zenoh.router_timeout_s``; still lost → the service fails with EXIT_ROUTER_LOST;
      - with ``follow_launcher``, the run's launcher token: gone (while the router is there) for
        ``launcher_grace_s`` → the service fails with EXIT_ORPHANED, so nothing outlives its run.
    A failure is raised by ``should_stop`` in the service loop; a process that armed the
    failsafe (``common.runtime``) is ended even if its loop is stuck.
    """

    WATCH_S = 0.25

    def __init__(self, settings: ZenohSettings, run: str, service: str, instance: str | None = None, *,
                 stop: threading.Event | None = None, follow_launcher: str | None = None,
                 launcher_grace_s: float = 5.0, mode: str | None = None, listen: list[str] | None = None):
        self.run, self.service = run, service
        self.instance = instance or service
        self.incarnation = uuid.uuid4().hex[:12]
        self.settings = settings
        self.mode = mode or settings.mode      # "router": this process is the run's Zenoh router
        # with credentials a session logs in as its role, an actor as its own id (common/protocol/acl.py login_of)
        login = None
        if self.mode != "router":
            login = service
            if settings.credentials:
                try:
                    login = acl.login_of(service, self.instance)
                except ValueError as e:
                    raise credentials.CredentialsError(str(e)) from None
        conf = zenoh_config(settings, mode=self.mode, listen=listen, role=login)
        try:
            self.session = zenoh.open(conf)
        except zenoh.ZError as e:
            if self.mode != "client":
                raise
            # a router that refuses the credentials looks the same from here as no router at all
            refused = ""
            if settings.credentials:
                user = credentials.role_credentials(settings.credentials, login)[0]
                refused = (f", or it refused this session's login as {user} (zenoh.credentials={settings.credentials}: "
                           "the router's dictionary must come from the same `make credentials`)")
            raise ServiceFailure(f"router lost: no Zenoh router at {', '.join(settings.connect)} within "
                                 f"{settings.router_timeout_s:.0f}s of starting{refused} ({e})",
                                 EXIT_ROUTER_LOST) from None
        self.rejected = 0
        self.last_error: str | None = None    # the error text of the last request's error reply
        self.dropped = 0          # messages a full queue had no room for (subscribe_queue)
        self._rejected_lock = threading.Lock()
        self._last_reject_log = 0.0
        self._last_env_step = 0
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._keep: list[object] = []   # declared entities live as long as the bus
        # the service's one stop event: its signal handler and the run's stop Control both set it
        self.stop = stop if stop is not None else threading.Event()
        self.declared: list[tuple[str, str]] = []   # (role, key expression): this service's wiring
        self.failure: ServiceFailure | None = None
        self.router_lost_since: float | None = None   # monotonic time the router went away, None: connected
        self._closed = threading.Event()
        self._follow, self._grace_s = follow_launcher, launcher_grace_s
        self._launchers: set[str] = set()     # the launcher tokens up now (their keys)
        if run:
            # a launcher's token names its incarnation, so a stop can say which launcher sent it
            self.declare_token(keys.alive(run, service, self.incarnation if service == "launcher" else self.instance))
            self.subscribe(keys.control(run), Control, self._on_control)
        if follow_launcher or run:
            self.watch_presence(keys.launcher_alive(follow_launcher or run), self._on_launcher)
        if self.mode == "client" or follow_launcher:
            threading.Thread(target=self._watch, name=f"{service}-watch", daemon=True).start()

    # ------------------------------------------------------------- failure
    def fail(self, exc: ServiceFailure) -> None:
        """A fatal condition found off the main loop: remembered, logged, raised by should_stop."""
        if self.failure is not None:
            return
        self.failure = exc
        log.error("%s: %s", self.service, exc)
        fail_process(exc)

    def should_stop(self) -> bool:
        """True when the service should end cleanly; raises the failure that ends it otherwise."""
        if self.failure is not None:
            raise self.failure
        return self.stop.is_set()

    def connected(self) -> bool:
        return self.mode != "client" or bool(list(self.session.info.routers_zid()))

    def _on_launcher(self, key: str, alive: bool) -> None:
        if alive:
            self._launchers.add(key)
        else:
            self._launchers.discard(key)

    def _watch(self) -> None:
        absent_since = time.monotonic()
        while not self._closed.wait(self.WATCH_S):
            now = time.monotonic()
            try:
                up = self.connected()
            except Exception:  # the session is closing
                return
            if not up:
                if self.router_lost_since is None:
                    self.router_lost_since = now
                    log.warning("%s: lost the Zenoh router %s; trying to reconnect for up to %.0fs",
                                self.service, ", ".join(self.settings.connect), self.settings.router_timeout_s)
                elif self.settings.router_timeout_s and now - self.router_lost_since > self.settings.router_timeout_s:
                    self.fail(ServiceFailure(f"router lost: no Zenoh router at {', '.join(self.settings.connect)} "
                                             f"for {now - self.router_lost_since:.0f}s", EXIT_ROUTER_LOST))
                absent_since = now       # a launcher cannot be seen without a router: not its absence
                continue
            if self.router_lost_since is not None:
                log.warning("%s: Zenoh router back after %.1fs", self.service, now - self.router_lost_since)
                self.router_lost_since = None
            if self._follow is None or self._launchers:
                absent_since = now
            elif now - absent_since > self._grace_s:
                self.fail(ServiceFailure(f"launcher gone: run {self._follow!r} has had no launcher for "
                                         f"{now - absent_since:.0f}s; stopping", EXIT_ORPHANED))

    def _write_wiring(self) -> None:
        """With PBRS_WIRING=<folder>: this service's declarations as JSON there (the topology test)."""
        folder = os.environ.get("PBRS_WIRING")
        if not folder:
            return
        path = Path(folder) / f"{self.instance}-{self.incarnation}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"service": self.service, "instance": self.instance, "run": self.run,
                                    "declared": sorted(set(self.declared))}))

    # ------------------------------------------------------------- rejections
    def reject(self, where: str, reason: str) -> None:
        with self._rejected_lock:
            self.rejected += 1
            n = self.rejected
        now = time.monotonic()
        if now - self._last_reject_log > 5.0:
            self._last_reject_log = now
            log.warning("%s: rejected message on %s: %s (%d rejected so far)", self.service, where, reason, n)

    def _decoder(self, expected: type[M], deliver: Callable[[M], None],
                 check: Callable[[str, M], str | None] | None = None) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                msg = decode(sample.payload.to_bytes(), expected)
                problem = check(key, msg) if check is not None else None
                if problem is not None:
                    raise MessageRejected(problem)
                deliver(msg)
            except MessageRejected as e:     # malformed, or refused by the handler's own checks
                self.reject(key, str(e))
            except Exception as e:  # noqa: BLE001 — a broken handler breaks the service: fail loudly
                log.exception("%s: handler for %s failed", self.service, key)
                self.fail(ServiceFailure(f"handler for {key} failed: {type(e).__name__}: {e}"))
        return on_sample

    # ------------------------------------------------------------- pub/sub
    def publish(self, key: str, msg: Message, *, block: bool = False) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
            pub = self._publishers[key] = self.session.declare_publisher(key, congestion_control=cc)
            self.declared.append(("put", key))
        pub.put(encode(msg))

    def put(self, key: str, payload: bytes, *, block: bool = True) -> None:
        """An encoded message, put as it is (an actor's chunk, encoded once and re-sent as is)."""
        if ("put", key) not in self.declared:
            self.declared.append(("put", key))
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self.session.put(key, payload, congestion_control=cc)

    def subscribe(self, key: str, expected: type[M], deliver: Callable[[M], None],
                  check: Callable[[str, M], str | None] | None = None) -> None:
        """``deliver`` every valid message on ``key``. ``check(sample key, message)``: a reason to refuse
        it (counted in ``rejected``, like a malformed one), or None — e.g. that a message names the key it
        came on (common/protocol/provenance.py: Zenoh tells a subscriber nothing trustworthy of the sender)."""
        self.declared.append(("subscribe", key))
        self._keep.append(self.session.declare_subscriber(key, self._decoder(expected, deliver, check)))

    def subscribe_queue(self, key: str, expected: type[M], maxsize: int,
                        check: Callable[[str, M], str | None] | None = None) -> "queue.Queue[M]":
        """Messages into a bounded queue the service loop drains. When it is full the message is
        dropped and counted in ``dropped`` (Zenoh's thread never blocks); callers choose keys
        where that is safe — e.g. unacknowledged chunks come again."""
        q: queue.Queue[M] = queue.Queue(maxsize)

        def put(msg: M) -> None:
            try:
                q.put_nowait(msg)
            except queue.Full:
                with self._rejected_lock:
                    self.dropped += 1
        self.subscribe(key, expected, put, check)
        return q

    # ------------------------------------------------------------- request/reply
    def serve(self, key: str, expected: type[M], accept: Callable[[M, "Responder"], None]) -> None:
        """Declare a queryable: each valid request of type ``expected`` goes to ``accept`` with a
        :class:`Responder`, which it answers at once or keeps and answers later (the labeler
        batches). A malformed request, or one ``accept`` refuses with MessageRejected, gets an
        error reply and is counted; any other exception in ``accept`` fails the service."""
        def on_query(query: zenoh.Query) -> None:
            responder = Responder(query)
            try:
                if query.payload is None:
                    raise MessageRejected("query without payload")
                accept(decode(query.payload.to_bytes(), expected), responder)
            except MessageRejected as e:
                self.reject(str(query.key_expr), str(e))
                responder.error(str(e))
            except Exception as e:  # noqa: BLE001 — a broken handler breaks the service: answer, then fail
                log.exception("%s: answering %s failed", self.service, query.key_expr)
                responder.error(f"{self.service} failed: {type(e).__name__}: {e}")
                self.fail(ServiceFailure(f"query handler for {query.key_expr} failed: {type(e).__name__}: {e}"))
        self.declared.append(("serve", key))
        self._keep.append(self.session.declare_queryable(key, on_query))

    def request(self, key: str, msg: Message | None, expected: type[M], timeout_s: float) -> M | None:
        """Send a query and return the first valid reply, or None on timeout/error replies."""
        if ("request", key) not in self.declared:
            self.declared.append(("request", key))
        kwargs = {"timeout": timeout_s}
        if msg is not None:
            kwargs["payload"] = encode(msg)
        replies = self.session.get(key, **kwargs)
        self.last_error = None
        for reply in replies:
            if reply.ok is None:
                self.last_error = reply.err.payload.to_bytes().decode(errors="replace")
                log.warning("%s: %s answered an error: %s", self.service, key, self.last_error)
                continue
            try:
                return decode(reply.ok.payload.to_bytes(), expected)
            except MessageRejected as e:
                self.reject(key, str(e))
        return None

    # ------------------------------------------------------------- newest-value weights
    def serve_latest(self, key: str, latest: Callable[[], Message | None]) -> None:
        """Answer every query on ``key`` with the newest value (late joiners get it at once)."""
        def on_query(query: zenoh.Query) -> None:
            msg = latest()
            if msg is not None:
                query.reply(query.key_expr, encode(msg))
        self.declared.append(("serve", key))
        self._keep.append(self.session.declare_queryable(key, on_query))

    # ------------------------------------------------------------- presence (liveliness)
    def declare_token(self, key: str) -> None:
        """Say "I am here" on ``key`` for as long as this bus lives."""
        self.declared.append(("token", key))
        self._keep.append(self.session.liveliness().declare_token(key))

    def watch_presence(self, key: str, on_change: Callable[[str, bool], None]) -> None:
        """``on_change(token key, alive)`` for every token on ``key`` that appears (also those already
        there) or goes away."""
        def on_sample(sample: zenoh.Sample) -> None:
            on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
        self.declared.append(("watch", key))
        self._keep.append(self.session.liveliness().declare_subscriber(key, on_sample, history=True))

    def follow(self, service: str, pins: Pins | None = None, name: Callable[[str], str] | None = None) -> Pins:
        """``pins`` (new ones if None) released whenever a token of ``service`` in this run goes away: its
        process is gone, so the next new incarnation under that name is its successor. ``name(instance)``:
        the pinned name a token's instance stands for (default: the service itself)."""
        pins = pins if pins is not None else Pins()

        def on_change(key: str, alive: bool) -> None:
            if not alive:
                pins.left(name(key.rsplit("/", 1)[-1]) if name is not None else service)
        self.watch_presence(keys.alive(self.run, service, "*"), on_change)
        return pins

    def present(self, key: str, timeout_s: float = 2.0) -> list[str]:
        """The tokens on ``key`` alive now."""
        if ("watch", key) not in self.declared:
            self.declared.append(("watch", key))
        return [str(r.ok.key_expr) for r in self.session.liveliness().get(key, timeout=timeout_s) if r.ok is not None]

    def metrics(self, env_step: int, values: dict[str, float], *, block: bool = False,
                with_rejected: bool = True) -> None:
        """This service's metrics at ``env_step`` (with its rejection count unless ``with_rejected`` is
        false). ``block``: never dropped under congestion (the first call on the bus decides)."""
        self._last_env_step = int(env_step)
        if with_rejected:
            values = {**values, "messages/rejected": float(self.rejected)}
        self.publish(keys.metrics(self.run, self.instance),
                     Metrics(source=self.instance, env_step=int(env_step), wall_time=time.time(), values=values,
                             incarnation=self.incarnation), block=block)

    def _on_control(self, msg: Control) -> None:
        """A stop is obeyed only from a launcher whose token is up: ``msg.incarnation`` names it, and a
        launcher's token names its incarnation (its role's alone, with the access control). Any other
        stop — from a session that merely puts on the control key — is refused and counted."""
        if msg.command == "stop":
            if not msg.incarnation or keys.alive(self.run, "launcher", msg.incarnation) not in self._launchers:
                raise MessageRejected(f"stop ({msg.reason}) from {msg.incarnation or 'no launcher'!r}, which holds "
                                      f"no launcher token of run {self.run!r}")
            log.info("%s: stop requested (%s)", self.service, msg.reason)
            self.stop.set()

    @property
    def zid(self) -> str:
        return str(self.session.zid())

    def close(self) -> None:
        """Last word (the final rejection count, so the run's summary has every service's), then close."""
        self._closed.set()
        if self.run:
            try:
                final = Metrics(source=self.instance, env_step=self._last_env_step, wall_time=time.time(),
                                values={"messages/rejected": float(self.rejected)}, incarnation=self.incarnation)
                self.put(keys.metrics(self.run, self.instance), encode(final), block=True)
            except Exception:  # the router is gone: nobody to tell
                pass
        self._write_wiring()
        self._keep.clear()
        self._publishers.clear()
        try:
            self.session.close()
        except Exception:  # closing a session whose router is gone
            pass


class Responder:
    """One query being answered: ``reply`` with a message or ``error`` with a reason, once. Zenoh
    sends the query's final response when this object (holding the query) is dropped."""

    def __init__(self, query: zenoh.Query):
        self._query = query

    def reply(self, msg: Message) -> None:
        self._query.reply(self._query.key_expr, encode(msg))

    def error(self, reason: str) -> None:
        self._query.reply_err(reason.encode())


class LatestWeights:
    """Keeps only the newest version of a weights stream: subscription + a query for late joiners.

    Every message is checked against the receiver's model (kind, tensor names, shapes, dtypes,
    finite values) before it is adopted; a mismatch is a counted rejection, never a crash.

    Newest-wins, from one producer: versions compare within one publisher incarnation, and the
    receiver follows one incarnation of ``producer`` (the service that publishes on the key, TOPOLOGY)
    at a time — the first it hears. A message of another incarnation is refused and counted while that
    one is up, and taken (as the newest, whatever its version) once the followed producer's liveliness
    token has gone away: a restarted learner or trainer always drops its token before its successor
    publishes (its session closes; the successor needs seconds to start). So a forged ``version=2**62``
    under another incarnation is refused outright, and one under the genuine incarnation (which, with
    the access control, only the key's own consumers can read) must also be within what its producer
    could have published since the version held was adopted: ``JUMP_SLACK`` + ``MAX_VERSIONS_PER_S`` × the
    seconds since (and never more than ``max_jump``) — a forged v1,037 seconds after v37 is refused even
    with credentials off. A version bound alone cannot be sound: a receiver that joins or comes
    back late legitimately sees any jump; the producer's presence is what a forger cannot take away.
    (Without credentials a forger can read the incarnation and hold a token too: see
    common/protocol/provenance.py for what a receiver can and cannot know.) ``producer=None``: no following
    (any incarnation is taken as the newest, the behaviour before)."""

    MAX_JUMP = 1_000_000     # versions ahead of the one held, within one incarnation (π: one per ≥ 1 update)
    # π is published every sac.policy_publish_every (≥ 50 in every profile) updates: 100 versions a second
    # would be 5,000–25,000 SAC updates a second, beyond any learner here; Φ's versions come minutes apart
    MAX_VERSIONS_PER_S = 100.0
    JUMP_SLACK = 16

    def __init__(self, bus: Bus, key: str, kind: str, template: WeightsTemplate | None = None, *,
                 producer: str | None = None, max_jump: int | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self._bus, self._key, self._kind, self._template = bus, key, kind, template
        self._lock = threading.Lock()
        self._latest: Weights | None = None
        self._fresh = False
        self._taken = 0
        self._max_jump = self.MAX_JUMP if max_jump is None else max_jump
        self._clock = clock
        self._adopted_at = 0.0                  # when the version held was taken (the clock's time)
        self._producer = producer
        self.pins = bus.follow(producer) if producer is not None and bus.run else None
        bus.subscribe(key, Weights, self._offer)

    def _offer(self, msg: Weights) -> None:
        problem = check_weights(msg, self._kind, self._template)
        if problem is not None:
            raise MessageRejected(problem)
        if self.pins is not None:
            problem = self.pins.admit(self._producer, msg.incarnation)
            if problem is not None:
                raise MessageRejected(f"{self._kind} weights v{msg.version}: {problem}")
        with self._lock:
            cur, now = self._latest, self._clock()
            if cur is not None and msg.incarnation == cur.incarnation:
                limit = min(self._max_jump, self.JUMP_SLACK + int(self.MAX_VERSIONS_PER_S * (now - self._adopted_at)))
                if msg.version > cur.version + limit:
                    raise MessageRejected(f"{self._kind} weights v{msg.version} {now - self._adopted_at:.1f}s after "
                                          f"v{cur.version} of the same incarnation: more than the {limit} versions "
                                          f"its producer could have published since")
            if cur is None or msg.incarnation != cur.incarnation or msg.version > cur.version:
                self._latest, self._fresh, self._adopted_at = msg, True, now

    def fetch(self, timeout_s: float = 2.0) -> None:
        """Ask whoever serves the key for its newest value (once at start, or after a gap)."""
        msg = self._bus.request(self._key, None, Weights, timeout_s)
        if msg is not None:
            try:
                self._offer(msg)
            except MessageRejected as e:
                self._bus.reject(self._key, str(e))

    def take_new(self) -> Weights | None:
        """The newest weights if not taken yet, else None."""
        with self._lock:
            if not self._fresh:
                return None
            self._fresh = False
            self._taken = self._latest.version
            return self._latest

    @property
    def version(self) -> int:
        return self._taken
