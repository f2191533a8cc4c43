"""Which of a run's own labels r_ψ fits: its accuracy on 𝓓, split by what decides each pair.

    python -m experiments.pair_fit runs/<RUN> [--moved 0.01]

Each label round keeps its pairs' truth beside the images (``preferences/round-*.npz``), so every decisive
label (y ∈ {0, 1}) falls in one of three kinds:

- **both moved**: both frames have the object away from where most of 𝓓's frames have it (|obj_to_goal − its
  median over 𝓓's frames| > ``--moved``, in the task's own units: a heuristic, not the env's reset state).
  Only these labels say which of two frames of the object's own phase is further along.
- **one moved**: one frame has it moved and the other not ("moved beats not moved").
- **neither**: the gripper's distance decides (or nothing does and the label is a tie the rule broke).

The "neither" labels are also split into quarters by the gripper's distance gap |Δ grip_to_obj| between the
two frames: the rule decides on a gap of more than ``labeler.same_state_tol`` (1 mm by default), far less
than a pixel of an 84-pixel image, so r_ψ may be unable to see what decided the smallest gaps.

r_ψ is the trainer's last checkpoint (``checkpoints/potential.pt``), scored in eval mode. Accuracy: the share
of a kind's labels where r_ψ(I¹) > r_ψ(I⁰) exactly when y = 1 (as ``potential/train_accuracy``). Low on
"both moved" beside high on "one moved" says r_ψ learned that the object moving is progress, but not the
order within that phase, so Φ there is whatever the rest of its training left (docs/results, 2026-12-21).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from common.config import ConfigError, load_config
from common.durable import UnreadableFile, read_checked
from common.run_dir import RunDir

KINDS = ("both moved", "one moved", "neither")
GAP_BINS = 4              # quarters of the "neither" labels by |Δ grip_to_obj|


def pair_kinds(truth0: np.ndarray, truth1: np.ndarray, moved: float) -> dict[str, np.ndarray]:
    """Masks over the pairs (truth rows: obj_to_goal, grip_to_obj) of the three kinds (module docstring)."""
    rest = np.median(np.concatenate([truth0[:, 0], truth1[:, 0]]))
    m0, m1 = np.abs(truth0[:, 0] - rest) > moved, np.abs(truth1[:, 0] - rest) > moved
    return {"both moved": m0 & m1, "one moved": m0 ^ m1, "neither": ~m0 & ~m1}


def by_gap(gap: np.ndarray, right: np.ndarray, mask: np.ndarray, bins: int = GAP_BINS) -> list[dict]:
    """``right``'s mean over ``mask``'s pairs in ``bins`` quantile bins of ``gap`` (each: from, to, labels,
    accuracy); ties at an edge fall in the lower bin."""
    g, r = gap[mask], right[mask]
    if not len(g):
        return []
    edges = np.quantile(g, np.linspace(0, 1, bins + 1))
    which = np.clip(np.searchsorted(edges[1:-1], g, side="left"), 0, bins - 1)
    return [{"from": float(edges[b]), "to": float(edges[b + 1]), "labels": int((which == b).sum()),
             "accuracy": float(r[which == b].mean()) if (which == b).any() else None} for b in range(bins)]


def read_rounds(run: Path) -> dict[str, np.ndarray]:
    """Every label round of the run, concatenated: images0, images1, labels, truth0, truth1."""
    files = sorted(RunDir(run).preferences.glob("round-*.npz"))
    if not files:
        raise FileNotFoundError(f"{RunDir(run).preferences}: no label rounds (a method without labels, or a run "
                                f"stopped before its first round)")

    def read(path: Path) -> dict[str, np.ndarray]:
        with np.load(path) as d:
            return {k: d[k] for k in ("images0", "images1", "labels", "truth0", "truth1")}

    rounds = [read_checked(f, read, "the label round") for f in files]
    return {k: np.concatenate([r[k] for r in rounds]) for k in rounds[0]}


def pair_fit(run: Path, moved: float = 0.01) -> dict:
    """The counts and r_ψ's accuracy per kind of pair, for the run's last r_ψ."""
    import torch

    from common.algo.phi_quality import preference_scores
    from common.cores.learner import preference_model

    cfg = load_config("paper", [RunDir(run).run_config()])
    ckpt = RunDir(run).potential_checkpoint           # the folder given, wherever the run was made
    if not ckpt.exists():
        raise FileNotFoundError(f"{ckpt}: no r_ψ checkpoint (a method without labels, or no round finished)")
    state = read_checked(ckpt, lambda p: torch.load(p, map_location="cpu", weights_only=False), "r_ψ's checkpoint")
    model = preference_model(cfg)
    model.load_state_dict(state["model"])
    d = read_rounds(run)
    s0, s1 = preference_scores(model, d["images0"]), preference_scores(model, d["images1"])
    decisive = d["labels"] >= 0
    right = (s1 > s0).astype(np.int8) == d["labels"]
    out = {"run": str(run), "version": int(state["version"]), "labels": int(decisive.sum()), "moved": moved,
           "kinds": {}}
    for kind, mask in pair_kinds(d["truth0"], d["truth1"], moved).items():
        m = mask & decisive
        out["kinds"][kind] = {"labels": int(m.sum()), "share": float(m.sum() / max(1, decisive.sum())),
                              "accuracy": float(right[m].mean()) if m.any() else None}
        if kind == "neither":
            gap = np.abs(d["truth0"][:, 1] - d["truth1"][:, 1])
            out["neither_by_grip_gap"] = by_gap(gap, right, m)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.pair_fit", description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="the run's folder, runs/<RUN>")
    ap.add_argument("--moved", type=float, default=0.01,
                    help="how far obj_to_goal must be from its median for a frame to count as moved (task units)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    a = ap.parse_args(argv)
    try:
        out = pair_fit(a.run, a.moved)
    except (ConfigError, FileNotFoundError, UnreadableFile) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"{out['run']}: r_ψ v{out['version']} on its {out['labels']} decisive labels")
    for kind in KINDS:
        k = out["kinds"][kind]
        acc = "–" if k["accuracy"] is None else f"{k['accuracy']:.2f}"
        print(f"  {kind:<11} {k['labels']:5d} labels ({k['share']:6.1%})  accuracy {acc}")
    if out.get("neither_by_grip_gap"):
        print("  neither, by the gripper's distance gap |Δ grip_to_obj|:")
        for b in out["neither_by_grip_gap"]:
            acc = "–" if b["accuracy"] is None else f"{b['accuracy']:.2f}"
            print(f"    {b['from']:.3f}–{b['to']:.3f}  {b['labels']:5d} labels  accuracy {acc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
