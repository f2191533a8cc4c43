"""`make credentials`: per-role Zenoh credentials and the router's access control, for a shared network.

    python -m services.credentials --out credentials [--listen tcp/0.0.0.0:7447] [--router-config FILE]

    python -m services.credentials --out credentials --actors 40      # actor logins actor-0 … actor-39

writes into the folder (0700; every file 0600) one ``<login>.json`` per role (user ``pbrs-<role>``,
a random password) — an actor's is its own id, ``actor-<i>.json`` (``--actors``, default 16), and the access
control lets each actor put only under its own id — ``dictionary.txt`` for the router, and ``router.json5`` (or ``--router-config``):
a zenohd config with that dictionary and the access control generated from common/protocol/keys.py
TOPOLOGY. Running it again makes new passwords for every role (rotation: restart the router and
the services afterwards). Runs use it with ``zenoh.credentials=<folder>``; deploy/security.md.
``--check`` only checks a folder: every role's file and the dictionary there and private.
"""

from __future__ import annotations

import argparse
import sys

from common.bus import credentials
from common.protocol.acl import ACTOR_SLOTS, logins, username


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.credentials", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="credentials", help="the credentials folder (default: credentials)")
    parser.add_argument("--listen", action="append", default=None,
                        help="the endpoint(s) the generated router config listens on (default tcp/0.0.0.0:7447)")
    parser.add_argument("--router-config", default=None,
                        help="where to write the zenohd config (default <out>/router.json5)")
    parser.add_argument("--no-access-control", dest="acl", action="store_false",
                        help="the router config checks credentials only, not what each role may do")
    parser.add_argument("--actors", type=int, default=ACTOR_SLOTS,
                        help=f"actor logins, actor-0 … actor-<N-1> (default {ACTOR_SLOTS}): a run's actors and those "
                             "that join it")
    parser.add_argument("--check", action="store_true", help="check the folder instead of writing it")
    args = parser.parse_args(argv)
    if args.actors < 1:
        print("error: --actors must be at least 1", file=sys.stderr)
        return 2
    if args.check:
        problems = credentials.missing(args.out, logins(args.actors), router=True)
        for p in problems:
            print(f"error: {p}", file=sys.stderr)
        if not problems:
            print(f"{args.out}: credentials for {', '.join(logins(args.actors))} and the router's dictionary, "
                  "all private")
        return 2 if problems else 0
    written = credentials.write_credentials(args.out, args.listen or ["tcp/0.0.0.0:7447"], args.router_config,
                                            acl=args.acl, actors=args.actors)
    print(f"credentials in {args.out}/ (new passwords: restart the router and every service that uses them)")
    for role in logins(args.actors):
        print(f"  {written[role]}  user {username(role)}")
    print(f"  {written['dictionary']}  the router's users\n"
          f"  {written['router_config']}  zenohd -c {written['router_config']}"
          f"{'' if args.acl else '  (no access control)'}\n"
          f"runs: make up ARGS=\"zenoh.credentials={args.out}\"; actors elsewhere: deploy/join-actor.sh "
          f"--credentials <folder with actor-<i>.json> ... <i>; deploy/security.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
