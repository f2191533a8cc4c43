"""Every Zenoh key expression, and the topology they make.

One run is one namespace, ``pbrs/<run>/…``. The labeler lives outside any run
(``pbrs/labeler/<name>/…``) so that several runs — seeds, tasks — can share one.

TOPOLOGY is the whole wiring in one table: what flows, who puts it, who takes it. With
``zenoh.credentials`` the router lets each role do only what this table says of it (common/protocol/acl.py
reads the access control off it: a row's ``how`` must say pub/sub, queryable or liveliness).
"""

from __future__ import annotations

from dataclasses import dataclass

ROOT = "pbrs"
RESERVED = ("labeler", "router")     # namespaces under pbrs/ that are not runs


def _ns(run: str) -> str:
    if not run or any(c in run for c in "/*$?#") or run.strip() != run:
        raise ValueError(f"run name {run!r} must be non-empty, without '/', '*', '$', '?', '#' or spaces at the ends")
    if run in RESERVED:
        raise ValueError(f"run name {run!r} is reserved (the namespace pbrs/{run}/ is not a run's)")
    return f"{ROOT}/{run}"


def transitions(run: str, actor: str) -> str:
    return f"{_ns(run)}/transitions/{actor}"


def all_transitions(run: str) -> str:
    return f"{_ns(run)}/transitions/*"


def credit(run: str) -> str:
    return f"{_ns(run)}/credit"


def policy(run: str) -> str:
    return f"{_ns(run)}/weights/policy"


def eval_policy(run: str) -> str:
    """The learner's evaluation snapshots: π_θ at exactly each evaluation env step (common/cores/evaluator.py)."""
    return f"{_ns(run)}/weights/eval"


def potential(run: str) -> str:
    return f"{_ns(run)}/weights/potential"


def metrics(run: str, source: str) -> str:
    return f"{_ns(run)}/metrics/{source}"


def all_metrics(run: str) -> str:
    return f"{_ns(run)}/metrics/**"


def run_info(run: str) -> str:
    return f"{_ns(run)}/info"


def control(run: str) -> str:
    return f"{_ns(run)}/control"


def alive(run: str, service: str, instance: str) -> str:
    return f"{_ns(run)}/alive/{service}/{instance}"


def launcher_alive(run: str) -> str:
    """The run's launcher token: every service of the run follows it and stops when it is gone. Its
    last part is the launcher's incarnation, which its stop Control names (common/bus/transport.py)."""
    return f"{_ns(run)}/alive/launcher/*"


def router_owner(owner: str, zid: str) -> str:
    """A router's liveliness token, naming the run that owns it (``standalone``: no run)."""
    return f"{ROOT}/router/{owner}/{zid}"


def all_routers() -> str:
    return f"{ROOT}/router/**"


def all_alive(run: str) -> str:
    return f"{_ns(run)}/alive/**"


def labeler_queries(name: str) -> str:
    return f"{ROOT}/labeler/{name}/pairs"


def labeler_alive(name: str, instance: str) -> str:
    return f"{ROOT}/labeler/{name}/alive/{instance}"


SERVICES = ("launcher", "router", "labeler", "potential_trainer", "learner", "evaluator", "actor")


@dataclass(frozen=True)
class Link:
    """One key of the wiring. ``producers`` put (publish, serve, or hold a token on) it; ``consumers``
    take (subscribe, query, or watch) it — service names from SERVICES; a trailing ``?`` marks one
    that does so only in some runs (``note`` says when). tests/test_system.py checks this table
    against the keys each service of a real run declares."""
    key: str
    message: str
    how: str
    producers: tuple[str, ...]
    consumers: tuple[str, ...]
    note: str = ""


RUN_SERVICES = ("actor", "learner", "potential_trainer", "evaluator")   # those in the run's namespace
FOLLOWERS = (*RUN_SERVICES, "labeler?", "router?")   # follow the launcher token (launcher-started, owned)

TOPOLOGY: tuple[Link, ...] = (
    Link("pbrs/<run>/transitions/<actor>", "TransitionChunk", "pub/sub, reliable, blocking",
         ("actor",), ("learner", "potential_trainer"), "learner: replay 𝓑; potential trainer: image reservoir 𝓘"),
    Link("pbrs/<run>/credit", "Credit", "pub/sub", ("learner",), ("actor", "potential_trainer", "launcher"),
         "actors: bounded lag; trainer: the K clock; launcher: the budget"),
    Link("pbrs/<run>/weights/policy", "Weights(kind=policy)", "pub/sub + queryable for late joiners",
         ("learner",), ("actor",)),
    Link("pbrs/<run>/weights/eval", "Weights(kind=policy, meta.eval)", "pub/sub, blocking + queryable (newest)",
         ("learner",), ("evaluator",), "a snapshot at each multiple of eval.every_steps and at the budget, "
         "after the updates owed up to it; the evaluator takes every one, in order"),
    Link("pbrs/<run>/weights/potential", "Weights(kind=potential)", "pub/sub + queryable for late joiners",
         ("potential_trainer",), ("learner",), "the learner relabels Φ"),
    Link("pbrs/labeler/<name>/pairs", "LabelRequest → LabelReply", "queryable (request/reply)",
         ("labeler",), ("potential_trainer",), "outside any run: several runs may share one labeler"),
    Link("pbrs/<run>/metrics/<source>", "Metrics", "pub/sub", (*RUN_SERVICES, "labeler", "launcher"), ("launcher",),
         "the launcher writes metrics.csv and TensorBoard; <source> is the producer's own name (an actor's id, "
         "actor-…): the access control lets each put only under its own"),
    Link("pbrs/<run>/info", "RunInfo", "queryable", ("launcher",), ("actor?",), "an extra actor joining (--join)"),
    Link("pbrs/<run>/control", "Control", "pub/sub", ("launcher",), (*RUN_SERVICES, "launcher"),
         "stop; the launcher hears its own"),
    Link("pbrs/<run>/alive/<service>/<id>", "liveliness token", "liveliness", (*RUN_SERVICES, "launcher"),
         ("launcher", *FOLLOWERS), "the launcher logs joins and leaves; everyone follows the launcher's own "
         "token (gone → the service stops: no orphans)"),
    Link("pbrs/labeler/<name>/alive/<id>", "liveliness token", "liveliness", ("labeler",), ("potential_trainer",),
         "a trainer waiting for labels says whether its labeler is up"),
    Link("pbrs/router/<owner>/<zid>", "liveliness token", "liveliness", ("router",), ("launcher?",),
         "a launcher on a router it does not own: warned if another run owns it"),
)


def topology_table() -> str:
    rows = [("key expression", "message", "how", "put by", "taken by")]
    rows += [(l.key, l.message, l.how, ", ".join(l.producers), ", ".join(l.consumers)) for l in TOPOLOGY]
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


PRODUCING, CONSUMING = ("put", "serve", "token"), ("subscribe", "request", "watch")


def topology_link(key: str) -> Link | None:
    """The TOPOLOGY row a concrete or wildcard key expression (as a service declares it) belongs to."""
    got = key.split("/")
    best, best_literal = None, -1
    for link in TOPOLOGY:
        want = link.key.split("/")
        if got[-1] == "**" and len(got) - 1 <= len(want):
            got_head, want = got[:-1], want[:len(got) - 1]
        elif len(got) != len(want):
            continue
        else:
            got_head = got
        if not all(w == g or (w.startswith("<") and w.endswith(">")) for w, g in zip(want, got_head)):
            continue
        literal = sum(w == g for w, g in zip(want, got_head))     # the most specific row wins
        if literal > best_literal:
            best, best_literal = link, literal
    return best
