"""Pieces of ``bench/gpu.sh`` that are not another bench script.

    python bench/gpu_check.py env                     # what this machine has: torch, CUDA, EGL
    python bench/gpu_check.py render [--seconds 5]    # EGL render fps, Meta-World 300 px, Kitchen 360 px
    python bench/gpu_check.py run-figures RUN_DIR     # a finished run's env steps/s and updates/s

``render`` times ``TaskEnv.render`` alone and ``step + render`` with random actions, at the
paper's image sizes (Meta-World button-press at 300 px, Franka Kitchen microwave at 360 px),
shadows off as the configs have them.  ``run-figures`` reads what the launcher wrote:
``summary.json`` (status, env steps/s over the whole wall time, updates) and ``metrics.csv`` (the
learner's own ``learner/updates_per_s`` and the actors' ``actors/env_steps_per_s`` reports, and
the relabel times ``potential/relabel_s``).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

PAPER_RENDER = (("button-press", 300), ("microwave", 360))  # Meta-World 300 px, Franka Kitchen 360 px


def env_report(_a) -> int:
    import torch

    print(f"python {sys.version.split()[0]}, torch {torch.__version__}, MUJOCO_GL={os.environ.get('MUJOCO_GL')}")
    if torch.cuda.is_available():
        p = torch.cuda.get_device_properties(0)
        print(f"CUDA {torch.version.cuda}, {torch.cuda.device_count()} device(s): {p.name}, "
              f"{p.total_memory / 2**30:.0f} GiB, cuDNN {torch.backends.cudnn.version()}")
    else:
        print("CUDA: not available (torch sees no GPU)")
    print(f"CPU cores: {os.cpu_count()}")
    return 0


def render(a) -> int:
    import numpy as np

    from common.envs import TaskEnv

    for task, px in PAPER_RENDER:
        if task not in a.tasks.split(","):
            continue
        env = TaskEnv(task, image_size=px, seed=0)
        env.reset()
        rng = np.random.default_rng(0)
        env.render()  # the first frame builds the GL context
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < a.seconds:
            env.render()
            n += 1
        fps = n / (time.perf_counter() - t0)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < a.seconds:
            step = env.step(rng.uniform(env.action_low, env.action_high).astype(np.float32))
            n += 1
            if getattr(step, "truncated", False):
                env.reset()
        sps = n / (time.perf_counter() - t0)
        print(f"render {task} {px} px (MUJOCO_GL={os.environ['MUJOCO_GL']}): {fps:8.1f} fps render only, "
              f"{sps:8.1f} steps/s step + render")
    return 0


def run_figures(a) -> int:
    run = Path(a.run_dir)
    summary = json.loads((run / "summary.json").read_text())
    series: dict[tuple[str, str], list[tuple[float, float, float]]] = {}
    with open(run / "metrics.csv", newline="") as f:
        for row in csv.DictReader(f):
            series.setdefault((row["source"], row["metric"]), []).append(
                (float(row["wall_time"]), float(row["env_step"]), float(row["value"])))
    wall = summary["wall_s"]
    print(f"run {summary['run']}: status {summary['status']} ({summary['reason']}), profile {summary['profile']}, "
          f"{summary['env_steps']} env steps in {wall} s")
    print(f"  env steps/s (summary, whole wall time incl. start-up): {summary['env_steps_per_s']}")
    print(f"  updates {summary['updates']:.0f}; updates / wall time: {summary['updates'] / max(wall, 1e-9):.1f}")
    ups = [v for _, _, v in series.get(("learner", "learner/updates_per_s"), []) if v > 0]
    if ups:
        print(f"  learner/updates_per_s while updating (learner's reports): median {statistics.median(ups):.1f}, "
              f"max {max(ups):.1f} ({len(ups)} reports)")
    actors = sorted(src for src, m in series if m == "actors/env_steps_per_s")
    if actors:
        per = [statistics.median(v for _, _, v in series[(src, "actors/env_steps_per_s")]) for src in actors]
        print(f"  actors/env_steps_per_s (median per actor): {', '.join(f'{x:.1f}' for x in per)} "
              f"= {sum(per):.1f} for {len(per)} actors")
    rel = [v for _, _, v in series.get(("learner", "potential/relabel_s"), []) if v > 0]
    n = [v for _, _, v in series.get(("learner", "potential/relabelled"), []) if v > 0]
    if rel:
        print(f"  relabels: {len(rel)}, seconds each {', '.join(f'{x:.2f}' for x in rel)}"
              + (f" (last over {n[-1]:.0f} transitions)" if n else ""))
    if summary["status"] != "ok":
        print(f"  problems: {summary.get('problems')}")
        return 1
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("env").set_defaults(fn=env_report)
    r = sub.add_parser("render")
    r.add_argument("--seconds", type=float, default=5.0)
    r.add_argument("--tasks", default="button-press,microwave")
    r.set_defaults(fn=render)
    f = sub.add_parser("run-figures")
    f.add_argument("run_dir")
    f.set_defaults(fn=run_figures)
    a = ap.parse_args(argv)
    return a.fn(a)


if __name__ == "__main__":
    raise SystemExit(main())
