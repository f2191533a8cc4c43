"""`make credentials`: per-role Zenoh credentials and the router's access control, for a shared network.

    python -m services.credentials --out credentials [--listen tcp/0.0.0.0:7447] [--router-config FILE]

writes into the folder (0700; every file 0600) one ``<role>.json`` per role (user ``pbrs-<role>``,
a random password), ``dictionary.txt`` for the router, and ``router.json5`` (or ``--router-config``):
a zenohd config with that dictionary and the access control generated from common/protocol/keys.py
TOPOLOGY. Running it again makes new passwords for every role (rotation: restart the router and
the services afterwards). Runs use it with ``zenoh.credentials=<folder>``; deploy/security.md.
``--check`` only checks a folder: every role's file and the dictionary there and private.
"""

from __future__ import annotations

import argparse
import sys

from common.bus import credentials
from common.protocol.acl import ROLES, username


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
    parser.add_argument("--check", action="store_true", help="check the folder instead of writing it")
    args = parser.parse_args(argv)
    if args.check:
        problems = credentials.missing(args.out, ROLES, router=True)
        for p in problems:
            print(f"error: {p}", file=sys.stderr)
        if not problems:
            print(f"{args.out}: credentials for {', '.join(ROLES)} and the router's dictionary, all private")
        return 2 if problems else 0
    written = credentials.write_credentials(args.out, args.listen or ["tcp/0.0.0.0:7447"], args.router_config,
                                            acl=args.acl)
    print(f"credentials in {args.out}/ (new passwords: restart the router and every service that uses them)")
    for role in ROLES:
        print(f"  {written[role]}  user {username(role)}")
    print(f"  {written['dictionary']}  the router's users\n"
          f"  {written['router_config']}  zenohd -c {written['router_config']}"
          f"{'' if args.acl else '  (no access control)'}\n"
          f"runs: make up ARGS=\"zenoh.credentials={args.out}\"; actors elsewhere: deploy/join-actor.sh "
          f"--credentials <folder with actor.json> ...; deploy/security.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
