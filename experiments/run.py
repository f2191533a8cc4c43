"""Run an experiment: every cell of a spec, here or on a Slurm cluster, resumable — then its report.

    python -m experiments.run configs/experiments/cpu.yaml                  # local executor
    python -m experiments.run SPEC --executor slurm --partition cpu --time 24:00:00
    python -m experiments.run SPEC --scale 0.05     # every budget × 0.05 (recorded in each cell)
    make experiment SPEC=configs/experiments/cpu.yaml [SCALE=0.05] [EXECUTOR=slurm] [ARGS=...]

Re-running the same command skips finished cells and resumes unfinished ones from their checkpoints
(experiments/cell.py); a cell another process still runs is left alone. One line per cell is
printed as it changes state, and a progress line (done/total, env steps, estimated time left) every
``--every`` seconds.

Executors, behind one interface (``start(cells)``, ``poll()``, ``stop()``):
  - local: at most ``--parallel`` cells at once (default: the spec's ``parallel``, else one per two
    cores), each its own launcher on its own Zenoh port; one shared labeler for every cell that uses
    labels, started and stopped here;
  - slurm: one array job for the cells (``sbatch --array``, at most ``--parallel`` at once), plus one
    long-running labeler job (``--gres=gpu:1`` by default for a VLM backend) that the cell jobs
    reach over Zenoh; partitions, time limits, accounts and extra ``#SBATCH`` lines from the spec's
    ``slurm`` section or the command line. A cell job near its time limit stops its run (the
    checkpoints stay) and requeues itself; the requeued job resumes.
Exit code: 0 every cell done, 1 some cell failed, 2 a bad spec, 130 interrupted.
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from collections import deque
from pathlib import Path

import yaml

from common.run_dir import RunDir
from common.runtime import quiet_when_gone
from experiments.cell import ROOT, die_with_parent, state
from experiments.spec import Cell, Spec, SpecError, load_spec, scaled

EXIT_INTERRUPTED = 130
VLM_BACKENDS = ("vllm", "transformers")      # need a GPU: the labeler job asks for one by default
MAX_LABELER_RESTARTS = 3      # a shared labeler (process or job) that ends while cells need it is started again


# ----------------------------------------------------------------------------- the experiment folder
def prepare(spec: Spec, runs_dir: Path, scale: float, executor: str) -> Path:
    """runs/<name>/ with the spec (spec.yaml) and how it runs (experiment.yaml); refuses a folder made
    at another scale (its cells' budgets differ: never mixed)."""
    exp_dir = (runs_dir / spec.name).resolve()
    exp_dir.mkdir(parents=True, exist_ok=True)
    meta_path = exp_dir / "experiment.yaml"
    if meta_path.exists():
        old = yaml.safe_load(meta_path.read_text()) or {}
        if float(old.get("scale", scale)) != scale:
            raise SpecError(f"{exp_dir} was run at --scale {old['scale']}, not {scale}: use a new experiment "
                            "name (or the same scale)")
    folder = spec.credentials(exp_dir)
    if folder is not None and not spec.overrides.get("zenoh.credentials"):
        from common.bus.credentials import ensure_credentials

        if ensure_credentials(folder, ["tcp/127.0.0.1:7447"], link=True):
            print(f"credentials: made {folder}/ (the cells, the shared labeler and the link between their routers "
                  "log in with it)", flush=True)
    shutil.copyfile(spec.source, exp_dir / "spec.yaml")
    meta_path.write_text(yaml.safe_dump({"name": spec.name, "scale": scale, "executor": executor,
                                         "spec": str(spec.source), "cells": len(spec.cells())}, sort_keys=False))
    return exp_dir


def labeler_overrides(spec: Spec, exp_dir: Path) -> list[str]:
    """The shared labeler's overrides, for either executor: its login (the experiment's credentials, or
    zenoh.auth=none where the spec opts out: its router is then open, as the cells' are) and the spec's
    ``labeler:`` fields."""
    folder = spec.credentials(exp_dir)
    return ([f"zenoh.credentials={folder}"] if folder is not None else ["zenoh.auth=none"]) \
        + [f"labeler.{k}={v}" for k, v in spec.labeler.items()]


def _cell_progress(exp_dir: Path, cell: Cell) -> tuple[int, float | None]:
    """(env steps, last eval success rate) from the tail of the cell's metrics.csv."""
    path = RunDir(exp_dir / cell.path).metrics
    steps, success = 0, None
    try:
        with open(path, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 65536))
            lines = f.read().decode(errors="replace").splitlines()[1:]
    except OSError:
        return steps, success
    for line in lines:
        parts = line.split(",")
        if len(parts) != 5:
            continue
        if parts[3] == "learner/env_steps":
            steps = max(steps, int(float(parts[4])))
        elif parts[3] == "eval/success_rate":
            success = float(parts[4])
    return steps, success


# ----------------------------------------------------------------------------- executors
class LabelerRestarts:
    """The shared labeler's restarts, one rule for both executors: start (or submit) it again up to
    ``MAX_LABELER_RESTARTS`` times, saying so; past that the experiment fails, naming where to look."""

    def __init__(self, limit: int = MAX_LABELER_RESTARTS):
        self.limit, self.used = limit, 0

    def spend(self, ended: str, again: str, see: str) -> None:
        """``ended``: what happened ("the shared labeler exited with code 1"); ``again``: what is done about it."""
        if self.used >= self.limit:
            raise RuntimeError(f"{ended}, {self.limit + 1} times; see {see}")
        self.used += 1
        print(f"{ended}: {again} ({self.used} of {self.limit}); its cells reconnect from their checkpoints", flush=True)


class LocalExecutor:
    """Cells as subprocesses of this process, at most ``parallel`` at once; one shared labeler."""

    def __init__(self, spec: Spec, exp_dir: Path, parallel: int):
        self.spec, self.exp_dir, self.parallel = spec, exp_dir, parallel
        self.queue: deque[Cell] = deque()
        self.running: dict[Cell, subprocess.Popen] = {}
        self.labeler: subprocess.Popen | None = None
        self.restarts = LabelerRestarts()

    def start(self, cells: list[Cell]) -> None:
        if any(self.spec.shares_labeler(c) for c in cells) and (self.labeler is None or self.labeler.poll() is not None):
            self._start_labeler()
        self.queue.extend(cells)

    def _start_labeler(self) -> None:
        from common.runtime import free_port

        endpoint_file = self.exp_dir / "labeler.endpoint"
        endpoint_file.unlink(missing_ok=True)
        endpoint = f"tcp/127.0.0.1:{free_port()}"     # a restarted labeler takes a new port: its cells follow it there
        cmd = [sys.executable, "-m", "services.labeler", "--router", "--profile", self.spec.profile,
               "--endpoint-file", str(endpoint_file), f"labeler.name={self.spec.name}-labeler",
               f"zenoh.router_listen=[{endpoint}]", f"zenoh.connect=[{endpoint}]", "run.follow_launcher=false",
               *labeler_overrides(self.spec, self.exp_dir)]
        log = open(self.exp_dir / "labeler.log", "ab")
        self.labeler = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                                        preexec_fn=die_with_parent)
        log.close()
        print(f"shared labeler ({self.spec.labeler.get('backend', 'oracle')}) on {endpoint}, "
              f"log {self.exp_dir / 'labeler.log'}", flush=True)

    def poll(self) -> dict[Cell, int]:
        """Start what may start; the cells that ended since the last poll, with their exit codes."""
        ended = {}
        for cell, proc in list(self.running.items()):
            if proc.poll() is not None:
                ended[cell] = proc.returncode
                del self.running[cell]
        if self.labeler is not None and self.labeler.poll() is not None:
            self.restarts.spend(f"the shared labeler exited with code {self.labeler.returncode}", "starting it again",
                                str(self.exp_dir / "labeler.log"))
            self._start_labeler()
        while self.queue and len(self.running) < self.parallel:
            cell = self.queue.popleft()
            (self.exp_dir / cell.path).mkdir(parents=True, exist_ok=True)
            log = open(self.exp_dir / cell.path / "cell.log", "ab")       # the launcher's output
            self.running[cell] = subprocess.Popen(
                [sys.executable, "-m", "experiments.cell", str(self.exp_dir), str(cell.path), "--labeler-wait-s", "120"],
                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=die_with_parent)
            log.close()
        return ended

    def busy(self) -> bool:
        return bool(self.queue or self.running)

    def stop(self, cells_too: bool = True) -> None:
        """Stop the labeler, and the cells still running (always: they are this process's children)."""
        for proc in self.running.values():
            proc.send_signal(signal.SIGTERM)          # the launcher stops; checkpoints stay: resumable
        for proc in self.running.values():
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
        self.running.clear()
        self.queue.clear()
        if self.labeler is not None and self.labeler.poll() is None:
            self.labeler.send_signal(signal.SIGTERM)
            try:
                self.labeler.wait(30)
            except subprocess.TimeoutExpired:
                self.labeler.kill()
        (self.exp_dir / "labeler.endpoint").unlink(missing_ok=True)


class SlurmExecutor:
    """An array job for the cells, one labeler job; Slurm places and requeues, this process watches."""

    def __init__(self, spec: Spec, exp_dir: Path, parallel: int, options: dict, env: dict | None = None):
        self.spec, self.exp_dir, self.parallel = spec, exp_dir, parallel
        self.options = {**spec.slurm, **{k: v for k, v in options.items() if v}}
        self.env = env or dict(os.environ)
        self.folder = exp_dir / "slurm"
        self.folder.mkdir(exist_ok=True)
        self.arrays: dict[str, list[Cell]] = {}      # array job id -> its cells
        self.labeler_job: str | None = None
        self.restarts = LabelerRestarts()

    def _sbatch(self, script: Path) -> str:
        out = subprocess.run(["sbatch", "--parsable", str(script)], env=self.env, capture_output=True, text=True)
        if out.returncode != 0:
            raise RuntimeError(f"sbatch {script} failed: {out.stderr.strip()}")
        return out.stdout.strip().split(";")[0]

    def _header(self, name: str, opts: dict, output: str) -> list[str]:
        lines = ["#!/bin/bash", f"#SBATCH --job-name={name}", f"#SBATCH --output={output}", f"#SBATCH --chdir={ROOT}"]
        for key, flag in (("partition", "partition"), ("time", "time"), ("account", "account"),
                          ("cpus_per_task", "cpus-per-task"), ("mem", "mem"), ("gres", "gres")):
            if opts.get(key):
                lines.append(f"#SBATCH --{flag}={opts[key]}")
        lines += [f"#SBATCH {x}" for x in opts.get("extra", [])]
        return lines

    def _setup(self) -> list[str]:
        """The spec's ``slurm.setup`` lines (module load, conda activate, …), after every #SBATCH line (sbatch
        reads no directive past the first command)."""
        setup = self.options.get("setup", [])
        setup = [setup] if isinstance(setup, str) else list(setup)
        return ["# slurm.setup (the spec's preamble)", *map(str, setup)] if setup else []

    def dry_run(self, cells: list[Cell]) -> list[Path]:
        """The sbatch scripts ``start`` would submit for ``cells``, written to ``slurm/dry-run/``; nothing
        is submitted."""
        folder = self.folder / "dry-run"
        folder.mkdir(exist_ok=True)
        listing = folder / "cells.txt"
        listing.write_text("".join(f"{c.path}\n" for c in cells))
        written = []
        if cells:
            (folder / "cells.sbatch").write_text(self._cells_script(cells, listing))
            written.append(folder / "cells.sbatch")
        if any(self.spec.shares_labeler(c) for c in cells):
            (folder / "labeler.sbatch").write_text(self._labeler_script())
            written.append(folder / "labeler.sbatch")
        return written

    def start(self, cells: list[Cell]) -> None:
        if not cells:         # every cell left is another process's (still ending): nothing to submit yet
            return
        if any(self.spec.shares_labeler(c) for c in cells) and not self._labeler_alive():
            self._submit_labeler()
        listing = self.folder / f"cells-{int(time.time())}.txt"
        listing.write_text("".join(f"{c.path}\n" for c in cells))
        script = self.folder / "cells.sbatch"
        script.write_text(self._cells_script(cells, listing))
        job = self._sbatch(script)
        self.arrays[job] = list(cells)
        (self.folder / "arrays").open("a").write(f"{job} {listing.name}\n")
        print(f"cells array job {job}: {len(cells)} tasks, at most {self.parallel} at once "
              f"(sbatch script {script})", flush=True)

    def _cells_script(self, cells: list[Cell], listing: Path) -> str:
        py = shlex.quote(sys.executable)
        grace = int(self.options.get("requeue_grace_s", 120))
        opts = {k: v for k, v in self.options.items() if k != "labeler"}
        return "\n".join(self._header(f"{self.spec.name}-cells", opts, str(self.folder / "cell-%A_%a.out")) + [
            f"#SBATCH --array=0-{len(cells) - 1}%{self.parallel}", "#SBATCH --requeue",
            f"#SBATCH --signal=B:USR1@{grace}", *self._setup(),
            "# near the time limit: stop the run (its checkpoints stay), requeue; the requeued job resumes",
            # (an array task is named <array job>_<task>: its own job id is not always accepted)
            "trap 'kill -TERM $child; wait $child; scontrol requeue ${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}' USR1",
            f"{py} -m experiments.cell {shlex.quote(str(self.exp_dir))} --list {shlex.quote(str(listing))} "
            "--index $SLURM_ARRAY_TASK_ID &", "child=$!", "wait $child", "code=$?", "wait $child 2>/dev/null",
            "exit $code", ""])

    def _submit_labeler(self) -> None:
        (self.exp_dir / "labeler.endpoint").unlink(missing_ok=True)
        script = self.folder / "labeler.sbatch"
        script.write_text(self._labeler_script())
        self.labeler_job = self._sbatch(script)
        (self.folder / "labeler.job").write_text(self.labeler_job)
        print(f"labeler job {self.labeler_job} submitted", flush=True)

    def _labeler_script(self) -> str:
        py = shlex.quote(sys.executable)
        lab_opts = {**{k: v for k, v in self.options.items() if k in ("partition", "account", "time", "extra")},
                    **self.options.get("labeler", {})}
        if "gres" not in lab_opts and self.spec.labeler.get("backend", "oracle") in VLM_BACKENDS:
            lab_opts["gres"] = "gpu:1"
        port = int(self.options.get("labeler_port", 17447))
        return "\n".join(self._header(f"{self.spec.name}-labeler", lab_opts,
                                                 str(self.folder / "labeler-%j.out")) + [*self._setup(),
            f"exec {py} -m services.labeler --router --profile {self.spec.profile} "
            f"--endpoint-file {shlex.quote(str(self.exp_dir / 'labeler.endpoint'))} "
            f"labeler.name={self.spec.name}-labeler 'zenoh.router_listen=[tcp/0.0.0.0:{port}]' "
            f"'zenoh.connect=[tcp/127.0.0.1:{port}]' run.follow_launcher=false "
            + " ".join(shlex.quote(x) for x in labeler_overrides(self.spec, self.exp_dir)), ""])

    def _labeler_alive(self) -> bool:
        job = self.folder / "labeler.job"
        if not job.exists():
            return False
        self.labeler_job = job.read_text().strip()
        return bool(self._squeue(self.labeler_job))

    def _squeue(self, job: str) -> list[str]:
        out = subprocess.run(["squeue", "-h", "-j", job, "-o", "%i %T"], env=self.env, capture_output=True, text=True)
        return [ln for ln in out.stdout.splitlines() if ln.strip()] if out.returncode == 0 else []

    def poll(self) -> dict[Cell, int]:
        ended = {}
        for job in [j for j in self.arrays if not self._squeue(j)]:
            for cell in self.arrays.pop(job):
                st = state(self.spec, cell, self.exp_dir)
                ended[cell] = 0 if st == "done" else (EXIT_INTERRUPTED if st == "interrupted" else 1)
        if self.labeler_job and self.arrays and not self._squeue(self.labeler_job):
            self.restarts.spend(f"the labeler job {self.labeler_job} ended", "submitting it again",
                                f"{self.folder}/labeler-*.out")
            self._submit_labeler()
        return ended

    def busy(self) -> bool:
        return bool(self.arrays)

    def stop(self, cells_too: bool = False) -> None:
        jobs = [j for j in (self.labeler_job, *(self.arrays if cells_too else ())) if j]
        if jobs:
            subprocess.run(["scancel", *jobs], env=self.env, capture_output=True)
        (self.exp_dir / "labeler.endpoint").unlink(missing_ok=True)


# ----------------------------------------------------------------------------- the runner
def run(spec: Spec, exp_dir: Path, executor, scale: float, every_s: float, stop_flag: list[bool]) -> int:
    cells = spec.selected()
    states = {c: state(spec, c, exp_dir) for c in cells}
    todo = [c for c in cells if states[c] not in ("done", "running")]
    for c in cells:
        print(f"  {states[c]:<11} {c.path}", flush=True)
    elsewhere = [c for c in cells if states[c] == "running"]
    if elsewhere:
        print(f"{len(elsewhere)} cell(s) run in another process now: left alone", flush=True)
    total, done0 = len(cells), sum(s == "done" for s in states.values())
    print(f"experiment {spec.name}: {total} cell{'' if total == 1 else 's'}, {done0} done, {len(todo)} to run "
          f"(budget {scaled(spec.budget, scale)} env steps each, scale {scale})", flush=True)
    if not todo and not elsewhere:
        return 0
    executor.start(todo)
    todo += elsewhere             # watched: if one ends unfinished (its runner died), it is run here
    t0, last_print = time.monotonic(), 0.0
    budget = scaled(spec.budget, scale)
    steps_before = sum(min(_cell_progress(exp_dir, c)[0], budget) for c in todo)   # resumed cells' earlier steps
    try:
        while executor.busy() or elsewhere:
            if stop_flag[0]:
                print("interrupted: stopping the running cells (they resume on the next run)", flush=True)
                executor.stop(cells_too=True)
                return EXIT_INTERRUPTED
            for cell in [c for c in elsewhere if state(spec, c, exp_dir) != "running"]:
                elsewhere.remove(cell)
                if state(spec, cell, exp_dir) != "done":
                    print(f"  resuming   {cell.path} (its other process ended)", flush=True)
                    executor.start([cell])
            for cell, code in executor.poll().items():
                print(f"  {state(spec, cell, exp_dir):<11} {cell.path} (exit {code})", flush=True)
            now = time.monotonic()
            if now - last_print >= every_s:
                last_print = now
                progress = {c: _cell_progress(exp_dir, c) for c in todo}
                steps = sum(min(s, budget) for s, _ in progress.values())
                done = sum(state(spec, c, exp_dir) == "done" for c in cells)
                rate = max(0, steps - steps_before) / max(now - t0, 1e-9)        # this runner's own steps
                eta = (f"~{(len(todo) * budget - steps) / rate / 60:.0f} min left" if rate > 0
                       else "time left: after the first env steps")
                lines = [f"[{now - t0:6.0f}s] {done}/{total} done | {steps}/{len(todo) * budget} env steps "
                         f"({rate:.0f}/s) | {eta}"]
                for c in todo:
                    s, succ = progress[c]
                    if 0 < s < budget:
                        lines.append(f"    {str(c.path):<50} {s:>8} steps  success "
                                     f"{f'{succ:.2f}' if succ is not None else '-'}")
                print("\n".join(lines), flush=True)
            time.sleep(1.0)
    finally:
        executor.stop()
    failed = [c for c in cells if state(spec, c, exp_dir) != "done"]
    print(f"experiment {spec.name}: {total - len(failed)}/{total} cells done"
          + (f"; not done: {', '.join(str(c.path) for c in failed)}" if failed else ""), flush=True)
    return 1 if failed else 0


def default_parallel(spec: Spec) -> int:
    return int(spec.parallel or max(1, (os.cpu_count() or 2) // 2))


def slurm_executor(args: argparse.Namespace, spec: Spec, exp_dir: Path, parallel: int) -> SlurmExecutor:
    """The Slurm executor with the command line's options over the spec's ``slurm:`` section."""
    opts = {"partition": args.partition, "time": args.time, "account": args.account,
            "cpus_per_task": args.cpus_per_task, "mem": args.mem}
    if args.sbatch:
        opts["extra"] = [*spec.slurm.get("extra", []), *args.sbatch]
    if args.labeler_gres:
        opts["labeler"] = {**spec.slurm.get("labeler", {}), "gres": args.labeler_gres}
    return SlurmExecutor(spec, exp_dir, parallel, opts)


def resolve_spec(path: Path) -> Path:
    """``path`` as given, or — when no such file is here — the packaged spec of that name: ``cpu``,
    ``cpu.yaml`` or ``configs/experiments/cpu.yaml`` from any directory (an installed ``vlm-pbrs``)."""
    if path.exists():
        return path
    from configs import CONFIG_DIR

    packaged = CONFIG_DIR / "experiments" / (path.name if path.suffix == ".yaml" else f"{path.name}.yaml")
    return packaged if packaged.exists() else path


def _only(flag: str, given: str | None, known: list, kind: type) -> list | None:
    """``--methods a,b`` (or --tasks, --seeds) as a list of the spec's own values; SpecError on a value the
    spec does not sweep."""
    if not given:
        return None
    try:
        only = [kind(v.strip()) for v in given.split(",") if v.strip()]
    except ValueError:
        raise SpecError(f"{flag}: {given!r} is not a comma-separated list of {kind.__name__}") from None
    unknown = [v for v in only if v not in known]
    if unknown:
        raise SpecError(f"{flag}: {', '.join(map(str, unknown))} not in the spec's {known}")
    return only


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.run", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("spec", type=Path, help="configs/experiments/<name>.yaml")
    ap.add_argument("--executor", choices=("local", "slurm"), default="local")
    ap.add_argument("--scale", type=float, default=1.0, help="multiply every budget (a CPU-only machine: e.g. 0.05)")
    ap.add_argument("--parallel", type=int, default=None, help="cells at once (default: the spec's, else cores/2)")
    ap.add_argument("--runs-dir", type=Path, default=Path("runs"))
    ap.add_argument("--every", type=float, default=30.0, help="seconds between progress lines")
    ap.add_argument("--methods", default=None, help="only these methods' cells, e.g. sparse,vlm-pbrs (part of a sweep)")
    ap.add_argument("--tasks", default=None, help="only these tasks' cells, e.g. button-press")
    ap.add_argument("--seeds", default=None, help="only these seeds' cells, e.g. 0,1")
    ap.add_argument("--dry-run", action="store_true", help="list the cells and their state; run nothing")
    ap.add_argument("--no-report", action="store_true", help="do not aggregate and plot at the end")
    slurm = ap.add_argument_group("slurm (override the spec's slurm section)")
    for flag in ("partition", "time", "account", "cpus-per-task", "mem"):
        slurm.add_argument(f"--{flag}", default=None)
    slurm.add_argument("--sbatch", action="append", default=[], help="an extra #SBATCH line, e.g. --sbatch=--qos=high")
    slurm.add_argument("--labeler-gres", default=None, help="the labeler job's --gres (default gpu:1 for a VLM)")
    args = ap.parse_args()
    try:
        spec = load_spec(resolve_spec(args.spec))
        spec.only_methods = _only("--methods", args.methods, spec.methods, str)
        spec.only_tasks = _only("--tasks", args.tasks, spec.tasks, str)
        spec.only_seeds = _only("--seeds", args.seeds, spec.seeds, int)
        if args.scale <= 0:
            raise SpecError("--scale must be > 0")
        exp_dir = prepare(spec, args.runs_dir, args.scale, args.executor)
    except SpecError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    parallel = args.parallel or default_parallel(spec)
    if args.dry_run:
        for c in spec.selected():
            print(f"  {state(spec, c, exp_dir):<11} {c.path}")
        if args.executor == "slurm":       # the scripts it would submit, for the cells not done
            todo = [c for c in spec.selected() if state(spec, c, exp_dir) not in ("done", "running")]
            for path in slurm_executor(args, spec, exp_dir, parallel).dry_run(todo):
                print(f"  would submit {path}")
        return 0
    if args.executor == "local":
        executor = LocalExecutor(spec, exp_dir, parallel)
    else:
        executor = slurm_executor(args, spec, exp_dir, parallel)
    stop_flag = [False]

    def on_signal(signum, _frame):
        stop_flag[0] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        code = run(spec, exp_dir, executor, args.scale, args.every, stop_flag)
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if code != EXIT_INTERRUPTED and not args.no_report:
        try:
            from experiments.report import report
        except ImportError:
            print("(no experiments.report: figures not made)", file=sys.stderr)
        else:
            print(f"report: {report(exp_dir, quiet=True)}", flush=True)
    return code


if __name__ == "__main__":
    quiet_when_gone()      # a sweep outlives the terminal or pipe it was started from
    raise SystemExit(main())
