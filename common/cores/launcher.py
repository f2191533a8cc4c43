"""What the launcher decides, with no process or transport of its own: the launcher core.

``services/up.py`` (the shell) starts and supervises the run's processes and owns Zenoh; everything it
decides comes from here, so it is tested without starting a service:

  services_of     the services a config starts (the router, labeler and trainer only where needed, N actors)
  preflight       what would make the run fail at once, found before any service starts
  Recorder        every Metrics message → metrics.csv and TensorBoard
  BudgetClock     the run's env steps against its budget, from the learner's Credit alone
  MetricsGate     which Metrics are recorded (a source's own, on its own key, from the incarnation followed)
  check_outcome   what the method implies a run of this length must have produced
  progress_line, format_summary, write_summary, labeler_summary, code_version   what the terminal and
                  summary.json say
"""

from __future__ import annotations

import csv
import importlib.util
import json
import logging
import os
import queue
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import yaml

from common.bus import credentials
from common.config import Config, RunSettings, router_mismatch
from common.data.replay import store_problem
from common.durable import disk_problem, free_bytes, size_text, write_atomic
from common.protocol.messages import Credit, Metrics
from common.protocol.provenance import Pins, metrics_on_its_key
from common.run_dir import RunDir
from common.runtime import FATAL_MARK, drain, endpoint_free

log = logging.getLogger("launcher")

PAPER_STEPS = RunSettings.model_fields["steps"].default    # the paper's budget: 1M env steps


def services_of(cfg: Config) -> list[str]:
    """The services the launcher starts for ``cfg``, in start order (the router first)."""
    names = ["router"]
    if cfg.uses_labels:   # sparse, dense and pbrs-truth learn no r_ψ: no labeler, no trainer
        if not cfg.labeler.external:   # external: a shared labeler (`make labeler`) already answers
            names.append("labeler")
        names.append("potential_trainer")
    names += ["learner", "evaluator"] + [f"actor-{i}" for i in range(cfg.actors.count)]
    return names


class Recorder:
    """Every Metrics message → one CSV row per value, and the same scalar in TensorBoard as the tag
    ``<metric>/<source>`` (one tag per metric and source: several sources report e.g.
    ``messages/rejected`` and ``potential/version``).

    Zenoh's callback only queues the message (``offer``); the launcher's loop writes (``write``),
    so no file I/O runs on Zenoh's thread."""

    def __init__(self, run_dir: Path):
        self.path = RunDir(run_dir).metrics
        new = not self.path.exists() or self.path.stat().st_size == 0     # never rows without the header
        self._file = open(self.path, "a", newline="")
        self._csv = csv.writer(self._file)
        if new:
            self._csv.writerow(["wall_time", "env_step", "source", "metric", "value"])
        from torch.utils.tensorboard import SummaryWriter

        self._tb = SummaryWriter(str(RunDir(run_dir).tensorboard))
        self.latest: dict[tuple[str, str], float] = {}
        self._by_incarnation: dict[tuple[str, str, str], float] = {}   # PER_INCARNATION counters, every process's
        self.steps: dict[tuple[str, str], int] = {}     # (source, metric) -> the highest env step reported
        self._inbox: queue.SimpleQueue[Metrics] = queue.SimpleQueue()   # unbounded: no metric is dropped

    def offer(self, m: Metrics) -> None:
        self._inbox.put(m)

    def write(self) -> int:
        """Write every queued message; how many."""
        n = drain(self._inbox, self._record)
        if n:
            self._file.flush()
        return n

    def _record(self, m: Metrics) -> None:
        for name, value in m.values.items():
            self._csv.writerow([f"{m.wall_time:.3f}", m.env_step, m.source, name, repr(float(value))])
            self._tb.add_scalar(f"{name}/{m.source}", value, m.env_step, walltime=m.wall_time)
            self.latest[(m.source, name)] = float(value)
            if name in PER_INCARNATION:
                self._by_incarnation[(m.source, m.incarnation, name)] = float(value)
            self.steps[(m.source, name)] = max(m.env_step, self.steps.get((m.source, name), m.env_step))

    def get(self, metric: str, source: str | None = None, default: float = float("nan")) -> float:
        if source is not None:
            return self.latest.get((source, metric), default)
        values = [v for (s, n), v in self.latest.items() if n == metric]
        return max(values) if values else default

    def total(self, metric: str) -> float:
        """The metric summed over sources — and, for a PER_INCARNATION counter, over each source's processes
        (a restarted service counts from 0 again: its predecessors' counts stay in the total)."""
        if metric in PER_INCARNATION:
            return sum(v for (_, _, n), v in self._by_incarnation.items() if n == metric)
        return sum(v for (s, n), v in self.latest.items() if n == metric)

    def close(self) -> None:
        self.write()
        self._tb.close()
        self._file.close()


class BudgetClock:
    """The run's env steps, against its budget: from the learner's Credit alone, and only what it could
    have acknowledged (never a single unauthenticated figure: common/protocol/provenance.py).

    A Credit is taken only from the learner incarnation followed (``pins``: the first heard; the next
    once the launcher restarted the learner or its token went away), and only if its ``env_steps`` fit
    in the chunks acknowledged so far: every acknowledged chunk holds ``chunk_steps`` env steps, and
    each stream (and each of the ``streams`` expected but not yet acknowledged: one per environment,
    actors.count × envs_per_actor) may have at most ``max_unacked`` more ingested but not acknowledged.
    A Credit claiming more is ignored and counted.

    A learner that resumes from its checkpoint (restarted by this launcher, or a whole run resumed by a
    new launcher, as an experiment cell is) starts from the env steps it had reached, which streams no
    longer in its acknowledgements delivered: the first Credit of each learner incarnation is its
    starting point (``base``: what it claims beyond the acknowledgements), and from then on it may grow
    only as its acknowledged chunks do."""

    def __init__(self, budget: int, chunk_steps: int, max_unacked: int, streams: int):
        self.budget, self.chunk_steps, self.max_unacked, self.streams = budget, chunk_steps, max_unacked, streams
        self.env_steps = 0
        self.acked: dict[str, int] = {}       # stream -> highest chunk acknowledged, over the learner's Credits
        self.pins = Pins()
        self.ignored = 0
        self.base, self.base_incarnation = 0, None   # env steps the followed learner resumed with, beyond its acks

    def capacity(self, acked: dict[str, int]) -> int:
        """The most env steps a learner can have ingested with these acknowledgements."""
        in_flight = (len(acked) + self.streams) * self.max_unacked
        return (sum(a + 1 for a in acked.values() if a >= 0) + in_flight) * self.chunk_steps

    def offer(self, c: Credit) -> str | None:
        """Take the Credit's env steps (capped at the budget); the reason it is ignored, or None."""
        problem = self.pins.admit("learner", c.incarnation)
        if problem is None:
            acked = dict(self.acked)
            for stream, seq in c.acked.items():
                acked[stream] = max(acked.get(stream, -1), seq)
            if c.incarnation != self.base_incarnation:      # this learner's first Credit: where it resumed
                self.base, self.base_incarnation = max(0, c.env_steps - self.capacity(acked)), c.incarnation
            if c.env_steps > self.base + self.capacity(acked):
                problem = (f"credit of {c.env_steps} env steps: its {len(c.acked)} streams' acknowledged chunks "
                           f"hold at most {self.capacity(acked)}"
                           + (f" beyond the {self.base} it resumed with" if self.base else ""))
        if problem is not None:
            self.ignored += 1
            return problem
        self.acked = acked
        # the budget counts acknowledged transitions only; the learner never counts past it
        self.env_steps = max(self.env_steps, min(c.env_steps, self.budget))
        return None


# Counts that only grow within one process (an incarnation): refused when negative or decreasing. Those in
# PER_INCARNATION start again at 0 in a restarted process, so the run's total sums every incarnation's last.
COUNTERS = frozenset({"messages/rejected", "labels/count", "learner/updates", "eval/count", "learner/duplicate_chunks",
                      "labels/failed_requests", "learner/refused_impostor", "learner/refused_out_of_bounds",
                      "learner/refused_outside_window"})
PER_INCARNATION = frozenset({"messages/rejected"})


class MetricsGate:
    """Which Metrics the launcher records: a source's own, on its own key (``source`` = the key's last
    part), from the one incarnation of it followed — for a source that holds a token in the run (every
    run service: its token comes up before its first metric); others (a labeler, outside the run) are
    checked against the key only. Refused ones are counted, and never reach metrics.csv or the summary."""

    def __init__(self) -> None:
        self.pins = Pins()
        self.with_token: set[str] = set()
        self.refused = 0
        self._lock = threading.Lock()
        self._counted: dict[tuple[str, str, str], float] = {}     # (source, incarnation, counter) -> last value

    def token(self, instance: str, alive: bool) -> None:
        if alive:
            self.with_token.add(instance)
        else:
            self.pins.left(instance)

    def check(self, key: str, m: Metrics) -> str | None:
        problem = metrics_on_its_key(key, m)
        if problem is None and m.source in self.with_token:
            problem = self.pins.admit(m.source, m.incarnation)
        if problem is None:
            problem = self._counters(m)
        if problem is not None:
            self.refused += 1
        return problem

    def _counters(self, m: Metrics) -> str | None:
        """A counter (``COUNTERS``) that is negative or smaller than the same incarnation said before cannot
        be a count: the whole message is refused."""
        with self._lock:
            for name in COUNTERS.intersection(m.values):
                value, key = m.values[name], (m.source, m.incarnation, name)
                if not value >= 0:
                    return f"metrics from {m.source}: counter {name} = {value} is negative"
                if value < self._counted.get(key, 0.0):
                    return (f"metrics from {m.source}: counter {name} went down, {self._counted[key]:.0f} → "
                            f"{value:.0f}, in one incarnation")
            for name in COUNTERS.intersection(m.values):
                self._counted[(m.source, m.incarnation, name)] = m.values[name]
        return None


def credentials_problems(cfg: Config) -> list[str]:
    """With ``zenoh.credentials``: every service this launcher starts logs in, so each login's file must be there
    (an actor: its own id's)."""
    if not cfg.zenoh.credentials:
        return []
    roles = ["launcher"] + [name for name in services_of(cfg) if name != "router"]
    return credentials.missing(cfg.zenoh.credentials, roles, router=cfg.zenoh.start_router,
                               link=cfg.zenoh.start_router and bool(cfg.zenoh.router_connect))


def preflight(cfg: Config) -> list[str]:
    """What would make the run fail at once, found before any service starts."""
    problems = []
    mismatch = router_mismatch(cfg.zenoh)
    if mismatch:
        problems.append(mismatch)
    if cfg.zenoh.start_router:
        for e in [e for e in cfg.zenoh.router_listen if not endpoint_free(e)]:
            holder = _router_holder(Path(cfg.run.runs_dir), e)
            problems.append(f"router endpoint {e} is in use"
                            + (f" by run {holder} (`make down RUN={holder}` stops it)" if holder else
                               " (another run? `make down RUN=<name>` stops one)")
                            + "; or give this run another port: zenoh.router_listen=[tcp/127.0.0.1:<port>]; "
                            "or share a standalone router: `make router` and zenoh.start_router=false")
    problems += credentials_problems(cfg)
    problem = store_problem(cfg)     # the replay's files are sparse: a disk that fills up later is a SIGBUS
    if problem:
        problems.append(problem)
    else:
        problem = writes_problem(cfg)    # and all the run will write beside it
        if problem:
            problems.append(problem)
    if cfg.sac.matmul_precision != "ieee":   # the learner this launcher starts runs here, on cfg's device
        import torch

        from common.algo.sac_nets import check_matmul_precision
        try:
            check_matmul_precision(cfg.sac.matmul_precision, torch.device(cfg.resolved_device()))
        except ValueError as e:
            problems.append(f"sac.matmul_precision: {e}")
    if cfg.uses_labels and not cfg.labeler.external and cfg.labeler.backend == "openai":
        from common.labeling.vlm.openai_backend import probe  # the server is reached before any service starts

        problem = probe(cfg.labeler)
        if problem:
            problems.append(problem)
    if cfg.uses_labels and not cfg.labeler.external and cfg.labeler.backend in ("vllm", "transformers"):
        needs = {"vllm": ["vllm", "PIL"], "transformers": ["transformers", "PIL"]}[cfg.labeler.backend]
        missing = [m for m in needs if importlib.util.find_spec(m) is None]
        if missing:
            problems.append(f"labeler.backend={cfg.labeler.backend} needs {', '.join(missing)}: "
                            f"pip install -e '.[{cfg.labeler.backend}]' (or labeler.backend=openai against a server)")
    return problems


# metrics.csv, TensorBoard's scalars and videos, logs per env step, measured on the cpu profile with room to
# spare: 43–49 bytes (sparse and pbrs-truth, button-press, 100k), 200 (VLM-PBRS, door-open, 30k: the trainer's
# figures too). The label log's pictures of each round's pairs come on top (8.0 MB against the label rounds'
# 23 MB there): counted as large as the rounds themselves.
LOG_BYTES_PER_STEP = 256


def expected_writes(cfg: Config) -> dict[str, int]:
    """About how many bytes the run will still write in its folder, by what: the replay on disk (a new store's
    full size: its files are sparse), the label rounds 𝓓 (two images and their truth a pair, every pair the run
    will ask for, less the rounds already there), the checkpoints (π and Q with their optimisers, r_ψ with its
    own, twice while one is replaced), the label log's pictures of the pairs, and metrics, TensorBoard and logs
    (LOG_BYTES_PER_STEP an env step)."""
    from common.algo.schedule import rounds_in_run
    from common.data.replay import META, store_bytes, store_settings

    st, rd, s, p = store_settings(cfg), cfg.files, cfg.sac, cfg.potential
    out = {}
    if st["folder"] is not None and not (Path(st["folder"]) / META).exists():
        out["replay"] = store_bytes(st["capacity"] + st["slack"], st["obs_dim"], st["act_dim"], st["image_shape"])

    def mlp(d_in: int, d_out: int) -> int:         # common/algo/sac_nets.py mlp: layers × hidden, then out
        return (d_in * s.hidden + s.hidden + (s.layers - 1) * (s.hidden * s.hidden + s.hidden)
                + s.hidden * d_out + d_out)
    obs, act = st["obs_dim"], st["act_dim"]
    actor, twin_q = mlp(obs, 2 * act), 2 * mlp(obs + act, 1)
    checkpoints = 4 * (3 * actor + 4 * twin_q)         # actor and Q with Adam's two moments each, Q's target
    if cfg.uses_labels:
        calls = 2 if cfg.labeler.order == "both" else 1
        rounds = rounds_in_run(cfg.run.steps, s.initial_exploration_steps, p.label_every_steps, p.query_budget,
                               p.queries_per_round)
        pairs = min(rounds * p.queries_per_round, p.query_budget) // calls
        image = 3 * cfg.env.image_size ** 2
        done = sum(f.stat().st_size for f in rd.preferences.glob("round-*.npz")) if rd.preferences.is_dir() else 0
        out["label rounds"] = max(0, pairs * (2 * image + 64) - done)   # + truth, label, answer
        out["label log"] = out["label rounds"]          # PNG grids of the same pairs in TensorBoard: at most this
        checkpoints += 4 * 3 * _parameters(cfg)       # r_ψ and its Adam moments (potential.pt)
    # the old one until the new one is renamed over it; the learner's also keeps the one before (learner.prev.pt)
    out["checkpoints"] = 2 * checkpoints + 4 * (3 * actor + 4 * twin_q)
    out["metrics and logs"] = LOG_BYTES_PER_STEP * cfg.run.steps
    return out


def _parameters(cfg: Config) -> int:
    """r_ψ's parameter count, from one built on the CPU (under a second; torch's meta device, which would
    allocate nothing, takes seconds to load its first time)."""
    from common.cores.learner import preference_model

    return sum(t.numel() for t in preference_model(cfg).parameters())


def writes_problem(cfg: Config) -> str | None:
    """Why the run's folder cannot hold what the run will write (``expected_writes``), or None."""
    writes = expected_writes(cfg)
    free, need = free_bytes(cfg.files.root), sum(writes.values())
    if free is None or need <= free:
        return None
    parts = ", ".join(f"{k} {size_text(v)}" for k, v in writes.items() if v)
    return (f"this run will write about {size_text(need)} in {cfg.files.root} ({parts}) and {size_text(free)} "
            f"are free there: free space, put the run elsewhere (run.runs_dir), or ask for less (run.steps, "
            f"env.image_size, potential.query_budget, sac.replay_capacity)")


def _router_holder(runs_dir: Path, endpoint: str) -> str | None:
    """The run under ``runs_dir`` whose live launcher owns a router on ``endpoint`` (from its config.yaml
    and pids file), or None."""
    for pids in runs_dir.glob("*/pids"):
        try:
            launcher = int(pids.read_text().split()[1])
            os.kill(launcher, 0)
            listen = yaml.safe_load(RunDir(pids.parent).config.read_text())["zenoh"]["router_listen"]
        except (OSError, ValueError, IndexError, KeyError, TypeError, yaml.YAMLError):
            continue
        if endpoint in listen:
            return pids.parent.name
    return None


def check_outcome(cfg: Config, s: dict) -> list[str]:
    """What the method implies a run of this length must have produced; each miss is a failure."""
    problems = []
    steps, initial = s["env_steps"], cfg.sac.initial_exploration_steps
    learning = steps - max(initial, cfg.sac.batch_size)
    if learning * cfg.sac.updates_per_step >= 10 and not s["updates"] > 0:
        problems.append(f"the learner made no gradient update in {steps} env steps")
    if s["updates"] > 0 and not s["policy_version"] >= 1:
        problems.append("the learner published no policy")
    if s.get("labelers_most", 0) > 1:
        problems.append(f"{s['labelers_most']} labelers answered under the name {cfg.labeler.name!r} at once: a second "
                        f"process (another run's labeler, or a forger) may have labelled this run's pairs")
    if cfg.uses_labels and steps >= max(initial, 1) + cfg.potential.label_every_steps:
        if not s["labels"] > 0:
            problems.append(f"{cfg.run.method} got no labels by env step {steps} (first round due at {max(initial, 1)})")
        if not s["potential_version"] >= 1:
            problems.append(f"{cfg.run.method} trained no potential r_ψ (version 0 at env step {steps})")
        elif not s["relabelled_version"] >= 1:
            problems.append("the learner never adopted a potential: its rewards were never shaped")
    if steps >= 2 * cfg.eval.every_steps and not s["evaluations"] > 0:
        problems.append(f"no evaluation in {steps} env steps (every {cfg.eval.every_steps})")
    return problems


def progress_line(rec: Recorder, env_steps: int, budget: int, t0: float, bus, recent_rate: float) -> str:
    """The progress line. ``recent_rate``: env steps per second since the last line (0 while the actors
    wait, e.g. at the label gate), beside the whole run's mean."""
    el = time.monotonic() - t0
    ev_ret, ev_succ = rec.get("eval/return_discounted", "evaluator"), rec.get("eval/success_rate", "evaluator")
    lost = bus.router_lost_since
    router = f" | ROUTER LOST {time.monotonic() - lost:.0f}s, reconnecting" if lost is not None else ""
    failed = rec.get("labels/failed_requests", "potential_trainer", 0)
    most = rec.get("labels/labelers_most", "potential_trainer", 0)
    two = f" | {most:.0f} LABELERS ANSWER UNDER ONE NAME" if most > 1 else ""
    label_errors = f", {failed:.0f} requests failed" if failed > 0 else ""
    return (f"[{el:6.0f}s] env steps {env_steps:>7}/{budget} ({recent_rate:5.1f}/s now, "
            f"{env_steps / max(el, 1e-9):5.1f}/s mean) | updates {rec.get('learner/updates', 'learner', 0):.0f} "
            f"| labels {rec.get('labels/count', 'potential_trainer', 0):.0f}{_agreement(rec)}{label_errors} "
            f"| Φ v{rec.get('potential/version', 'learner', 0):.0f} "
            f"| eval return {ev_ret:.3f} success {ev_succ:.2f} "
            f"| rejected {rec.total('messages/rejected') + bus.rejected:.0f}{router}{two}")


def resume_line(rec: Recorder, checkpoints: Path, disk_replay: bool) -> str | None:
    """What a resumed run starts from, once the resumed learner has reported (None before): its env steps,
    the replay it holds and the potential version it shapes with."""
    steps = rec.get("learner/env_steps", "learner")
    if steps != steps:
        return None
    replay = rec.get("replay/size", "learner", 0)
    where = "on disk, kept" if disk_replay else "in memory: it starts empty"
    older = ("; SAC from the previous checkpoint, learner.pt was unreadable (logs/learner.log says why)"
             if rec.get("learner/resumed_from_previous_checkpoint", "learner", 0) else "")
    return (f"resumed from {steps:.0f} env steps: replay {replay:.0f} transitions ({where}), "
            f"Φ v{rec.get('potential/version', 'learner', 0):.0f} (the learner's checkpoint in {checkpoints}){older}")


def _agreement(rec: Recorder) -> str:
    """The labels' agreement with the truth, as the trainer measured it on the pairs it asked."""
    agree = rec.get("labels/truth_agreement", "potential_trainer")
    return f" ({agree:.0%} agree with the truth)" if agree == agree else ""


def labeler_summary(lab) -> str:
    """The labeler in a few words, as the run banner shows it."""
    if lab.backend != "oracle":
        what = f"{lab.backend} ({lab.model})"
    elif lab.profile != "none":
        what = f"oracle as the simulated VLM of {lab.profile}"
    elif lab.stats is not None:
        what = f"oracle calibrated to {lab.stats}"
    else:
        noise = [f"{k}={getattr(lab, k)}" for k in ("order_bias", "first_image_bias", "no_preference_rate")
                 if getattr(lab, k)]
        what = f"oracle (a={lab.accuracy}{', ' + ', '.join(noise) if noise else ''})"
    return what + (", both orders" if lab.order == "both" else "")


def code_version(root: Path = Path(__file__).resolve().parents[2]) -> str:
    """The git commit of the checkout the code runs from, "-dirty" if it has changes; "unknown" when
    it is not a git checkout or git cannot say (never an error)."""
    def git(*argv: str) -> str:
        return subprocess.run(["git", *argv], cwd=root, capture_output=True, text=True, timeout=10,
                              check=True).stdout.strip()
    try:
        commit = git("rev-parse", "HEAD")
        return commit + ("-dirty" if git("status", "--porcelain") else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def evaluated_at(rec: Recorder, env_step: int) -> bool:
    """Whether the evaluator has reported an evaluation at ``env_step`` (or later)."""
    return rec.steps.get(("evaluator", "eval/return_discounted"), -1) >= env_step


def write_summary(summary: dict, path: Path) -> Path:
    """``summary.json`` written durably where it belongs; if that disk cannot take it (full, read-only),
    in the system's temporary folder instead. Where it went."""
    text = json.dumps(summary, indent=2)
    try:
        write_atomic(path, text)
        return path
    except OSError as e:
        fallback = Path(tempfile.gettempdir()) / f"{summary['run']}-summary.json"
        log.error("%s cannot write %s: %s", FATAL_MARK, path, disk_problem(e, path) or e)
        write_atomic(fallback, text)
        return fallback


def format_summary(s: dict) -> str:
    lines = ["", f"== run {s['run']}: {s['status'].upper()} ({s['reason']}) =="]
    lines += [f"  {k:<24} {v}" for k, v in s.items() if k not in ("run", "reason", "status", "problems")]
    lines += [f"  problem: {p}" for p in s["problems"]]
    return "\n".join(lines)
