"""Router: a Zenoh session in router mode that every other process connects to.

``zenohd`` is the drop-in for production; this one needs nothing but the Python package.
"""

from __future__ import annotations

import argparse
import logging
import threading

import zenoh

from common.config import Config
from common.runtime import service_main
from common.transport import zenoh_config

log = logging.getLogger("router")


def main(cfg: Config, args: argparse.Namespace, stop: threading.Event) -> None:
    listen = args.listen or cfg.zenoh.router_listen
    session = zenoh.open(zenoh_config(cfg.zenoh, mode="router", listen=listen))
    log.info("zenoh router %s listening on %s", session.zid(), ", ".join(listen))
    try:
        stop.wait()
    finally:
        session.close()


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", default=None, help="endpoint, e.g. tcp/0.0.0.0:7447")


if __name__ == "__main__":
    service_main("router", main, _args)
