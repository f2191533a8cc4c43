"""What every service entry point shares: command line, config, logging, signals."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from common.config import Config, ConfigError, load_config


def save_atomic(obj: object, path: Path) -> None:
    """torch.save through a temporary file, so a crash never leaves a half-written checkpoint."""
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)


def add_config_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", default=None, help="config profile: paper (GPU defaults) or a configs/<name>.yaml")
    parser.add_argument("--config", action="append", default=[], help="YAML file(s) merged over the profile")
    parser.add_argument("overrides", nargs="*", help="section.field=value overrides, e.g. run.steps=5000")


def config_from_args(args: argparse.Namespace) -> Config:
    try:
        return load_config(args.profile, args.config, args.overrides)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def setup_logging(name: str) -> None:
    logging.basicConfig(level=os.environ.get("PBRS_LOG", "INFO").upper(),
                        format=f"%(asctime)s {name:>10} %(levelname)s %(message)s", datefmt="%H:%M:%S")


def stop_event() -> threading.Event:
    """An event set by SIGTERM or SIGINT, so loops end at a step boundary and clean up."""
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def service_main(name: str, main: Callable[[Config, argparse.Namespace, threading.Event], None],
                 extra: Callable[[argparse.ArgumentParser], None] | None = None) -> None:
    parser = argparse.ArgumentParser(prog=f"python -m services.{name}")
    add_config_args(parser)
    if extra:
        extra(parser)
    args = parser.parse_args()
    setup_logging(args.__dict__.get("id") or name)
    os.environ.setdefault("MUJOCO_GL", "egl")
    cfg = config_from_args(args)
    main(cfg, args, stop_event())
