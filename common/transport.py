"""Zenoh plumbing shared by every service: session, typed pub/sub, latest-value serving, presence.

Callbacks never do work: they decode, validate and hand the message to a queue the service
loop drains (Zenoh's own advice). A payload that fails validation is dropped, logged (rate
limited) and counted in ``Bus.rejected`` — it never raises into Zenoh or the service.
"""

from __future__ import annotations

import json
import logging
import queue
import socket
import threading
import time
import uuid
from collections.abc import Callable
from typing import TypeVar

import zenoh

from common import keys
from common.config import ZenohSettings
from common.messages import Control, Message, MessageRejected, Metrics, TransitionChunk, Weights, decode, encode

log = logging.getLogger(__name__)
M = TypeVar("M", bound=Message)


def zenoh_config(settings: ZenohSettings, *, mode: str | None = None, listen: list[str] | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    mode = mode or settings.mode
    conf.insert_json5("mode", json.dumps(mode))
    if mode != "router" and settings.connect:
        conf.insert_json5("connect/endpoints", json.dumps(settings.connect))
        # keep trying the router forever instead of failing at start (a peer that is not up yet)
        conf.insert_json5("connect/timeout_ms", json.dumps(-1 if mode == "client" else 0))
        conf.insert_json5("connect/exit_on_failure", "false")
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    return conf


def endpoint_free(endpoint: str) -> bool:
    """True unless a TCP/UDP endpoint like ``tcp/127.0.0.1:7447`` is already bound on this host."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto not in ("tcp", "udp") or not port.isdigit():
        return True
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host.strip("[]") or "127.0.0.1", int(port)))
            return True
        except OSError:
            return False


class Bus:
    """One service's view of Zenoh: typed publish/subscribe/query plus rejection counting."""

    def __init__(self, settings: ZenohSettings, run: str, service: str, instance: str | None = None):
        self.run, self.service = run, service
        self.instance = instance or service
        self.incarnation = uuid.uuid4().hex[:12]
        self.session = zenoh.open(zenoh_config(settings))
        self.rejected = 0
        self._rejected_lock = threading.Lock()
        self._last_reject_log = 0.0
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._keep: list[object] = []   # declared entities live as long as the bus
        self.stop_requested = threading.Event()
        if run:
            self._keep.append(self.session.liveliness().declare_token(keys.alive(run, service, self.instance)))
            self.subscribe(keys.control(run), Control, self._on_control)

    # ------------------------------------------------------------- rejections
    def reject(self, where: str, reason: str) -> None:
        with self._rejected_lock:
            self.rejected += 1
            n = self.rejected
        now = time.monotonic()
        if now - self._last_reject_log > 5.0:
            self._last_reject_log = now
            log.warning("%s: rejected message on %s: %s (%d rejected so far)", self.service, where, reason, n)

    def _decoder(self, expected: type[M], deliver: Callable[[M], None]) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                msg = decode(sample.payload.to_bytes(), expected)
            except MessageRejected as e:
                self.reject(key, str(e))
                return
            try:
                deliver(msg)
            except Exception:  # a bug in a handler must not kill Zenoh's thread
                log.exception("%s: handler for %s failed", self.service, key)
        return on_sample

    # ------------------------------------------------------------- pub/sub
    def publish(self, key: str, msg: Message, *, block: bool = False) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
            pub = self._publishers[key] = self.session.declare_publisher(key, congestion_control=cc)
        pub.put(encode(msg))

    def subscribe(self, key: str, expected: type[M], deliver: Callable[[M], None]) -> None:
        self._keep.append(self.session.declare_subscriber(key, self._decoder(expected, deliver)))

    def subscribe_queue(self, key: str, expected: type[M], maxsize: int = 0) -> "queue.Queue[M]":
        q: queue.Queue[M] = queue.Queue(maxsize)
        self.subscribe(key, expected, q.put)
        return q

    # ------------------------------------------------------------- request/reply
    def serve(self, key: str, expected: type[M], answer: Callable[[M], Message | None]) -> None:
        """Declare a queryable answering requests of type ``expected`` (None: no reply)."""
        def on_query(query: zenoh.Query) -> None:
            try:
                if query.payload is None:
                    raise MessageRejected("query without payload")
                request = decode(query.payload.to_bytes(), expected)
            except MessageRejected as e:
                self.reject(str(query.key_expr), str(e))
                query.reply_err(str(e).encode())
                return
            try:
                reply = answer(request)
            except Exception as e:
                log.exception("%s: answering %s failed", self.service, query.key_expr)
                query.reply_err(f"{type(e).__name__}: {e}".encode())
                return
            if reply is not None:
                query.reply(query.key_expr, encode(reply))
        self._keep.append(self.session.declare_queryable(key, on_query))

    def request(self, key: str, msg: Message | None, expected: type[M], timeout_s: float) -> M | None:
        """Send a query and return the first valid reply, or None on timeout/error replies."""
        kwargs = {"timeout": timeout_s}
        if msg is not None:
            kwargs["payload"] = encode(msg)
        replies = self.session.get(key, **kwargs)
        for reply in replies:
            if reply.ok is None:
                log.warning("%s: %s answered an error: %s", self.service, key,
                            reply.err.payload.to_bytes().decode(errors="replace"))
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
        self._keep.append(self.session.declare_queryable(key, on_query))

    def metrics(self, env_step: int, values: dict[str, float]) -> None:
        values = {**values, "messages/rejected": float(self.rejected)}
        self.publish(keys.metrics(self.run, self.instance),
                     Metrics(source=self.instance, env_step=int(env_step), wall_time=time.time(), values=values))

    def _on_control(self, msg: Control) -> None:
        if msg.command == "stop":
            log.info("%s: stop requested (%s)", self.service, msg.reason)
            self.stop_requested.set()

    def close(self) -> None:
        self._keep.clear()
        self._publishers.clear()
        try:
            self.session.close()
        except Exception:  # closing a session whose router is gone
            pass


class FirstDelivery:
    """Chunks arrive at least once (actors re-send what was not acknowledged): keep only the first."""

    def __init__(self) -> None:
        self._last: dict[str, int] = {}   # stream -> highest chunk seq taken
        self.duplicates = 0

    def is_new(self, chunk: TransitionChunk) -> bool:
        if chunk.seq <= self._last.get(chunk.stream, -1):
            self.duplicates += 1
            return False
        self._last[chunk.stream] = chunk.seq
        return True


class LatestWeights:
    """Keeps only the newest version of a weights stream: subscription + a query for late joiners."""

    def __init__(self, bus: Bus, key: str):
        self._bus, self._key = bus, key
        self._lock = threading.Lock()
        self._latest: Weights | None = None
        self._taken = 0
        bus.subscribe(key, Weights, self._offer)

    def _offer(self, msg: Weights) -> None:
        with self._lock:
            if self._latest is None or msg.version > self._latest.version:
                self._latest = msg

    def fetch(self, timeout_s: float = 2.0) -> None:
        """Ask whoever serves the key for its newest value (once at start, or after a gap)."""
        msg = self._bus.request(self._key, None, Weights, timeout_s)
        if msg is not None:
            self._offer(msg)

    def take_new(self) -> Weights | None:
        """The newest weights if newer than the last taken, else None."""
        with self._lock:
            if self._latest is None or self._latest.version <= self._taken:
                return None
            self._taken = self._latest.version
            return self._latest

    @property
    def version(self) -> int:
        return self._taken
