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

from common.bus import credentials
from common.bus.transport import Bus
from common.config import Config
from common.protocol import keys
from common.runtime import service_main

log = logging.getLogger("router")


def main(cfg: Config, args: argparse.Namespace, stop: threading.Event) -> None:
    listen = args.listen or cfg.zenoh.router_listen
    owner = args.owner or "standalone"
    if not args.owner:   # make router: secure by default, with the checkout's credentials (made here the first time)
        credentials.log_login(log, credentials.default_login(cfg.zenoh, cfg.run.runs_dir, starts_router=True))
    # an owned router follows its run's launcher, later than the services (2 × grace + 2 s), so they
    # learn that their launcher is gone through this router rather than by losing it
    bus = Bus(cfg.zenoh, "", "router", stop=stop, mode="router", listen=listen, follow_launcher=args.owner,
              launcher_grace_s=2 * cfg.run.launcher_grace_s + 2)
    bus.declare_token(keys.router_owner(owner, bus.zid))
    log.info("zenoh router %s (owner %s) listening on %s", bus.zid, owner, ", ".join(listen))
    try:
        while not bus.should_stop():
            stop.wait(0.25)
    finally:
        bus.close()


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", default=None, help="endpoint, e.g. tcp/0.0.0.0:7447")
    parser.add_argument("--owner", default=None,
                        help="the run this router belongs to: it stops when that run's launcher is gone "
                             "(omit for a standalone router that several runs share)")


if __name__ == "__main__":
    service_main("router", main, _args)
