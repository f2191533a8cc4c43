"""Every file of one run's folder, ``runs/<RUN>/``, named once: ``RunDir``.

    runs/<RUN>/
      config.yaml      the run's resolved config (every service reads it)      cell.yaml, cell.json: an experiment cell's
      metrics.csv      every metric, long format (step, source, key, value)     summary.json   how the run ended
      pids             the launcher's children while it runs                     logs/<service>.log
      checkpoints/     learner.pt (π, Q, 𝓑's cursor), potential.pt (r_ψ, 𝓓's count), eval-policy-final.pt
      replay/          𝓑 on disk (replay.disk)                                   preferences/   𝓓, one file per label round
      tensorboard/     the launcher's event file; labels/, videos/ (GIFs)        videos/        evaluation videos
      plot.png, plot.csv   make plot RUN=<run>
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class RunDir:
    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    config = property(lambda self: self.root / "config.yaml")
    cell_config = property(lambda self: self.root / "cell.yaml")     # an experiment cell's config, before the launcher
    cell = property(lambda self: self.root / "cell.json")            # what an experiment cell is, and its attempts
    metrics = property(lambda self: self.root / "metrics.csv")
    summary = property(lambda self: self.root / "summary.json")
    pids = property(lambda self: self.root / "pids")
    logs = property(lambda self: self.root / "logs")
    checkpoints = property(lambda self: self.root / "checkpoints")
    learner_checkpoint = property(lambda self: self.checkpoints / "learner.pt")
    # the checkpoint learner.pt replaced: a resume falls back to it when learner.pt is empty or unreadable
    learner_checkpoint_previous = property(lambda self: self.checkpoints / "learner.prev.pt")
    potential_checkpoint = property(lambda self: self.checkpoints / "potential.pt")
    # the policy the evaluation at the budget evaluated (the evaluator writes it, make eval reads it)
    final_policy = property(lambda self: self.checkpoints / "eval-policy-final.pt")
    replay = property(lambda self: self.root / "replay")
    preferences = property(lambda self: self.root / "preferences")
    tensorboard = property(lambda self: self.root / "tensorboard")
    label_rounds = property(lambda self: self.tensorboard / "labels")
    tensorboard_videos = property(lambda self: self.tensorboard / "videos")     # the evaluator's event file
    videos = property(lambda self: self.root / "videos")
    plot_png = property(lambda self: self.root / "plot.png")
    plot_csv = property(lambda self: self.root / "plot.csv")

    def log(self, service: str) -> Path:
        return self.logs / f"{service}.log"

    def run_config(self) -> Path:
        """``config.yaml``, or FileNotFoundError saying the folder is not a run's (the tools that read a run)."""
        if not self.config.exists():
            raise FileNotFoundError(f"{self.root} has no config.yaml: not a run's folder (runs/<RUN>/)")
        return self.config
