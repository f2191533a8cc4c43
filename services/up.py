"""Launcher (`make up`): one run of VLM-PBRS, every service its own process over Zenoh.

Checks the config and what it needs before anything starts; starts the router, the labeler, the
potential trainer, the learner, the evaluator and the actors; records every service's metrics
into ``runs/<run>/metrics.csv`` (long format) and a TensorBoard event file; shows progress;
restarts a service that crashed (not one whose config cannot work); stops everything at the
env-step budget, on Ctrl-C or SIGTERM, or when a part failed for good — and then checks what
the method implies before it calls the run ``ok`` in ``summary.json``.

Exit code: 0 ok, 1 failed, 2 config error (nothing started), 130 interrupted.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import yaml

from common.bus import credentials
from common.bus.transport import Bus
from common.config import Config, config_sources, dump_config, profile_reason, resolve_profile
from common.cores.launcher import (
    PAPER_STEPS,
    BudgetClock,
    MetricsGate,
    Recorder,
    check_outcome,
    code_version,
    credentials_problems,
    evaluated_at,
    expected_writes,
    format_summary,
    labeler_summary,
    preflight,
    progress_line,
    resume_line,
    services_of,
    write_summary,
)
from common.data.replay import remove_store, store_settings
from common.durable import disk_problem, free_bytes, read_only, size_text
from common.protocol import keys
from common.protocol.messages import Control, Credit, MessageRejected, Metrics, RunInfo
from common.run_dir import RunDir
from common.runtime import (
    EXIT_CONFIG,
    EXIT_CRASH,
    EXIT_DISK,
    EXIT_INTERRUPTED,
    EXIT_NAMES,
    EXIT_OK,
    EXIT_ROUTER_LOST,
    EXIT_SILENT,
    FATAL_MARK,
    Every,
    ServiceFailure,
    add_config_args,
    config_from_args,
    endpoint_free,
    exit_code_for,
    hard_exit,
    quiet_when_gone,
    setup_logging,
    stop_event,
)

log = logging.getLogger("up")
MAX_RESTARTS = 3          # crashes of one service before the run fails
MAX_CLEAN_EXITS = 10      # exits with code 0 that nobody asked for (restarted, not counted as crashes)
LOW_DISK_BYTES = 64 * 2**20   # a SIGBUS with less than this free where the run writes: a full disk
SERVICE_GRACE_S = 20.0    # how long the services have to stop after the stop message before they are killed
LOG_TAIL = 15             # lines of a failed service's log printed with the failure


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    restarts: int = 0         # crashes restarted
    clean_exits: int = 0      # exits with code 0 while the run went on
    killed: bool = False      # did not stop when asked and was killed

    def start(self, env: dict[str, str]) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        out = open(self.log_path, "ab")
        self.proc = subprocess.Popen(self.argv, stdout=out, stderr=subprocess.STDOUT, env=env,
                                     start_new_session=True)
        out.close()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def failure_line(self, none_written: str = "") -> str:
        """The service's own account of why it ended (its FATAL line), else ``none_written`` followed by its
        last log line."""
        lines = self.tail(400)
        fatal = [ln for ln in lines if f" {FATAL_MARK} " in ln]
        if fatal:
            return fatal[-1].split(f" {FATAL_MARK} ", 1)[1].strip()
        last = lines[-1].strip() if lines else "(empty log)"
        return f"{none_written}its last log line: {last}" if none_written else last

    def tail(self, n: int = LOG_TAIL) -> list[str]:
        try:
            return self.log_path.read_text(errors="replace").splitlines()[-n:]
        except OSError:
            return []


def _children(cfg: Config, cfg_path: Path, run_dir: Path, profile: str) -> list[Child]:
    """A process per service of ``services_of(cfg)``, each reading the run's whole config from ``cfg_path``
    (which sets every field; ``--profile`` names the run's profile, as ``ps`` shows it)."""
    base = [sys.executable, "-m"]
    conf = ["--profile", profile, "--config", str(cfg_path)]
    files = RunDir(run_dir)
    kids = []
    for name in services_of(cfg):
        service, _, index = name.partition("-")
        extra = ["--owner", cfg.run.name] if name == "router" else ["--index", index] if index else []
        kids.append(Child(name, base + [f"services.{service}", *conf, *extra], files.log(name)))
    return kids


@dataclass(frozen=True)
class Outcome:
    """Why the run stopped: ``ok`` (the budget was reached), ``interrupted`` or ``failed`` (a part
    failed for good: ``child``, if it was one service; ``disk``: because a disk was full or read-only)."""
    status: str
    reason: str
    child: Child | None = None
    disk: bool = False


def _supervise(kid: Child, env: dict[str, str], own_router: bool) -> Outcome | None:
    """Deal with a child that exited: restart it (None), or the run's failure if it cannot be."""
    code = kid.proc.returncode
    what = EXIT_NAMES.get(code, f"exit code {code}")
    if code == EXIT_OK:      # it stopped though nobody asked (a stray stop message?): restart, not a crash
        kid.clean_exits += 1
        if kid.clean_exits > MAX_CLEAN_EXITS:
            return Outcome("failed", f"{kid.name} exited {kid.clean_exits} times without being asked to", kid)
        log.warning("%s exited with code 0 while the run goes on; restarting", kid.name)
    elif code == EXIT_CONFIG:
        return Outcome("failed", f"{kid.name} cannot run with this config or install: {kid.failure_line()}", kid)
    elif code == EXIT_SILENT:
        return Outcome("failed", f"{kid.name} stopped, a restart cannot help: {kid.failure_line()}", kid)
    elif code == EXIT_ROUTER_LOST and not own_router:
        return Outcome("failed", f"router lost: {kid.name}: {kid.failure_line()}", kid)
    elif kid.restarts >= MAX_RESTARTS:
        return Outcome("failed", f"{kid.name} failed {kid.restarts + 1} times ({what}), last: {kid.failure_line()}",
                       kid)
    else:
        kid.restarts += 1
        log.warning("%s ended (%s: %s); restarting (%d/%d), log %s", kid.name, what, kid.failure_line(),
                    kid.restarts, MAX_RESTARTS, kid.log_path)
    kid.start(env)
    return None


def _dependent_router_warning(bus: Bus, run: str) -> str | None:
    """A warning if the router this run connects to belongs to another run (it ends with that run)."""
    owners = {key.split("/")[2] for key in bus.present(keys.all_routers())}
    others = sorted(o for o in owners if o not in ("standalone", run))
    if not others:
        return None
    return (f"this run uses the router of run {', '.join(others)}: when that run ends, this run loses its router "
            f"and fails. For routers shared by several runs, start a standalone one: `make router`.")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.up", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(parser)
    parser.add_argument("--dry-run", "--print-config", dest="dry_run", action="store_true",
                        help="print the resolved config and the services that would start, then exit")
    args = parser.parse_args(argv)
    setup_logging("up")
    cfg = config_from_args(args)            # an invalid config exits 2 here, before anything starts
    problem = _check_user_env(cfg) or _measure_truth_scale(cfg)   # a user's env: built and its hooks called once
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return EXIT_CONFIG
    if cfg.run.name == "default":
        cfg.run.name = f"{cfg.env.task}-s{cfg.run.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir = cfg.run_dir()
    print(("# " if args.dry_run else "") + profile_reason(args.profile), flush=True)
    for w in cfg.warnings():
        print(f"warning: {w}", file=sys.stderr)
    if args.dry_run:
        print(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False), end="")
        print("# beyond the paper's values (common/config.py's defaults), and where each came from:")
        for key, value, where in config_sources(cfg, args.profile, args.config, args.overrides):
            print(f"#   {key} = {json.dumps(value, default=str)}   ← {where}")
        kids = _children(cfg, RunDir(run_dir).config, run_dir, resolve_profile(args.profile))
        if not cfg.zenoh.start_router:
            kids = kids[1:]
        print("# services that would start:")
        for k in kids:
            print(f"#   {k.name:<18} {' '.join(k.argv[1:])}")
        problems = preflight(cfg)
        for p in problems:
            print(f"error: {p}", file=sys.stderr)
        return EXIT_CONFIG if problems else EXIT_OK
    problems = preflight(cfg)       # before the checkout's credentials are made: a refused run leaves nothing
    if not problems:
        warning = default_credentials(cfg)
        if warning:
            print(f"warning: {warning}", file=sys.stderr)
        problems = credentials_problems(cfg)
    if problems:
        for p in problems:
            print(f"error: {p}", file=sys.stderr)
        return EXIT_CONFIG
    return Launcher(cfg, run_dir, resolve_profile(args.profile)).run()


def default_credentials(cfg: Config) -> str | None:
    """Secure by default: a run that names no ``zenoh.credentials`` logs in with the checkout's own,
    ``<run.runs_dir>/.credentials`` (common/bus/credentials.py checkout_login: made once, mode 0700/0600,
    reused by later runs, ``make labeler`` and ``make router``; an actor-<i>.json is what an actor on another
    machine needs), written into ``cfg`` and so into the run's config.yaml. A run on a router it did not
    start, or whose router links to a shared labeler's (``zenoh.router_connect``), uses that folder when it
    exists. The warning when the run stays open: ``zenoh.auth=none``, peers, or no folder to use."""
    z = cfg.zenoh
    if z.credentials:
        return None
    if z.auth == "none":
        return ("zenoh.auth=none: this run's router admits any process that reaches it (every user of this "
                "machine, on loopback); leave zenoh.auth at its default for per-role credentials")
    own = z.start_router and not z.router_connect
    line = credentials.default_login(z, cfg.run.runs_dir, starts_router=own)
    if line.startswith("not authenticated"):
        why = (f"zenoh.mode={z.mode}" if z.mode != "client" else "it uses a router it did not start"
               if not z.start_router else "its router links to another")
        return f"this run is {line.replace('not authenticated: ', f'not authenticated ({why}): ', 1)}"
    if line:
        print(line, flush=True)
    return None


def _check_user_env(cfg: Config) -> str | None:
    """A user's own env (env.task=user; common/envs/user.py) before any service starts: built once, reset,
    stepped through its success and truth hooks, rendered; its observation and action sizes written
    into ``cfg`` (so into the run's config.yaml, which the learner reads them from). The problem, naming
    the env or the hook, or None (also for every other task: nothing to check)."""
    from common.envs.catalog import check_user_task

    try:
        line = check_user_task(cfg)
    except Exception as e:  # noqa: BLE001 — the user's code: any error stops the run before it starts
        return str(e) if type(e).__name__ == "UserEnvError" else f"env.task={cfg.env.task}: {type(e).__name__}: {e}"
    if line:
        print(line, flush=True)
    return None


def _measure_truth_scale(cfg: Config) -> str | None:
    """``pbrs-truth``: the truth potential's distances (``potential.truth_scale``), measured once here (5 seeded
    resets, no rendering) and written into ``cfg``, so into the run's config.yaml, which its learner reads.
    (A labelled method's trainer measures them itself, for its comparison of r_ψ with that potential.)
    Nothing to do for other runs or when given; the problem (an env that cannot be built), or None."""
    p = cfg.potential
    if p.truth_scale or cfg.method.potential_scale != "truth":
        return None
    from common.envs import measure_truth_scale

    try:
        p.truth_scale = measure_truth_scale(cfg.task_spec(), cfg.run.seed)
    except Exception as e:  # noqa: BLE001 — a user's env may raise anything; the run must not start
        return f"env.task={cfg.env.task}: measuring the truth potential's scale: {type(e).__name__}: {e}"
    print(f"truth potential: Φ = {p.lam}·p(s), progress 0 at obj_to_goal {p.truth_scale[0]:.3g}, "
          f"grip_to_obj {p.truth_scale[1]:.3g} (mean distances at 5 seeded resets)", flush=True)
    return None


class Launcher:
    def __init__(self, cfg: Config, run_dir: Path, profile: str = "paper"):
        self.cfg, self.run_dir, self.profile = cfg, run_dir, profile
        run_dir.mkdir(parents=True, exist_ok=True)
        self.cfg_path = RunDir(run_dir).config
        dump_config(cfg, self.cfg_path)
        self.env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONUNBUFFERED="1")
        self.kids = _children(cfg, self.cfg_path, run_dir, profile)
        self.router: Child | None = self.kids[0] if cfg.zenoh.start_router else None
        self.kids = self.kids if cfg.zenoh.start_router else self.kids[1:]
        self.budget = BudgetClock(cfg.run.steps, cfg.actors.chunk_steps, cfg.actors.max_unacked_chunks,
                                  cfg.actors.envs)      # a stream per environment: count × envs_per_actor
        self.gate = MetricsGate()
        self.code_version = code_version()        # at the start: what the services run

    @property
    def env_steps(self) -> int:
        return self.budget.env_steps

    def run(self) -> int:
        cfg, run_dir = self.cfg, self.run_dir
        self.hurry = threading.Event()        # a second stop signal: no more grace for the services
        stop = stop_event(on_repeat=self._hurry)
        self._write_pids()
        envs = f" × {cfg.actors.envs_per_actor} envs" if cfg.actors.envs_per_actor > 1 else ""
        print(f"run {cfg.run.name}: {cfg.run.method} on {cfg.env.task}, {cfg.actors.count} actors{envs}, {cfg.run.steps} env "
              f"steps, {cfg.env.image_size}px, "
              + (f"labeler {labeler_summary(cfg.labeler)}" if cfg.uses_labels else "no labeler") + "\n"
              f"  folder {run_dir} (about {size_text(sum(expected_writes(cfg).values()))} to write, "
              f"{size_text(free_bytes(run_dir) or 0)} free)   logs {run_dir / 'logs'}   "
              f"router {', '.join(cfg.zenoh.router_listen)}"
              + (f"   credentials {cfg.zenoh.credentials}"
                 f"{' + access control' if cfg.zenoh.access_control else ''}" if cfg.zenoh.credentials else ""),
              flush=True)
        if self.router is not None:
            self.router.start(self.env)
            deadline = time.monotonic() + cfg.zenoh.router_timeout_s
            while self.router.alive() and endpoint_free(cfg.zenoh.router_listen[0]) and time.monotonic() < deadline:
                time.sleep(0.1)                 # until it listens — or ends, saying why
            if not self.router.alive():
                code = self.router.proc.returncode
                print(f"error: the run's Zenoh router exited (code {code}) before it listened: "
                      f"{self.router.failure_line()} (log {self.router.log_path})", file=sys.stderr, flush=True)
                return EXIT_CONFIG if code == EXIT_CONFIG else EXIT_CRASH
        try:
            bus = Bus(cfg.zenoh, cfg.run.name, "launcher")
        except ServiceFailure as e:           # no router to be found: say so, leave nothing running
            print(f"error: {e}", file=sys.stderr, flush=True)
            if self.router is not None:
                _shutdown([self.router], grace_s=5.0)
            return EXIT_ROUTER_LOST
        rec = Recorder(run_dir)
        bus.subscribe(keys.all_metrics(cfg.run.name), Metrics, rec.offer, check=self.gate.check)
        bus.subscribe(keys.credit(cfg.run.name), Credit, self._on_credit)
        info = RunInfo(run=cfg.run.name, config_yaml=self.cfg_path.read_text())
        bus.serve_latest(keys.run_info(cfg.run.name), lambda: info)
        bus.watch_presence(keys.all_alive(cfg.run.name), self._on_presence)
        if self.router is None:
            warning = _dependent_router_warning(bus, cfg.run.name)
            if warning:
                print(f"warning: {warning}", file=sys.stderr, flush=True)
        for k in self.kids:
            if k is not self.router:
                k.start(self.env)
        self._write_pids()
        t0 = time.monotonic()
        try:
            outcome = self._watch(stop, bus, rec, t0)
        except Exception as e:  # noqa: BLE001 — a full disk, or a bug here: the run still stops and says so
            problem = disk_problem(e, rec.path)
            if problem is None:
                log.error("the launcher failed:\n%s", "".join(traceback.format_exception(e)).rstrip())
            outcome = Outcome("failed", f"launcher: {problem}" if problem
                              else f"the launcher failed: {type(e).__name__}: {e}", disk=problem is not None)
        return self._finish(outcome, bus, rec, t0)

    def _hurry(self, signum: int) -> None:
        """A second SIGTERM or SIGINT: the services get no more grace (they are killed at once)."""
        print(f"second {signal.Signals(signum).name}: killing the services now", file=sys.stderr, flush=True)
        self.hurry.set()

    def _finish(self, outcome: Outcome, bus: Bus, rec: Recorder, t0: float) -> int:
        """Stop everything and write the summary, whatever fails on the way (a full disk, a lost router):
        each step is tried on its own, and what failed becomes one of the summary's problems."""
        cfg, run_dir = self.cfg, self.run_dir
        wall = time.monotonic() - t0
        reason = outcome.reason
        print(f"stopping ({reason})...", flush=True)
        problems: list[str] = []

        disk = outcome.disk

        def attempt(what: str, fn: Callable[[], object], where: Path | None = None) -> object:
            nonlocal disk
            try:
                return fn()
            except Exception as e:  # noqa: BLE001 — the next step must run all the same
                problem = disk_problem(e, where)
                disk = disk or problem is not None
                log.error("%s %s failed: %s", FATAL_MARK, what, problem or f"{type(e).__name__}: {e}")
                problems.append(f"launcher: {what}: {problem or f'{type(e).__name__}: {e}'}")
                return None

        attempt("the stop message", lambda: bus.publish(keys.control(cfg.run.name), Control(
            command="stop", reason=reason, incarnation=bus.incarnation)))
        services = [k for k in self.kids if k is not self.router]
        _shutdown(services, grace_s=SERVICE_GRACE_S, hurry=self.hurry)
        if not self.hurry.is_set():
            time.sleep(1.0)   # last metrics
        attempt("writing metrics", rec.write, rec.path)
        summary = self._summary(rec, bus, wall, outcome.status, reason)
        attempt("closing the bus", bus.close)
        if self.router is not None:
            _shutdown([self.router], grace_s=5.0, hurry=self.hurry)
        attempt("closing metrics.csv and TensorBoard", rec.close, rec.path)
        attempt("removing the pids file", lambda: RunDir(run_dir).pids.unlink(missing_ok=True), RunDir(run_dir).pids)
        if summary["status"] == "failed" and outcome.child is not None:
            print(f"\n--- last lines of {outcome.child.log_path}:\n" + "\n".join(outcome.child.tail()), flush=True)
        summary["replay"] = attempt("finishing the replay", lambda: self._finish_replay(summary["status"]))
        if problems:
            summary["problems"] += problems
            if summary["status"] == "ok":
                summary["status"], summary["reason"] = "failed", "; ".join(problems)
        path = write_summary(summary, RunDir(run_dir).summary)
        print(format_summary(summary), flush=True)
        if summary["status"] == "ok" and cfg.run.steps < PAPER_STEPS:
            print(f"  note: {cfg.run.steps} env steps is a demonstration budget; the paper trains {PAPER_STEPS:,} "
                  f"(profile paper), and little or no success is expected this short", flush=True)
        if path != RunDir(run_dir).summary:
            print(f"summary.json could not be written in {run_dir}: written to {path}", file=sys.stderr, flush=True)
        if summary["status"] == "failed" and disk:
            return EXIT_DISK
        return {"ok": EXIT_OK, "interrupted": EXIT_INTERRUPTED}.get(summary["status"], EXIT_CRASH)

    def _finish_replay(self, status: str) -> str:
        """What became of the learner's replay: a run that ended ok deletes a disk-backed one
        (``sac.keep_replay`` keeps it); any other end keeps it for the run's resumption."""
        folder = store_settings(self.cfg)["folder"]
        if folder is None:
            return "in memory"
        if status != "ok" or self.cfg.sac.keep_replay:
            return f"kept in {folder}" + (" (sac.keep_replay)" if status == "ok" else "")
        freed = remove_store(folder)
        if freed is None:
            return f"kept in {folder} (it holds files a replay does not write, or none)"
        return f"deleted, {freed / 2**30:.2f} GiB freed (sac.keep_replay=true keeps it)"

    def _watch(self, stop: threading.Event, bus: Bus, rec: Recorder, t0: float) -> Outcome:
        """Supervise the services, record metrics and show progress until the run is over: at the
        budget, and then the evaluation at the budget (waited for up to ``eval.final_wait_s``)."""
        cfg = self.cfg
        progress = Every(cfg.run.report_every_s)
        progress.now()
        shown_lost, reached = None, None
        shown = (time.monotonic(), self.env_steps)     # the last progress line's time and env steps
        resuming = RunDir(self.run_dir).learner_checkpoint.exists()   # said once the learner reports
        while True:
            if self.env_steps >= cfg.run.steps:
                reached = time.monotonic() if reached is None else reached
                if evaluated_at(rec, cfg.run.steps):
                    return Outcome("ok", "budget reached")
                if time.monotonic() - reached >= cfg.eval.final_wait_s:
                    log.warning("no evaluation at the budget (%d env steps) within eval.final_wait_s=%.0fs; "
                                "stopping without it", cfg.run.steps, cfg.eval.final_wait_s)
                    return Outcome("ok", "budget reached")
            if stop.wait(0.5):
                return Outcome("interrupted", "interrupted")
            if bus.failure is not None:
                return Outcome("failed", f"launcher: {bus.failure}")
            for k in self.kids:
                if not k.alive():
                    outcome = self._disk_outcome(k) or _supervise(k, self.env, own_router=self.router is not None)
                    if outcome is not None:
                        return outcome
                    self.restarted(k)
                    self._write_pids()
            rec.write()
            said = resume_line(rec, RunDir(self.run_dir).checkpoints, cfg.sac.replay_storage == "disk") if resuming else None
            if said:                                   # the resumed learner's first report
                resuming = False
                print(said, flush=True)
            lost = bus.router_lost_since
            if progress.due() or (lost is not None and lost != shown_lost):     # a lost router is shown at once
                shown_lost = lost
                now, steps = time.monotonic(), self.env_steps
                rate = (steps - shown[1]) / max(now - shown[0], 1e-9)
                shown = (now, steps)
                print(progress_line(rec, steps, cfg.run.steps, t0, bus, rate)
                      + (" | waiting for the final evaluation" if reached is not None else ""), flush=True)

    def _disk_outcome(self, kid: Child) -> Outcome | None:
        """A service that ended on a full or read-only disk fails the run at once (a restart would meet
        the same disk): its own FATAL line, or — a SIGBUS, the memory-mapped replay's way of meeting a
        full disk — the free space where the run writes."""
        code = kid.proc.returncode
        if code == EXIT_DISK:      # its log may be on the full disk too: what the disk is now is said here
            free = free_bytes(self.run_dir)
            where = (f" ({self.run_dir} is on a filesystem now read-only)" if read_only(self.run_dir) else
                     f" ({free / 2**20:.1f} MiB free in {self.run_dir})" if free is not None else "")
            return Outcome("failed", f"{kid.name} stopped on a full or read-only disk{where}"
                           + f": {kid.failure_line(none_written='its log is on that disk, so its own account of the error could not be written; ')}",
                           kid, disk=True)
        if code == -signal.SIGBUS:
            folder = store_settings(self.cfg)["folder"] or self.run_dir
            free = free_bytes(folder)
            if free is not None and free < LOW_DISK_BYTES:
                return Outcome("failed", f"{kid.name} died of SIGBUS (its memory-mapped replay in {folder}): "
                               f"disk full ({free / 2**20:.1f} MiB free there)", kid, disk=True)
        return None

    def _on_credit(self, c: Credit) -> None:
        problem = self.budget.offer(c)
        if problem is not None:
            raise MessageRejected(problem)        # counted in the launcher's rejections

    def _on_presence(self, key: str, alive: bool) -> None:
        """``pbrs/<run>/alive/<service>/<instance>`` came or went: logged; a process gone frees its name."""
        service, _, instance = key.split("/alive/", 1)[-1].partition("/")
        log.info("%s/%s %s", service, instance, "joined" if alive else "left")
        self.gate.token(instance, alive)
        if service == "learner" and not alive:
            self.budget.pins.left("learner")

    def restarted(self, kid: Child) -> None:
        """The launcher restarted ``kid``: its successor is a new incarnation under the same name."""
        self.gate.pins.left(kid.name)
        if kid.name == "learner":
            self.budget.pins.left("learner")

    def _write_pids(self) -> None:
        """`<service> <pid>` per line (the launcher first): for `make down`, and for anyone who
        wants to stop one service by hand."""
        lines = [f"launcher {os.getpid()}\n"] + [f"{k.name} {k.proc.pid}\n" for k in self.kids if k.proc]
        RunDir(self.run_dir).pids.write_text("".join(lines))

    def _summary(self, rec: Recorder, bus: Bus, wall: float, status: str, reason: str) -> dict:
        cfg, env_steps = self.cfg, self.env_steps
        s = {"run": cfg.run.name, "task": cfg.env.task, "method": cfg.run.method, "seed": cfg.run.seed,
             "profile": self.profile, "config_hash": hashlib.sha256(self.cfg_path.read_bytes()).hexdigest()[:16],
             "code_version": self.code_version, "status": status, "reason": reason,
             "env_steps": env_steps, "budget": cfg.run.steps,
             "wall_s": round(wall, 1), "env_steps_per_s": round(env_steps / max(wall, 1e-9), 2),
             "updates": rec.get("learner/updates", "learner", 0), "labels": rec.get("labels/count", "potential_trainer", 0),
             "potential_version": rec.get("potential/version", "potential_trainer", 0),
             "relabelled_version": rec.get("potential/version", "learner", 0),
             "policy_version": rec.get("learner/policy_version", "learner", 0),
             "evaluations": int(rec.get("eval/count", "evaluator", 0)),
             "evaluated_at_budget": evaluated_at(rec, cfg.run.steps),
             "eval_return_discounted": rec.get("eval/return_discounted", "evaluator"),
             "eval_success_rate": rec.get("eval/success_rate", "evaluator"),
             "messages_rejected": rec.total("messages/rejected") + bus.rejected,
             "refused_credits": self.budget.ignored, "refused_metrics": self.gate.refused,
             # computed by the trainer from the truth of the pairs it asked, not the labeler's own figure
             "labels_truth_agreement": rec.get("labels/truth_agreement", "potential_trainer"),
             "labelers_most": int(rec.get("labels/labelers_most", "potential_trainer", 0)),
             "restarts": {k.name: k.restarts for k in self.kids if k.restarts},
             "clean_exits": {k.name: k.clean_exits for k in self.kids if k.clean_exits},
             "exit_codes": {k.name: k.proc.returncode for k in self.kids if k.proc and k is not self.router},
             "problems": [],
             "folder": str(cfg.run_dir())}
        if status == "ok":
            s["problems"] = check_outcome(cfg, s)
            s["problems"] += [f"{k.name} did not stop when asked and was killed" for k in self.kids if k.killed]
            s["problems"] += [f"{name} exited with code {code} ({EXIT_NAMES.get(code, '?')}) at shutdown: "
                              f"{self._kid(name).failure_line()}"
                              for name, code in s["exit_codes"].items() if code not in (EXIT_OK, None, -9)]
            if s["problems"]:
                s["status"], s["reason"] = "failed", "; ".join(s["problems"])
        return s

    def _kid(self, name: str) -> Child:
        return next(k for k in self.kids if k.name == name)


def _shutdown(kids: list[Child], grace_s: float, hurry: threading.Event | None = None) -> None:
    """SIGTERM to each child, then SIGKILL to those still alive after ``grace_s`` (or as soon as
    ``hurry`` is set: a second stop signal to the launcher)."""
    deadline = time.monotonic() + grace_s
    for k in kids:
        if k.alive():
            k.proc.send_signal(signal.SIGTERM)
    for k in kids:
        if k.proc is None:
            continue
        while k.proc.poll() is None and time.monotonic() < deadline and not (hurry is not None and hurry.is_set()):
            time.sleep(0.05)
        if k.proc.poll() is None:
            log.warning("%s did not stop in %.0fs; killing it", k.name, grace_s)
            k.proc.kill()
            k.proc.wait()
            k.killed = True


def cli() -> None:
    """The command line: ``main``'s exit code, and out by ``os._exit`` — Zenoh's threads are not daemons,
    and a launcher whose run is over must not linger (after a full disk it once did for minutes). Its
    output may lose its reader (``make up | head``): the run goes on, and still stops as it should."""
    quiet_when_gone()
    try:
        code = main()
    except SystemExit as e:
        code = exit_code_for(e)
    except KeyboardInterrupt:                 # before the stop handlers are installed
        code = EXIT_INTERRUPTED
    except BaseException:  # noqa: BLE001 — printed, then the exit code says it
        traceback.print_exc()
        code = EXIT_CRASH
    hard_exit(code)


if __name__ == "__main__":
    cli()
