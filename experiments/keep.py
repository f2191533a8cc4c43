"""Keep an experiment's finished cells in the repository, so that its figures rebuild from a clone.

A long sweep outlives one session only through what is committed, and ``runs/`` is not. This copies,
for every cell of ``runs/<experiment>`` whose run has finished (its ``summary.json`` says ``ok`` or
``failed``; an interrupted cell resumes from its folder instead), the small files the report reads — ``cell.json``, ``summary.json``, ``metrics.csv``, ``config.yaml`` — into
``results/<experiment>/`` with the same layout, and the experiment's ``spec.yaml`` beside them.
Nothing else (no replay, checkpoints, TensorBoard or logs). A cell already kept is copied again only
if its run's summary changed. Then ``python -m experiments.report results/<experiment>`` draws the
figures from the kept cells alone, e.g. on a fresh clone.

    python -m experiments.keep runs/phi-quality            (make keep EXP=phi-quality)
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from common.run_dir import RunDir

_F = RunDir(".")          # the names only
CELL_FILES = tuple(p.name for p in (_F.cell, _F.summary, _F.metrics, _F.config))
FINISHED = ("ok", "failed")
EXPERIMENT_FILES = ("spec.yaml", "experiment.yaml")


def keep(experiment: Path, results: Path) -> list[Path]:
    """Copy every finished cell's small files; the cells copied (relative to the experiment folder)."""
    experiment, out = Path(experiment), Path(results) / Path(experiment).name
    copied = []
    for summary in sorted(experiment.rglob(_F.summary.name)):
        cell = summary.parent
        try:
            finished = json.loads(summary.read_text()).get("status") in FINISHED
        except (OSError, ValueError):
            finished = False
        if not finished or not RunDir(cell).cell.exists():
            continue
        rel = cell.relative_to(experiment)
        dest = out / rel
        if RunDir(dest).summary.exists() and RunDir(dest).summary.read_bytes() == summary.read_bytes():
            continue
        dest.mkdir(parents=True, exist_ok=True)
        for name in CELL_FILES:
            if (cell / name).exists():
                shutil.copy2(cell / name, dest / name)
        # this machine's paths of the run folder, as the repository-relative runs/<experiment>/<cell>
        for name in (_F.config.name, _F.summary.name, _F.cell.name):
            f = dest / name
            if f.exists():
                text = f.read_text().replace(str(cell.resolve()), f"runs/{experiment.name}/{rel}")
                # any other path inside the folder that holds runs/ (the checkout's runs/.credentials, …)
                f.write_text(text.replace(str(experiment.resolve().parent.parent) + "/", ""))
        copied.append(rel)
    for name in EXPERIMENT_FILES:
        if (experiment / name).exists():
            out.mkdir(parents=True, exist_ok=True)
            shutil.copy2(experiment / name, out / name)
    return copied


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.keep", description=__doc__.split("\n\n")[0])
    ap.add_argument("experiment", type=Path, help="runs/<experiment>")
    ap.add_argument("--results", type=Path, default=Path("results"), help="where kept cells go (default: results/)")
    args = ap.parse_args(argv)
    if not args.experiment.is_dir():
        print(f"error: {args.experiment} is not a folder", file=sys.stderr)
        return 2
    copied = keep(args.experiment, args.results)
    where = args.results / args.experiment.name
    print(f"{len(copied)} cell(s) kept in {where}" + "".join(f"\n  {c}" for c in copied))
    return 0


if __name__ == "__main__":
    sys.exit(main())
