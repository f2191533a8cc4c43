"""The services and the data between them, drawn from ``common.protocol.keys.TOPOLOGY``: docs/figures/topology.png.

    python -m experiments.topology [--out docs/figures/topology.png]

One box per service, one arrow per (producer, consumer) of every key that carries data, labelled with its
message; the Metrics every service sends the launcher, the launcher's Control and the liveliness tokens
are one grey arrow each (the table in docs/architecture.md has every key). Redraw it when TOPOLOGY
changes (tests/test_topology_figure.py checks that every arrow drawn is a TOPOLOGY row).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

from common.protocol.keys import TOPOLOGY  # noqa: E402

# where each service's box stands (x, y in [0, 1]); actors are several processes
PLACE = {"actor": (0.12, 0.55), "learner": (0.50, 0.55), "evaluator": (0.88, 0.55),
         "potential_trainer": (0.50, 0.18), "labeler": (0.88, 0.18), "launcher": (0.50, 0.90)}
LABEL = {"actor": "actors ×N\n(env, SAC policy)", "learner": "learner\n(SAC, replay $\\mathcal{B}$, $\\Phi$ relabel)",
         "evaluator": "evaluator", "potential_trainer": "potential trainer\n($\\mathcal{I}$, $\\mathcal{D}$, $r_\\psi \\to \\Phi$)",
         "labeler": "labeler\n(oracle or VLM)", "launcher": "launcher\n(metrics.csv, budget, stop)"}
HOUSEKEEPING = ("Metrics", "Control", "liveliness token", "RunInfo")


def edges() -> list[tuple[str, str, str]]:
    """(producer, consumer, message) for every data-carrying TOPOLOGY row between two drawn services."""
    out = []
    for link in TOPOLOGY:
        if link.message.startswith(HOUSEKEEPING):
            continue
        for p in link.producers:
            for c in link.consumers:
                p_, c_ = p.rstrip("?"), c.rstrip("?")
                if p_ in PLACE and c_ in PLACE and p_ != c_:
                    # a queryable's data flows from the one who serves it to the one who asks
                    out.append((p_, c_, link.message.split(" → ")[-1] if "→" in link.message else link.message))
    return out


def draw(out: Path) -> list[tuple[str, str, str]]:
    drawn = edges()
    fig, ax = plt.subplots(figsize=(11, 6.2))
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.axis("off")
    for name, (x, y) in PLACE.items():
        ax.add_patch(FancyBboxPatch((x - 0.1, y - 0.065), 0.2, 0.13, boxstyle="round,pad=0.01",
                                    fc="#eef3fb" if name != "labeler" else "#fbf3ea", ec="#345", lw=1.2))
        ax.text(x, y, LABEL[name], ha="center", va="center", fontsize=9)
    seen: dict[tuple[str, str], int] = {}
    for p, c, msg in drawn:
        (x0, y0), (x1, y1) = PLACE[p], PLACE[c]
        # the i-th arrow between two boxes, either way: sides alternate, each pair further out
        pair = tuple(sorted((p, c)))
        i = seen.get(pair, 0)
        seen[pair] = i + 1
        rad = 0.2 * (1 + i // 2) * (1 if i % 2 == 0 else -1) * (1 if (p, c) == pair else -1)
        ax.add_patch(FancyArrowPatch((x0, y0), (x1, y1), connectionstyle=f"arc3,rad={rad}", arrowstyle="-|>",
                                     mutation_scale=12, lw=1.3, color="#1f4e9c", shrinkA=38, shrinkB=38))
        ox, oy = 0.5 * rad * (y1 - y0), 0.5 * rad * (x0 - x1)    # the arc's middle, off the chord's
        ha = "center" if abs(ox) < 0.01 else ("left" if ox > 0 else "right")
        ax.text((x0 + x1) / 2 + ox, (y0 + y1) / 2 + oy, msg, fontsize=7.5, ha=ha, va="center",
                color="#1f4e9c", bbox=dict(fc="white", ec="none", pad=0.5))
    ax.text(0.5, 0.02, "Every service also sends the launcher its Metrics, takes its Control (stop) and holds a "
            "liveliness token; all traffic is Zenoh key expressions (docs/architecture.md).",
            ha="center", fontsize=8, color="#555")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return drawn


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/figures/topology.png"))
    a = ap.parse_args(argv)
    print(f"{len(draw(a.out))} arrows → {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
