"""A contact sheet of a run's labelled pairs: the images, the label, the ground truth, the answer text.

    make show-labels RUN=bp-seed1                  # the latest label round
    make show-labels RUN=bp-seed1 ROUND=3          # round 3 (0 is the first)
    python -m experiments.show_labels runs/bp-seed1 [--round N] [--max 20] [--out sheet.png]

It reads what the potential trainer keeps of every round, 𝓓 on disk (``runs/<run>/preferences/
round-NNNNNN.npz``: both images, the label, the privileged truth of both, the labeler's answer text),
and writes ``runs/<run>/labels-round-N.png``: one row per pair, marked right or wrong against the
oracle's rule (the truth is only shown here, never to a VLM).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from common.labeling.oracle import NO_PREFERENCE, pair_truth
from common.run_dir import RunDir
from experiments.label_study import LABEL_NAMES, draw_pairs

ROOT = Path(__file__).resolve().parent.parent


def rounds(run_dir: Path) -> list[Path]:
    return sorted(RunDir(run_dir).preferences.glob("round-*.npz"))


def same_state_tol(run_dir: Path) -> tuple[float, float]:
    """The run's labeler.same_state (same_state_tol, grip_tol; its config.yaml), so the verdicts here are labels/truth_agreement's."""
    from common.config import load_config

    path = RunDir(run_dir).config
    if not path.exists():
        raise SystemExit(f"error: {run_dir} has no config.yaml: the verdicts need the run's labeler.same_state_tol")
    return load_config("paper", [path]).labeler.same_state


def sheet(run_dir: Path, round_index: int | None = None, max_pairs: int = 20, out: Path | None = None) -> Path:
    files = rounds(run_dir)
    if not files:
        raise SystemExit(f"error: {run_dir} has no label rounds ({run_dir / 'preferences'} is empty or missing): "
                         "only label-using methods (vlm-pbrs, rl-vlm-f) have them, after their first round")
    if round_index is None:
        round_index = len(files) - 1
    if not 0 <= round_index < len(files):
        raise SystemExit(f"error: round {round_index} does not exist; {run_dir} has rounds 0 … {len(files) - 1}")
    with np.load(files[round_index]) as d:
        i0, i1, y = d["images0"], d["images1"], d["labels"]
        t0, t1 = d["truth0"], d["truth1"]
        answers = list(d["answers"]) if "answers" in d and len(d["answers"]) else [""] * len(y)
        parsed = d["parsed"] if "parsed" in d else np.ones(len(y), bool)
        env_step = int(d["env_step"]) if "env_step" in d and int(d["env_step"]) >= 0 else None
    rows, right = [], 0
    n = min(len(y), max_pairs)
    truths = pair_truth(t0[:n], t1[:n], same_state_tol(run_dir))     # None: a VLM run's truth not recorded
    for k in range(n):
        truth = truths[k]
        label = int(y[k])
        mark = ("" if truth is None or not parsed[k] or label == NO_PREFERENCE
                else " ✓" if label == truth else " ✗")
        right += mark == " ✓"
        verdict = (f"label {LABEL_NAMES[label] if parsed[k] else 'none (no label in the answer)'}{mark}"
                   + (f", truth {LABEL_NAMES[truth]}" if truth is not None else ""))
        rows.append((i0[k], i1[k], "image 1", "image 2", verdict, str(answers[k])))
    out = out or run_dir / f"labels-round-{round_index}.png"
    draw_pairs(out, rows)
    at = f" (env step {env_step})" if env_step is not None else ""
    print(f"round {round_index}{at} of {len(files)}: {len(rows)} of {len(y)} pairs, {right} right of those with a "
          f"label and a truth → {out}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.show_labels", description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="a run's folder, or its name under runs/")
    ap.add_argument("--round", type=int, default=None, help="which round (default: the latest)")
    ap.add_argument("--max", type=int, default=20, help="pairs on the sheet at most")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    run_dir = Path(args.run)
    if not run_dir.exists():
        run_dir = ROOT / "runs" / args.run
    if not run_dir.exists():
        print(f"error: no run {args.run!r} (neither a folder nor runs/{args.run})", file=sys.stderr)
        return 2
    sheet(run_dir, args.round, args.max, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
