"""Launcher (`make up`): one run of VLM-PBRS, every service its own process over Zenoh.

Starts the router, the labeler, the potential trainer, the learner, the evaluator and the
actors; records every service's metrics into ``runs/<run>/metrics.csv`` (long format) and a
TensorBoard event file; shows progress; restarts a service that dies; stops everything at the
env-step budget, on Ctrl-C or on SIGTERM, and prints a summary.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common import keys
from common.config import Config, dump_config
from common.messages import Control, Credit, Metrics, RunInfo
from common.runtime import add_config_args, config_from_args, setup_logging, stop_event
from common.transport import Bus, endpoint_free

log = logging.getLogger("up")
_PUT = zenoh.SampleKind.PUT
MAX_RESTARTS = 3


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    restarts: int = 0

    def start(self, env: dict[str, str]) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        out = open(self.log_path, "ab")
        self.proc = subprocess.Popen(self.argv, stdout=out, stderr=subprocess.STDOUT, env=env,
                                     start_new_session=True)
        out.close()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


class Recorder:
    """Every Metrics message → one CSV row per value, and the same scalar in TensorBoard."""

    def __init__(self, run_dir: Path):
        self.path = run_dir / "metrics.csv"
        new = not self.path.exists()
        self._file = open(self.path, "a", newline="")
        self._csv = csv.writer(self._file)
        if new:
            self._csv.writerow(["wall_time", "env_step", "source", "metric", "value"])
        from torch.utils.tensorboard import SummaryWriter

        self._tb = SummaryWriter(str(run_dir / "tensorboard"))
        self.latest: dict[tuple[str, str], float] = {}
        self._lock = threading.Lock()

    def record(self, m: Metrics) -> None:
        with self._lock:
            for name, value in m.values.items():
                self._csv.writerow([f"{m.wall_time:.3f}", m.env_step, m.source, name, repr(float(value))])
                tag = name if not m.source.startswith("actor") else f"{name}/{m.source}"
                self._tb.add_scalar(tag, value, m.env_step, walltime=m.wall_time)
                self.latest[(m.source, name)] = float(value)
            self._file.flush()

    def get(self, metric: str, source: str | None = None, default: float = float("nan")) -> float:
        if source is not None:
            return self.latest.get((source, metric), default)
        values = [v for (s, n), v in self.latest.items() if n == metric]
        return max(values) if values else default

    def total(self, metric: str) -> float:
        return sum(v for (s, n), v in self.latest.items() if n == metric)

    def close(self) -> None:
        self._tb.close()
        self._file.close()


def _children(cfg: Config, cfg_path: Path, run_dir: Path) -> list[Child]:
    base = [sys.executable, "-m"]
    conf = ["--profile", "paper", "--config", str(cfg_path)]
    logs = run_dir / "logs"
    kids = [Child("router", base + ["services.router", *conf], logs / "router.log")]
    if cfg.uses_labels:   # sparse and dense learn no r_ψ: no labeler, no trainer
        if not cfg.labeler.external:   # external: a shared labeler (`make labeler`) already answers
            kids.append(Child("labeler", base + ["services.labeler", *conf], logs / "labeler.log"))
        kids.append(Child("potential_trainer", base + ["services.potential_trainer", *conf],
                          logs / "potential_trainer.log"))
    kids += [Child("learner", base + ["services.learner", *conf], logs / "learner.log"),
            Child("evaluator", base + ["services.evaluator", *conf], logs / "evaluator.log")]
    kids += [Child(f"actor-{i}", base + ["services.actor", *conf, "--index", str(i)], logs / f"actor-{i}.log")
             for i in range(cfg.actors.count)]
    return kids


def _progress(rec: Recorder, env_steps: int, budget: int, t0: float) -> str:
    el = time.monotonic() - t0
    ev_ret, ev_succ = rec.get("eval/return_discounted", "evaluator"), rec.get("eval/success_rate", "evaluator")
    return (f"[{el:6.0f}s] env steps {env_steps:>7}/{budget} ({env_steps / max(el, 1e-9):5.1f}/s, actors "
            f"{rec.total('actors/env_steps_per_s'):5.1f}/s) | updates {rec.get('learner/updates', 'learner', 0):.0f} "
            f"| labels {rec.get('labels/count', 'potential_trainer', 0):.0f} "
            f"| Φ v{rec.get('potential/version', 'learner', 0):.0f} "
            f"| eval return {ev_ret:.3f} success {ev_succ:.2f} "
            f"| rejected {rec.total('messages/rejected'):.0f}")


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m services.up", description=__doc__)
    add_config_args(parser)
    args = parser.parse_args()
    setup_logging("up")
    cfg = config_from_args(args)
    if cfg.run.name == "default":
        cfg.run.name = f"{cfg.env.task}-s{cfg.run.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir = cfg.run_dir()
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg_path = run_dir / "config.yaml"
    dump_config(cfg, cfg_path)
    busy = [e for e in cfg.zenoh.router_listen if not endpoint_free(e)] if cfg.zenoh.start_router else []
    if busy:
        print(f"error: router endpoint {', '.join(busy)} is in use (a run still going? `make down` stops it)",
              file=sys.stderr)
        return 2
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONUNBUFFERED="1")
    stop = stop_event()
    kids = _children(cfg, cfg_path, run_dir)
    (run_dir / "pids").write_text("")
    print(f"run {cfg.run.name}: {cfg.run.method} on {cfg.env.task}, {cfg.actors.count} actors, {cfg.run.steps} env steps, "
          f"{cfg.env.image_size}px, labeler {cfg.labeler.backend} (a={cfg.labeler.accuracy})\n"
          f"  folder {run_dir}   logs {run_dir / 'logs'}   router {', '.join(cfg.zenoh.router_listen)}", flush=True)
    router, kids = kids[0], kids[1:]
    if cfg.zenoh.start_router:
        router.start(env)
        time.sleep(0.5)
        kids.insert(0, router)
    bus = Bus(cfg.zenoh, cfg.run.name, "launcher")
    rec = Recorder(run_dir)
    bus.subscribe(keys.all_metrics(cfg.run.name), Metrics, rec.record)
    progress = {"env_steps": 0}
    bus.subscribe(keys.credit(cfg.run.name), Credit,
                  lambda c: progress.__setitem__("env_steps", max(progress["env_steps"], c.env_steps)))
    info = RunInfo(run=cfg.run.name, config_yaml=cfg_path.read_text())
    bus.serve_latest(keys.run_info(cfg.run.name), lambda: info)
    presence = bus.session.liveliness().declare_subscriber(
        keys.all_alive(cfg.run.name),
        lambda s: log.info("%s %s", str(s.key_expr).split("/alive/", 1)[-1],
                           "joined" if s.kind == _PUT else "left"))
    for k in kids:
        if k is not router:
            k.start(env)
    _write_pids(run_dir, kids)
    t0, t_print, reason = time.monotonic(), 0.0, "budget reached"
    try:
        while progress["env_steps"] < cfg.run.steps:
            if stop.wait(0.5):
                reason = "interrupted"
                break
            for k in kids:
                if not k.alive():
                    code = k.proc.returncode
                    if k.restarts >= MAX_RESTARTS:
                        reason = f"{k.name} died {k.restarts + 1} times (last exit code {code}); see {k.log_path}"
                        raise RuntimeError(reason)
                    k.restarts += 1
                    log.warning("%s exited with code %s; restarting (%d/%d), log %s",
                                k.name, code, k.restarts, MAX_RESTARTS, k.log_path)
                    k.start(env)
                    _write_pids(run_dir, kids)
            now = time.monotonic()
            if now - t_print >= 5.0:
                print(_progress(rec, progress["env_steps"], cfg.run.steps, t0), flush=True)
                t_print = now
    except RuntimeError:
        pass
    finally:
        wall = time.monotonic() - t0
        print(f"stopping ({reason})...", flush=True)
        bus.publish(keys.control(cfg.run.name), Control(command="stop", reason=reason))
        _shutdown([k for k in kids if k is not router], grace_s=20.0)
        time.sleep(1.0)   # last metrics
        summary = _summary(cfg, rec, progress["env_steps"], wall, reason, kids)
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        del presence
        bus.close()
        _shutdown([k for k in kids if k is router], grace_s=5.0)
        rec.close()
        (run_dir / "pids").unlink(missing_ok=True)
        print(_format_summary(summary), flush=True)
    return 0 if reason in ("budget reached", "interrupted") else 1


def _write_pids(run_dir: Path, kids: list[Child]) -> None:
    """`<service> <pid>` per line: for `make down`, and for anyone who wants to kill one service."""
    (run_dir / "pids").write_text("".join(f"{k.name} {k.proc.pid}\n" for k in kids if k.proc))


def _shutdown(kids: list[Child], grace_s: float) -> None:
    deadline = time.monotonic() + grace_s
    for k in kids:
        if k.alive():
            k.proc.send_signal(signal.SIGTERM)
    for k in kids:
        if k.proc is None:
            continue
        try:
            k.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop in %.0fs; killing it", k.name, grace_s)
            k.proc.kill()
            k.proc.wait()


def _summary(cfg: Config, rec: Recorder, env_steps: int, wall: float, reason: str, kids: list[Child]) -> dict:
    return {"run": cfg.run.name, "task": cfg.env.task, "reason": reason, "env_steps": env_steps,
            "wall_s": round(wall, 1), "env_steps_per_s": round(env_steps / max(wall, 1e-9), 2),
            "updates": rec.get("learner/updates", "learner", 0), "labels": rec.get("labels/count", "potential_trainer", 0),
            "potential_version": rec.get("potential/version", "potential_trainer", 0),
            "policy_version": rec.get("learner/policy_version", "learner", 0),
            "eval_return_discounted": rec.get("eval/return_discounted", "evaluator"),
            "eval_success_rate": rec.get("eval/success_rate", "evaluator"),
            "messages_rejected": rec.total("messages/rejected"),
            "restarts": {k.name: k.restarts for k in kids if k.restarts},
            "folder": str(cfg.run_dir())}


def _format_summary(s: dict) -> str:
    lines = ["", f"== run {s['run']} ({s['reason']}) =="]
    lines += [f"  {k:<24} {v}" for k, v in s.items() if k not in ("run", "reason")]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
