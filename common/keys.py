"""Every Zenoh key expression, and the topology they make.

One run is one namespace, ``pbrs/<run>/…``. The labeler lives outside any run
(``pbrs/labeler/<name>/…``) so that several runs — seeds, tasks — can share one.

TOPOLOGY is the whole wiring in one table: what flows, who puts it, who takes it.
"""

from __future__ import annotations

from dataclasses import dataclass

ROOT = "pbrs"


def _ns(run: str) -> str:
    if not run or any(c in run for c in "/*$?#") or run.strip() != run:
        raise ValueError(f"run name {run!r} must be non-empty, without '/', '*', '$', '?', '#' or spaces at the ends")
    return f"{ROOT}/{run}"


def transitions(run: str, actor: str) -> str:
    return f"{_ns(run)}/transitions/{actor}"


def all_transitions(run: str) -> str:
    return f"{_ns(run)}/transitions/*"


def credit(run: str) -> str:
    return f"{_ns(run)}/credit"


def policy(run: str) -> str:
    return f"{_ns(run)}/weights/policy"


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
    """The run's launcher token: every service of the run follows it and stops when it is gone."""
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


@dataclass(frozen=True)
class Link:
    key: str
    message: str
    how: str
    producers: str
    consumers: str


TOPOLOGY: tuple[Link, ...] = (
    Link("pbrs/<run>/transitions/<actor>", "TransitionChunk", "pub/sub, reliable, blocking",
         "actor", "learner (replay), potential trainer (image reservoir 𝓘)"),
    Link("pbrs/<run>/credit", "Credit", "pub/sub", "learner", "actors (bounded lag), potential trainer (K clock)"),
    Link("pbrs/<run>/weights/policy", "Weights(kind=policy)", "pub/sub + queryable for late joiners",
         "learner", "actors, evaluator"),
    Link("pbrs/<run>/weights/potential", "Weights(kind=potential)", "pub/sub + queryable for late joiners",
         "potential trainer", "learner (relabels Φ)"),
    Link("pbrs/labeler/<name>/pairs", "LabelRequest → LabelReply", "queryable (request/reply)",
         "potential trainer (asks)", "labeler (answers)"),
    Link("pbrs/<run>/metrics/<source>", "Metrics", "pub/sub", "every service", "launcher (metrics.csv, TensorBoard)"),
    Link("pbrs/<run>/info", "RunInfo", "queryable", "launcher", "a process joining the run (extra actor)"),
    Link("pbrs/<run>/control", "Control", "pub/sub", "launcher", "every service of the run"),
    Link("pbrs/<run>/alive/<service>/<id>", "liveliness token", "liveliness", "every service", "launcher, anyone"),
    Link("pbrs/labeler/<name>/alive/<id>", "liveliness token", "liveliness", "labeler", "potential trainers"),
    Link("pbrs/<run>/alive/launcher/launcher", "liveliness token", "liveliness", "launcher",
         "every service of the run (gone → the service stops: no orphans)"),
    Link("pbrs/router/<owner>/<zid>", "liveliness token", "liveliness", "router (owner: a run or standalone)",
         "launchers (a run on another run's router is warned)"),
)


def topology_table() -> str:
    rows = [("key expression", "message", "how", "put by", "taken by")]
    rows += [(l.key, l.message, l.how, l.producers, l.consumers) for l in TOPOLOGY]
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)
