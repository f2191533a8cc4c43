"""What every service entry point shares: command line, config, logging, signals, exit codes.

A service never outlives its failure: ``service_main`` turns any uncaught exception into a
non-zero exit with the traceback in the log and one ``FATAL`` line the launcher quotes, and
leaves by ``os._exit`` so that Zenoh's threads cannot keep a broken process alive. The exit
code says whether a restart can help (``EXIT_CRASH``, ``EXIT_ROUTER_LOST``) or not
(``EXIT_CONFIG``: the same config fails the same way; ``EXIT_ORPHANED``: the run is over;
``EXIT_DISK``: a full or read-only disk, named with its path and free space; ``EXIT_SILENT``: what the
service depends on stopped answering for longer than its config allows, e.g. a VLM server gone).

Signals: SIGTERM and SIGINT only set the stop event, and they set it from a thread of its own
(``signal.set_wakeup_fd``), never from the handler: a handler that took the event's lock while the
interrupted main thread held it in ``Event.wait`` deadlocked the launcher. A second signal escalates.
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
import queue
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable
from typing import TypeVar

from common.config import Config, ConfigError, load_config
from common.durable import UnreadableFile, disk_problem
from common.durable import save_atomic as save_atomic  # noqa: F401 — where the services import it from

log = logging.getLogger("runtime")
T = TypeVar("T")

EXIT_OK = 0
EXIT_CRASH = 1          # an uncaught exception: a restart may help
EXIT_CONFIG = 2         # the config (or the install) cannot run: a restart cannot help
EXIT_ROUTER_LOST = 3    # no Zenoh router for longer than zenoh.router_timeout_s
EXIT_ORPHANED = 4       # the run's launcher is gone: the run is over
EXIT_DISK = 5           # a full or read-only disk: a restart cannot help
EXIT_SILENT = 6         # what the service depends on stopped answering (a labeler, its VLM server): nor can it
EXIT_INTERRUPTED = 130  # stopped by a signal (the shell's 128 + SIGINT)
EXIT_NAMES = {EXIT_OK: "ok", EXIT_CRASH: "crashed", EXIT_CONFIG: "config error",
              EXIT_ROUTER_LOST: "router lost", EXIT_ORPHANED: "launcher gone", EXIT_DISK: "disk full or read-only",
              EXIT_SILENT: "no answer",
              EXIT_INTERRUPTED: "interrupted"}
FATAL_MARK = "FATAL"    # the one log line that names a service's failure (the launcher quotes it)


class ServiceFailure(Exception):
    """A failure that ends the service with a given exit code (router lost, launcher gone, …)."""

    def __init__(self, message: str, code: int = EXIT_CRASH):
        super().__init__(message)
        self.code = code


class InjectedFault(RuntimeError):
    """Raised by ``fault_point`` when PBRS_FAULT names this service and place (tests only)."""


_PORTS_GIVEN: set[int] = set()


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` now (the OS picks it; "" is every interface), never one this process was
    given before: the OS may hand a just-closed port out again, and two servers asked for in a row (Slurm's
    controller and node daemon, a restarted labeler) must not collide. Another process may still take it
    before the caller binds it: callers that start a server on it say which port was busy when it fails."""
    for _ in range(100):
        with socket.socket() as s:
            s.bind((host, 0))
            port = s.getsockname()[1]
        if port not in _PORTS_GIVEN:
            _PORTS_GIVEN.add(port)
            return port
    raise OSError(f"no new free port on {host or 'every interface'} in 100 tries")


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



@functools.cache
def _faults() -> tuple[list[str], ...]:
    """PBRS_FAULT parsed once (fault_point runs in every service loop, the actor's once per env step)."""
    return tuple(item.split(":") for item in os.environ.get("PBRS_FAULT", "").split(",") if item)


def fault_point(service: str, where: str) -> None:
    """Test hook: ``PBRS_FAULT=<service>:<where>`` makes that service raise there.

    ``where`` is ``start`` (before the service's main) or ``loop`` (inside its loop); a third
    part ``config`` raises a ConfigError instead of a crash, e.g. ``learner:start:config``."""
    for parts in _faults():
        if parts[:2] == [service, where]:
            if parts[2:] == ["config"]:
                raise ConfigError(f"injected config error in {service} at {where} (PBRS_FAULT)")
            raise InjectedFault(f"injected fault in {service} at {where} (PBRS_FAULT)")


def exit_code_for(exc: BaseException) -> int:
    if isinstance(exc, ServiceFailure):
        return exc.code
    if isinstance(exc, (ConfigError, UnreadableFile)):
        return EXIT_CONFIG
    if disk_problem(exc) is not None:
        return EXIT_DISK
    if isinstance(exc, SystemExit):
        return exc.code if isinstance(exc.code, int) else (EXIT_OK if exc.code is None else EXIT_CONFIG)
    return EXIT_CRASH


def hard_exit(code: int) -> None:
    """Leave now, whatever threads are still running (Zenoh's are not daemons), and whatever the streams
    do (a reader gone: a flush that raised here once left a launcher waiting on those threads for ever)."""
    for flush in (logging.shutdown, sys.stdout.flush, sys.stderr.flush):
        try:
            flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


class QuietWhenGone:
    """A text stream that goes quiet, instead of raising, once what reads it is gone: ``make up | head``,
    a ``tee`` killed, a terminal closed. A process that must finish its work (the launcher stopping its
    services and writing its summary) cannot let a print stop it half-way."""

    def __init__(self, stream):
        self._stream = stream
        self.gone = False

    def write(self, text: str) -> int:
        if not self.gone:
            try:
                return self._stream.write(text)
            except (OSError, ValueError):     # EPIPE, EIO; or the stream closed
                self.gone = True
        return len(text)

    def flush(self) -> None:
        if not self.gone:
            try:
                self._stream.flush()
            except (OSError, ValueError):
                self.gone = True

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def quiet_when_gone() -> None:
    """stdout and stderr as ``QuietWhenGone`` streams (before logging is set up, so its handler writes
    through them too)."""
    for name in ("stdout", "stderr"):
        stream = getattr(sys, name)
        if not isinstance(stream, QuietWhenGone):
            setattr(sys, name, QuietWhenGone(stream))


_failsafe_armed = False


def arm_failsafe() -> None:
    """From now on, a failure reported by ``fail_process`` ends the process even if its main
    thread is stuck (a blocking get, a full queue): service processes call this, tests do not."""
    global _failsafe_armed
    _failsafe_armed = True


def fail_process(exc: ServiceFailure, grace_s: float = 5.0) -> None:
    """Called from a background thread that found a fatal condition (router lost, launcher gone,
    a handler that broke). The main loop sees it through ``Bus.should_stop`` and exits cleanly; if
    it has not within ``grace_s``, the process is ended here."""
    if not _failsafe_armed:
        return

    def last_resort() -> None:
        log.error("%s %s: %s (main loop did not stop within %.0fs)", FATAL_MARK, EXIT_NAMES.get(exc.code, "failed"),
                  exc, grace_s)
        hard_exit(exc.code)

    t = threading.Timer(grace_s, last_resort)
    t.daemon = True
    t.start()


class Every:
    """A periodic timer for a service loop: ``due()`` is True once per ``interval_s`` (and after
    ``now()``); ``elapsed_s`` is then the time since the previous time it was due (for rates)."""

    def __init__(self, interval_s: float, clock: Callable[[], float] = time.monotonic):
        self.interval_s, self._clock = interval_s, clock
        self._last = clock()
        self.elapsed_s = 0.0

    def due(self) -> bool:
        t = self._clock()
        if t - self._last < self.interval_s:
            return False
        self.elapsed_s, self._last = t - self._last, t
        return True

    def now(self) -> None:
        """Make the next ``due()`` True (report at once, e.g. after a new potential version)."""
        self._last = -float("inf")


def drain(q: "queue.Queue[T]", handle: Callable[[T], object], timeout_s: float = 0.0) -> int:
    """Hand every item waiting in ``q`` to ``handle``; wait up to ``timeout_s`` for the first one.
    Returns how many were handled."""
    n = 0
    try:
        item = q.get(timeout=timeout_s) if timeout_s > 0 else q.get_nowait()
        while True:
            handle(item)
            n += 1
            item = q.get_nowait()
    except queue.Empty:
        return n


def add_config_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", default=None, help="config profile: paper (GPU defaults) or a configs/<name>.yaml")
    parser.add_argument("--config", action="append", default=[], help="YAML file(s) merged over the profile")
    parser.add_argument("overrides", nargs="*", help="section.field=value overrides, e.g. run.steps=5000")


def config_from_args(args: argparse.Namespace) -> Config:
    try:
        return load_config(args.profile, args.config, args.overrides)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(EXIT_CONFIG) from None


def setup_logging(name: str) -> None:
    logging.basicConfig(level=os.environ.get("PBRS_LOG", "INFO").upper(),
                        format=f"%(asctime)s {name:>10} %(levelname)s %(message)s", datefmt="%H:%M:%S")


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def _ignore(_signum: int, _frame: object) -> None:
    """The Python-level handler: nothing (it must take no lock); the wakeup fd carries the signal."""


def stop_event(on_repeat: Callable[[int], None] | None = None) -> threading.Event:
    """An event set by SIGTERM or SIGINT, so loops end at a step boundary and clean up.

    The handler does nothing itself: the C-level handler writes the signal's number to a pipe
    (``signal.set_wakeup_fd``) and a daemon thread reading it sets the event — so a signal that lands
    while the main thread is inside ``stop.wait()`` cannot deadlock on the event's own lock. A second
    stop signal calls ``on_repeat(signum)`` (default: leave at once with ``EXIT_INTERRUPTED``).
    Call from the main thread (the only one that may install handlers)."""
    stop = threading.Event()
    r, w = os.pipe()
    os.set_blocking(w, False)              # a flood of signals drops bytes, never blocks the handler
    old = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    if old != -1:
        log.debug("replaced an earlier signal wakeup fd %d", old)
    repeat = on_repeat or (lambda signum: (log.error("second %s: leaving now", signal.Signals(signum).name),
                                           hard_exit(EXIT_INTERRUPTED)))

    def watch() -> None:
        seen = 0
        while True:
            try:
                data = os.read(r, 64)
            except OSError:
                return
            for signum in data:
                if signum not in STOP_SIGNALS:
                    continue
                seen += 1
                if seen == 1:
                    log.info("%s: stopping", signal.Signals(signum).name)
                    stop.set()
                else:
                    repeat(signum)

    threading.Thread(target=watch, name="stop-signals", daemon=True).start()
    for s in STOP_SIGNALS:
        signal.signal(s, _ignore)
    return stop


def service_main(name: str, main: Callable[[Config, argparse.Namespace, threading.Event], None],
                 extra: Callable[[argparse.ArgumentParser], None] | None = None) -> None:
    """Parse, configure, run ``main`` — and always leave with an exit code that tells the truth."""
    parser = argparse.ArgumentParser(prog=f"python -m services.{name}")
    add_config_args(parser)
    if extra:
        extra(parser)
    args = parser.parse_args()
    setup_logging(args.__dict__.get("id") or name)
    os.environ.setdefault("MUJOCO_GL", "egl")
    arm_failsafe()
    code = EXIT_OK
    try:
        cfg = config_from_args(args)
        fault_point(name, "start")
        main(cfg, args, stop_event())
    except BaseException as e:  # noqa: BLE001 — every way out is reported, then the process ends
        code = exit_code_for(e)
        if code != EXIT_OK:
            if isinstance(e, (ConfigError, UnreadableFile)):    # a message for the user, not a bug to debug
                log.debug("%s stopped on:\n%s", name, "".join(traceback.format_exception(e)).rstrip())
            elif not isinstance(e, (SystemExit, ServiceFailure)) and code != EXIT_DISK:
                log.error("uncaught exception in %s:\n%s", name, "".join(traceback.format_exception(e)).rstrip())
            if code == EXIT_DISK:        # the path and the free space, not a traceback to read
                log.error("%s %s: %s", FATAL_MARK, name, disk_problem(e))
            else:
                log.error("%s %s: %s: %s", FATAL_MARK, EXIT_NAMES.get(code, "failed"), type(e).__name__, e)
    hard_exit(code)
