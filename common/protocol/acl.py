"""Roles and the router's access control, both read off the wiring table (common/protocol/keys.py TOPOLOGY).

Each service connects as its role's user (``pbrs-<role>``, Zenoh's user/password authentication);
the router admits only those users and lets each do what TOPOLOGY says of its role and nothing
more: a key's producers put on it (serve it, hold tokens on it), its consumers subscribe to it
(query it, watch it), everybody else neither — ``default_permission: "deny"``.

``access_control()`` builds Zenoh 1.x's ``access_control`` block as plain data (no zenoh import);
common/bus/credentials.py puts it, with the user dictionary, into the router's config.

Zenoh checks each message where it crosses the router, per direction: ``ingress`` is what a
session sends to the router, ``egress`` what the router sends on to a session. So a publisher needs
``put`` ingress, and its subscribers ``put`` egress; a subscriber's declaration travels ingress from
the subscriber and egress to the publishers (a client publisher only sends where it knows of a
subscriber); a query ingress from the querier and egress to the queryable, its reply the other
way; a liveliness token ingress from its holder and egress to its watchers. The router's own
session (its owner token, its wait for the launcher) is inside the router, where nothing is checked.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

from common.protocol.keys import SERVICES, TOPOLOGY, Link

INSIDE_THE_ROUTER = ("router",)      # TOPOLOGY names it, but its declarations never cross a transport
# the roles a session connects as: every service but the router, which admits them
ROLES = tuple(s for s in SERVICES if s not in INSIDE_THE_ROUTER)
# A router linked to another (a cell's router to the experiment's shared labeler's, zenoh.router_connect)
# logs in to it as this user, and each lets the other carry only the labeler's traffic: the keys of the
# TOPOLOGY rows that name the labeler, every message, both ways (``link_permissions``).
LINK = "link"
# Each actor logs in as itself, actor-<i> (its id, the <actor> of its keys): the access control lets it put
# transitions, metrics and its presence token only under its own id, so one actor's leaked file cannot speak
# for another or invent a new one. A folder holds ACTOR_SLOTS of them unless made with more.
ACTOR_SLOTS = 16
ACTOR_LOGIN = re.compile(r"actor-(0|[1-9][0-9]{0,5})")
FIXED_LOGINS = (*(r for r in ROLES if r != "actor"), LINK)
USER_PREFIX = "pbrs-"


def actor_logins(actors: int = ACTOR_SLOTS) -> tuple[str, ...]:
    return tuple(f"actor-{i}" for i in range(actors))


def logins(actors: int = ACTOR_SLOTS) -> tuple[str, ...]:
    """Every user a credentials folder holds: one per role but the actor's, the link's, one per actor."""
    return (*FIXED_LOGINS, *actor_logins(actors))


LOGINS = logins()                    # a default folder's


def login_of(role: str, instance: str | None = None) -> str:
    """The login a session of ``role`` uses: its role, or for an actor its own id (``actor-<i>``)."""
    if role != "actor":
        username(role)
        return role
    if not instance or not ACTOR_LOGIN.fullmatch(instance):
        raise ValueError(f"with credentials an actor logs in as its own id, actor-<i> (a credentials folder holds "
                         f"actor-0 … actor-{ACTOR_SLOTS - 1} unless made with more): {instance!r} is not one")
    return instance

PUBSUB, QUERY, LIVELINESS = "pub/sub", "queryable", "liveliness"

# what each side of a link may do, per kind: (Zenoh ACL message, flow as the router sees it)
PRODUCER_MESSAGES: dict[str, tuple[tuple[str, str], ...]] = {
    PUBSUB: (("put", "ingress"), ("declare_subscriber", "egress")),
    QUERY: (("declare_queryable", "ingress"), ("query", "egress"), ("reply", "ingress")),
    LIVELINESS: (("liveliness_token", "ingress"),),
}
CONSUMER_MESSAGES: dict[str, tuple[tuple[str, str], ...]] = {
    PUBSUB: (("declare_subscriber", "ingress"), ("put", "egress")),
    QUERY: (("query", "ingress"), ("reply", "egress"), ("declare_queryable", "egress")),
    LIVELINESS: (("declare_liveliness_subscriber", "ingress"), ("liveliness_query", "ingress"),
                 ("liveliness_token", "egress")),
}


def username(login: str) -> str:
    if login not in FIXED_LOGINS and not ACTOR_LOGIN.fullmatch(login):
        raise ValueError(f"unknown login {login!r}; the logins are {', '.join(FIXED_LOGINS)} and actor-<i>")
    return USER_PREFIX + login


def link_kinds(link: Link) -> tuple[str, ...]:
    """How a TOPOLOGY row's key is used, read off its ``how``: pub/sub, queryable, liveliness (one or more)."""
    kinds = tuple(k for k in (PUBSUB, QUERY, LIVELINESS) if k in link.how)
    if not kinds:
        raise ValueError(f"TOPOLOGY row {link.key}: how={link.how!r} says neither pub/sub, queryable nor "
                         "liveliness; the access control cannot tell what its producers and consumers do")
    return kinds


def own_source(role: str) -> str:
    """The ``<source>`` a role's metrics go out under (keys.metrics): its service's name; an actor's
    id, which starts with ``actor-`` (``$*``: the rest of the chunk, Zenoh's sub-chunk wildcard)."""
    return "actor-$*" if role == "actor" else role


def key_pattern(template: str, service: str = "*", instance: str | None = None) -> str:
    """A TOPOLOGY key template as a key expression for every run and name: each ``<placeholder>``
    becomes ``*``, and the placeholders at its end one ``**`` (services declare wildcards over
    a row's tail: ``pbrs/<run>/metrics/**``, ``pbrs/<run>/alive/launcher/*``). ``<service>`` becomes
    ``service`` and ``<source>`` its ``own_source`` where one is given (a producer's own role: nobody
    holds another role's token or puts metrics under another's name); ``instance`` (an actor's id) is
    its ``<actor>``, ``<source>`` and ``<id>``."""
    own = {"<service>": service, "<source>": own_source(service)} if service != "*" else {}
    if instance is not None:
        own.update({"<actor>": instance, "<source>": instance, "<id>": instance})
    parts = [own.get(p, p) for p in template.split("/")]
    tail = len(parts)
    while tail > 0 and parts[tail - 1].startswith("<"):
        tail -= 1
    head = ["*" if p.startswith("<") and p.endswith(">") else p for p in parts[:tail]]
    return "/".join(head + (["**"] if tail < len(parts) else []))


def _role(name: str) -> str:
    return name.rstrip("?")


def permissions(topology: tuple[Link, ...] = TOPOLOGY,
                actor: str | None = None) -> dict[str, dict[tuple[str, str], set[str]]]:
    """role → (message, flow) → the key expressions it may do it on, from the wiring table; with ``actor``
    (an actor's id) the actor role's own keys are that actor's only."""
    out: dict[str, dict[tuple[str, str], set[str]]] = {r: {} for r in ROLES}
    for link in topology:
        kinds = link_kinds(link)
        for side, table in ((link.producers, PRODUCER_MESSAGES), (link.consumers, CONSUMER_MESSAGES)):
            for name in side:
                role = _role(name)
                if role in INSIDE_THE_ROUTER:
                    continue
                if role not in out:
                    raise ValueError(f"TOPOLOGY row {link.key} names {name!r}, which is no role ({', '.join(ROLES)})")
                for kind in kinds:
                    for message_flow in table[kind]:
                        # a producer learns of every subscriber to the row (its publisher sends only
                        # where it knows of one: pbrs/<run>/metrics/** too), and puts only as itself
                        own = side is link.producers and message_flow != ("declare_subscriber", "egress")
                        pattern = key_pattern(link.key, role if own else "*",
                                              actor if own and role == "actor" else None)
                        out[role].setdefault(message_flow, set()).add(pattern)
    return out


def link_permissions(topology: tuple[Link, ...] = TOPOLOGY) -> dict[tuple[str, str], set[str]]:
    """What a linked router may carry: on each TOPOLOGY row that names the labeler (its queries, its presence,
    its metrics to the runs), every message of the row's kinds, in both flows — a link forwards the
    producers' side one way and the consumers' the other. Nothing of a run's own keys."""
    out: dict[tuple[str, str], set[str]] = {}
    for link in topology:
        if "labeler" not in {_role(n) for n in (*link.producers, *link.consumers)}:
            continue
        for kind in link_kinds(link):
            for message, _ in (*PRODUCER_MESSAGES[kind], *CONSUMER_MESSAGES[kind]):
                for flow in ("ingress", "egress"):
                    out.setdefault((message, flow), set()).add(key_pattern(link.key))
    return out


LINKED_ROUTER = "linked-router"      # the subject of the router a linking router connects to (by its Zenoh id)


def access_control(topology: tuple[Link, ...] = TOPOLOGY, link_zid: str | None = None,
                   actors: Sequence[str] = actor_logins()) -> dict[str, Any]:
    """Zenoh's ``access_control`` config block: one subject per role (its user name), one rule per
    (role, message, flow) listing the key expressions, one policy per role — the link's too; everything
    else denied. The actor role's rules are in two parts: what every actor may do (subject ``actor``: every
    actor's user) and, per actor of ``actors`` (their logins), its own keys. With ``link_zid`` (a router
    that links to the shared labeler's), the router of that Zenoh id gets the link's rules as well."""
    rules, subjects, policies = [], [], []

    def add(subject: str, users: list[str], allowed: dict[tuple[str, str], set[str]]) -> list[str]:
        ids = []
        for (message, flow), key_exprs in sorted(allowed.items()):
            if not key_exprs:
                continue
            rule_id = f"{subject}/{message}/{flow}"
            rules.append({"id": rule_id, "messages": [message], "flows": [flow], "permission": "allow",
                          "key_exprs": sorted(key_exprs)})
            ids.append(rule_id)
        if ids:
            subjects.append({"id": subject, "usernames": users})
            policies.append({"id": subject, "rules": ids, "subjects": [subject]})
        return ids

    every = permissions(topology)
    for role, allowed in {**every, LINK: link_permissions(topology)}.items():
        if role != "actor":
            ids = add(role, [username(role)], allowed)
            if role == LINK and link_zid and ids:
                subjects.append({"id": LINKED_ROUTER, "zids": [link_zid]})
                policies.append({"id": LINKED_ROUTER, "rules": ids, "subjects": [LINKED_ROUTER]})
            continue
        own = {a: permissions(topology, actor=a)["actor"] for a in actors}
        # what is the same for every actor (what it takes, and what it puts that has no id in its key)
        shared = {mf: set.intersection(*(o.get(mf, set()) for o in own.values())) for mf in allowed} if own else {}
        add("actor", [username(a) for a in actors], shared)
        for a, mine in own.items():
            add(a, [username(a)], {mf: pats - shared.get(mf, set()) for mf, pats in mine.items()})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
