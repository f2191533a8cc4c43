"""Router: a Zenoh session in router mode that every other process connects to.

``zenohd`` is the drop-in for production; this one needs nothing but the Python package.

Started by a run's launcher (``--owner RUN``) it belongs to that run: it announces its owner
(so a second run that connects to it is warned that it depends on it) and ends when the run's
launcher has been gone for ``2 × run.launcher_grace_s + 2`` s — after the run's services,
which need the router to learn that their launcher is gone. ``make router`` starts a standalone one
(owner ``standalone``) that several runs share and that outlives each of them.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

import zenoh

from common import keys
from common.config import Config
from common.runtime import EXIT_ORPHANED, ServiceFailure, service_main
from common.transport import zenoh_config

log = logging.getLogger("router")


def main(cfg: Config, args: argparse.Namespace, stop: threading.Event) -> None:
    listen = args.listen or cfg.zenoh.router_listen
    session = zenoh.open(zenoh_config(cfg.zenoh, mode="router", listen=listen))
    owner = args.owner or "standalone"
    token = session.liveliness().declare_token(keys.router_owner(owner, str(session.zid())))
    launchers: set[str] = set()

    def on_launcher(sample: zenoh.Sample) -> None:
        (launchers.add if sample.kind == zenoh.SampleKind.PUT else launchers.discard)(str(sample.key_expr))

    watch = (session.liveliness().declare_subscriber(keys.launcher_alive(args.owner), on_launcher, history=True)
             if args.owner else None)
    log.info("zenoh router %s (owner %s) listening on %s", session.zid(), owner, ", ".join(listen))
    absent_since = time.monotonic()
    try:
        while not stop.wait(0.25):
            if watch is None or launchers:
                absent_since = time.monotonic()
            elif time.monotonic() - absent_since > 2 * cfg.run.launcher_grace_s + 2:
                # (later than the services, so they learn of it through this router, not by losing it)
                raise ServiceFailure(f"launcher gone: run {args.owner!r} has had no launcher for "
                                     f"{time.monotonic() - absent_since:.0f}s; stopping", EXIT_ORPHANED)
    finally:
        del watch, token
        session.close()


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", default=None, help="endpoint, e.g. tcp/0.0.0.0:7447")
    parser.add_argument("--owner", default=None,
                        help="the run this router belongs to: it stops when that run's launcher is gone "
                             "(omit for a standalone router that several runs share)")


if __name__ == "__main__":
    service_main("router", main, _args)
