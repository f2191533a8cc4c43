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

from typing import Any

from common.protocol.keys import SERVICES, TOPOLOGY, Link

INSIDE_THE_ROUTER = ("router",)      # TOPOLOGY names it, but its declarations never cross a transport
# the roles a session connects as: every service but the router, which admits them
ROLES = tuple(s for s in SERVICES if s not in INSIDE_THE_ROUTER)
# A router linked to another (a cell's router to the experiment's shared labeler's, zenoh.router_connect)
# logs in to it as this user, and each lets the other carry only the labeler's traffic: the keys of the
# TOPOLOGY rows that name the labeler, every message, both ways (``link_permissions``).
LINK = "link"
LOGINS = (*ROLES, LINK)              # every user a credentials folder holds
USER_PREFIX = "pbrs-"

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


def username(role: str) -> str:
    if role not in LOGINS:
        raise ValueError(f"unknown role {role!r}; the roles are {', '.join(LOGINS)}")
    return USER_PREFIX + role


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


def key_pattern(template: str, service: str = "*") -> str:
    """A TOPOLOGY key template as a key expression for every run and name: each ``<placeholder>``
    becomes ``*``, and the placeholders at its end one ``**`` (services declare wildcards over
    a row's tail: ``pbrs/<run>/metrics/**``, ``pbrs/<run>/alive/launcher/*``). ``<service>`` becomes
    ``service`` and ``<source>`` its ``own_source`` where one is given (a producer's own role: nobody
    holds another role's token or puts metrics under another's name)."""
    own = {"<service>": service, "<source>": own_source(service)} if service != "*" else {}
    parts = [own.get(p, p) for p in template.split("/")]
    tail = len(parts)
    while tail > 0 and parts[tail - 1].startswith("<"):
        tail -= 1
    head = ["*" if p.startswith("<") and p.endswith(">") else p for p in parts[:tail]]
    return "/".join(head + (["**"] if tail < len(parts) else []))


def _role(name: str) -> str:
    return name.rstrip("?")


def permissions(topology: tuple[Link, ...] = TOPOLOGY) -> dict[str, dict[tuple[str, str], set[str]]]:
    """role → (message, flow) → the key expressions it may do it on, from the wiring table."""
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
                        pattern = key_pattern(link.key, role if own else "*")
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


def access_control(topology: tuple[Link, ...] = TOPOLOGY, link_zid: str | None = None) -> dict[str, Any]:
    """Zenoh's ``access_control`` config block: one subject per role (its user name), one rule per
    (role, message, flow) listing the key expressions, one policy per role — the link's too; everything
    else denied. With ``link_zid`` (a router that links to the shared labeler's), the router of that Zenoh
    id gets the link's rules as well."""
    rules, subjects, policies = [], [], []
    for role, allowed in {**permissions(topology), LINK: link_permissions(topology)}.items():
        ids = []
        for (message, flow), key_exprs in sorted(allowed.items()):
            rule_id = f"{role}/{message}/{flow}"
            rules.append({"id": rule_id, "messages": [message], "flows": [flow], "permission": "allow",
                          "key_exprs": sorted(key_exprs)})
            ids.append(rule_id)
        if not ids:
            continue
        subjects.append({"id": role, "usernames": [username(role)]})
        policies.append({"id": role, "rules": ids, "subjects": [role]})
        if role == LINK and link_zid:
            subjects.append({"id": LINKED_ROUTER, "zids": [link_zid]})
            policies.append({"id": LINKED_ROUTER, "rules": ids, "subjects": [LINKED_ROUTER]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
