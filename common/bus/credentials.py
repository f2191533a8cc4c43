"""The credentials folder (``make credentials``, ``zenoh.credentials``): who may connect, as which role.

One file per login, ``<login>.json`` — ``{"user": "pbrs-<login>", "password": "…"}`` — read by that
role's services (every role but the actor's is one login; each actor is its own, ``actor-<i>.json``); ``dictionary.txt`` — every role's ``user:password``, one a line (Zenoh's
``transport.auth.usrpwd.dictionary_file``) — read by the router; ``router.json5`` — a zenohd
config with that dictionary and the access control (common/protocol/acl.py), the drop-in for
``python -m services.router`` with ``zenoh.credentials`` set. Every file is the owner's only
(mode 0600, the folder 0700); a file that others may read is refused, as ssh refuses a key.

A machine needs only the files of what runs there (deploy/security.md): an actor's machine
its actors' ``actor-<i>.json``, the router's machine ``dictionary.txt``.
"""

from __future__ import annotations

import json
import os
import secrets
import stat
from pathlib import Path
from typing import Any

from common.config import ConfigError
from common.durable import write_atomic
from common.protocol.acl import ACTOR_LOGIN, ACTOR_SLOTS, LINK, USER_PREFIX, access_control, logins, username

CHECKOUT = ".credentials"   # <run.runs_dir>/.credentials: the checkout's own folder (checkout_login)
DICTIONARY = "dictionary.txt"
ROUTER_CONFIG = "router.json5"
PASSWORD_BYTES = 32          # secrets.token_urlsafe: 43 characters, no ':' (the dictionary's separator)
LINK_ZID_BYTES = 8           # the linked router's Zenoh id: 16 hex digits


class CredentialsError(ConfigError):
    """A credentials folder or file that is missing, unreadable, malformed or readable by others."""


def role_file(login: str) -> str:
    username(login)               # an unknown login is a ValueError naming the logins
    return f"{login}.json"


def _folder(folder: str | Path) -> Path:
    path = Path(folder).expanduser()
    if not path.is_dir():
        raise CredentialsError(f"zenoh.credentials: no credentials folder {path} (`make credentials` makes one; "
                               "deploy/security.md)")
    return path


def _private(path: Path, what: str) -> Path:
    if not path.is_file():
        raise CredentialsError(f"credentials folder {path.parent} has no {path.name} ({what}); `make credentials` "
                               f"writes it — copy it from the machine where it was made (deploy/security.md)")
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise CredentialsError(f"{path} is readable by others (mode {mode:04o}): chmod 600 {path}")
    return path


def role_credentials(folder: str | Path, role: str) -> tuple[str, str]:
    """The user and password a service of ``role`` (a login: a role, or an actor's id) connects with, from
    ``<folder>/<role>.json``."""
    what = (f"{role}'s user and password; the folder holds one per actor, actor-0 … (make credentials ACTORS=N "
            f"for more than {ACTOR_SLOTS})" if ACTOR_LOGIN.fullmatch(role) else f"the {role} role's user and password")
    path = _private(_folder(folder) / role_file(role), what)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CredentialsError(f"cannot read {path}: {e}") from None
    user, password = (data.get("user"), data.get("password")) if isinstance(data, dict) else (None, None)
    if not (isinstance(user, str) and user and isinstance(password, str) and password):
        raise CredentialsError(f"{path}: expected {{\"user\": \"{username(role)}\", \"password\": \"…\"}}")
    return user, password


def link_zid(folder: str | Path) -> str:
    """The Zenoh id a router that others link to takes (``link.json``'s ``zid``), which their access control
    trusts with the labeler's traffic."""
    path = _private(_folder(folder) / role_file(LINK), "the link's login and the linked router's id")
    try:
        zid = json.loads(path.read_text()).get("zid")
    except (OSError, ValueError, AttributeError) as e:
        raise CredentialsError(f"cannot read {path}: {e}") from None
    if not (isinstance(zid, str) and len(zid) == 2 * LINK_ZID_BYTES and all(c in "0123456789abcdef" for c in zid)
            and zid[0] != "0"):
        raise CredentialsError(f"{path}: no zid of {2 * LINK_ZID_BYTES} hex digits (made by an older "
                               "`make credentials`? make them again)")
    return zid


def new_zid() -> str:
    """A random Zenoh id of ``LINK_ZID_BYTES`` bytes as Zenoh writes one: lower-case hex, no leading 0."""
    return f"{secrets.randbits(8 * LINK_ZID_BYTES) | 1 << (8 * LINK_ZID_BYTES - 1):x}"


def dictionary_file(folder: str | Path) -> Path:
    """The router's user/password dictionary, as an absolute path (Zenoh reads it when the router opens)."""
    return _private(_folder(folder) / DICTIONARY, "the router's user/password dictionary").resolve()


def actors_of(folder: str | Path) -> list[str]:
    """The actor logins the router's dictionary holds (its access control gives each its own keys)."""
    users = [line.split(":", 1)[0] for line in dictionary_file(folder).read_text().splitlines() if ":" in line]
    found = [u[len(USER_PREFIX):] for u in users if u.startswith(USER_PREFIX)]
    return sorted((a for a in found if ACTOR_LOGIN.fullmatch(a)), key=lambda a: int(a.split("-")[1]))


def missing(folder: str | Path, roles: list[str] | tuple[str, ...], router: bool, link: bool = False) -> list[str]:
    """What a machine starting ``roles`` (and the router, if ``router``; a router that links to another or
    is linked to, if ``link``) lacks in ``folder``: each problem named, empty when nothing does (the
    launcher checks before anything starts)."""
    problems = []
    checks = [lambda r=r: role_credentials(folder, r) for r in dict.fromkeys(roles)]
    if router:
        checks.append(lambda: dictionary_file(folder))
    if link:
        checks.append(lambda: link_zid(folder))
    for check in checks:
        try:
            check()
        except CredentialsError as e:
            problems.append(str(e))
            if "no credentials folder" in str(e):
                break
    return problems


def router_settings(folder: str | Path, acl: bool = True, links_to: bool = False,
                    serves_links: bool = False) -> dict[str, Any]:
    """The router's config entries (Zenoh config paths → values) that admit only the roles' users
    and, with ``acl``, let each do only what TOPOLOGY says (common/protocol/acl.py).

    Router to router (a cell's router and the experiment's shared labeler's): the linking router
    (``links_to``) logs in as the link user, which the other's access control lets carry the labeler's
    traffic. The router it connects to is never named by a user name on its side (Zenoh learns one only
    from the sessions a router accepts), so the router others link to (``serves_links``) takes the
    folder's link id (``link_zid``) and the linking router's access control gives that id the same rights."""
    out: dict[str, Any] = {"transport/auth/usrpwd/dictionary_file": str(dictionary_file(folder))}
    if links_to or serves_links:
        user, password = role_credentials(folder, LINK)
        out.update({"transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": password})
    if serves_links:
        out["id"] = link_zid(folder)
    if acl:
        out["access_control"] = access_control(link_zid=link_zid(folder) if links_to else None,
                                               actors=actors_of(folder))
    return out


def client_settings(folder: str | Path, role: str) -> dict[str, Any]:
    """A session's config entries that log it in as ``role``."""
    user, password = role_credentials(folder, role)
    return {"transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": password}


def ensure_credentials(folder: str | Path, listen: list[str], link: bool = False) -> bool:
    """Make ``folder``'s credentials once (every login, the dictionary, the router's config) unless it has
    them — with ``link``, the link's login and id too; several processes starting at once make it once
    (a lock beside the folder). Whether it made them."""
    import fcntl

    path = Path(folder).expanduser()
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.parent / f"{path.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not missing(path, logins(1), router=True, link=link):   # a folder made with fewer actors is kept
            return False
        write_credentials(path, listen)
        return True


def checkout_login(runs_dir: str | Path, listen: list[str], starts_router: bool) -> tuple[str, str]:
    """Secure by default, for a process given no ``zenoh.credentials``: ``(folder, line)``.

    One that starts a router (a run's launcher, ``make labeler``, ``make router``) makes the checkout's own
    folder, ``<runs_dir>/.credentials``, the first time (``line`` says so; empty later) and logs in with it.
    One that uses a router it did not start, or links its router to one, logs in with that folder when it is
    complete, since that router was most likely started from this checkout (``line`` names the folder and
    what to do when it was not). Neither: ``("", warning)`` — the process stays open."""
    folder = Path(runs_dir).expanduser() / CHECKOUT
    if starts_router:
        made = ensure_credentials(folder, listen)      # several starting at once make it once
        return str(folder.resolve()), (f"credentials: made {folder}/ (per-role logins and the router's access "
                                       "control; later runs, make labeler and make router here reuse it)"
                                       if made else "")
    if not missing(folder, logins(1), router=True, link=True):
        return str(folder.resolve()), (f"credentials: logging in with this checkout's {folder}/ (make labeler, "
                                       "make router and every run here make and use it); a router started with "
                                       "other credentials refuses the login: give zenoh.credentials=<its folder>, "
                                       "or zenoh.auth=none for an open router")
    return "", (f"not authenticated: {folder}/ does not exist yet, so there is no login to use; give "
                "zenoh.credentials (make credentials, deploy/security.md), or start the router with make "
                "labeler / make router from this checkout")


def default_login(z: Any, runs_dir: str | Path, starts_router: bool) -> str:
    """``checkout_login`` applied to ``z`` (a ZenohSettings given no ``zenoh.credentials``: a run's launcher,
    ``make labeler``, ``make router``): sets ``z.credentials`` unless ``zenoh.auth=none`` or peers; the line
    to show ('' for none; a warning starts with "not authenticated")."""
    if z.credentials:
        return ""
    if z.auth == "none" or z.mode != "client":
        why = "zenoh.auth=none" if z.auth == "none" else f"zenoh.mode={z.mode}"
        return (f"not authenticated: {why}; any process that reaches the router may join (leave zenoh.auth at "
                "its default, in client mode, for per-role credentials)")
    folder, line = checkout_login(runs_dir, z.router_listen, starts_router)
    z.credentials = folder
    return line


def log_login(log: Any, line: str) -> None:
    """``default_login``'s line in a service's log: a warning when the process stays open."""
    if line:
        (log.warning if line.startswith("not authenticated") else log.info)("%s", line)


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` readable by the owner only, replacing it at once (a service that
    reads it meanwhile sees the old file or the new one, never half of one)."""
    write_atomic(path, text, mode=0o600)


def _nested(settings: dict[str, Any]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for dotted, value in settings.items():
        node = tree
        *parents, leaf = dotted.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree


def router_config_text(folder: str | Path, listen: list[str], acl: bool = True) -> str:
    """A zenohd config (JSON5) for a router that admits the folder's users, with the access control."""
    conf = {"mode": "router", "listen": {"endpoints": list(listen)}, "scouting": {"multicast": {"enabled": False}},
            **_nested(router_settings(folder, acl))}
    return ("// The run's Zenoh router with per-role credentials and access control, generated by\n"
            "// `make credentials` (python -m services.credentials) from common/protocol/keys.py TOPOLOGY: do not edit,\n"
            "// generate again. zenohd -c <this file>; see deploy/security.md.\n" + json.dumps(conf, indent=2) + "\n")


def write_credentials(folder: str | Path, listen: list[str], router_config: str | Path | None = None,
                      acl: bool = True, actors: int = ACTOR_SLOTS) -> dict[str, Path]:
    """Make (or remake, with new passwords: rotation) every login's credentials in ``folder`` (each role's,
    the link's, ``actors`` actors'), the router's dictionary and its zenohd config (``router_config``,
    default ``<folder>/router.json5``). Returns what was written, by login name."""
    path = Path(folder).expanduser()
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, 0o700)
    written: dict[str, Path] = {}
    lines = []
    wanted = logins(actors)
    for stale in path.glob("actor*.json"):            # an older folder's actor.json, or actors beyond the count
        if stale.stem not in wanted:
            stale.unlink()
    for role in wanted:
        user, password = username(role), secrets.token_urlsafe(PASSWORD_BYTES)
        login = {"user": user, "password": password, **({"zid": new_zid()} if role == LINK else {})}
        _write_private(path / role_file(role), json.dumps(login) + "\n")
        written[role] = path / role_file(role)
        lines.append(f"{user}:{password}\n")
    _write_private(path / DICTIONARY, "".join(lines))
    written["dictionary"] = path / DICTIONARY
    target = Path(router_config).expanduser() if router_config else path / ROUTER_CONFIG
    target.parent.mkdir(parents=True, exist_ok=True)
    _write_private(target, router_config_text(path, listen, acl))
    written["router_config"] = target
    return written
