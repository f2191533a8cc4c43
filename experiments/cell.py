"""One cell of an experiment: its folder, its lock, its config — then the run itself (``services.up``).

    python -m experiments.cell <experiment folder> <cell path>       # e.g. runs/x button-press/sparse/seed-0
    python -m experiments.cell <experiment folder> --list FILE --index I   # the I-th path of FILE (Slurm arrays)

Both executors start cells this way, so a cell behaves the same on a laptop and on a cluster:
  - a lock (``cell.lock``, flock) held for the run's life: a second process for the same cell exits
    EXIT_BUSY at once, so two runs never write one folder; the lock dies with its process;
  - the cell's config is the spec's for it; a folder made from a different config (the spec
    changed) is refused, never mixed;
  - a finished cell (summary ``ok`` at its budget) is not run again; an unfinished one resumes from
    its checkpoints (learner, r_ψ, 𝓓: see docs/operations.md "When something fails");
  - its own Zenoh router on a free port; runs that use labels reach the experiment's shared labeler
    through it (``zenoh.router_connect``, the endpoint the labeler wrote to ``labeler.endpoint``);
    when that file names another endpoint (the labeler job restarted on another node or port), the
    run is stopped and started again from its checkpoints, connected to the labeler's new place;
  - ``cell.json`` records what the cell is and every attempt (host, pid, Slurm job and task ids).
Exit code: the launcher's (0 ok, 1 failed, 2 config, 130 interrupted), or EXIT_BUSY / EXIT_CHANGED.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import yaml

from common.config import dump_config, load_config
from common.durable import write_atomic
from common.run_dir import RunDir
from common.runtime import free_port
from experiments.spec import MISSING, Cell, Spec, SpecError, change_text, config_changes, config_hash, load_spec

ROOT = Path(__file__).resolve().parent.parent
EXIT_BUSY = 75            # another process runs this cell now
EXIT_CHANGED = 65         # the folder holds a run of another config
LABELER_CHECK_S = 2.0     # how often a running cell looks whether the shared labeler moved
SLURM_VARS = ("SLURM_JOB_ID", "SLURM_ARRAY_JOB_ID", "SLURM_ARRAY_TASK_ID", "SLURM_JOB_NODELIST", "SLURMD_NODENAME",
              "SLURM_RESTART_COUNT")


def die_with_parent() -> None:
    """In a child (preexec_fn): SIGTERM it when the process that started it dies, even by SIGKILL —
    so a killed runner leaves no cell or labeler behind (Linux; elsewhere a no-op)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def experiment_spec(exp_dir: Path) -> tuple[Spec, float]:
    """The spec and scale an experiment folder was made with (``experiment.yaml``)."""
    meta = yaml.safe_load((exp_dir / "experiment.yaml").read_text())
    return load_spec(exp_dir / "spec.yaml"), float(meta["scale"])


def run_name(spec: Spec, cell: Cell) -> str:
    """The run's Zenoh namespace: unique within everything that shares a router or a labeler."""
    return ".".join([spec.name, *cell.path.parts]).replace("/", ".")


def state(spec: Spec, cell: Cell, exp_dir: Path) -> str:
    """done | failed | interrupted | running | new — from the folder alone."""
    folder = exp_dir / cell.path
    if not folder.exists():
        return "new"
    if locked(folder):
        return "running"
    summary = _summary(folder)
    if summary is None:
        return "interrupted" if RunDir(folder).metrics.exists() else "new"
    if summary.get("status") == "ok" and summary.get("env_steps", 0) >= summary.get("budget", 1):
        return "done"
    return summary.get("status", "failed")


def locked(folder: Path) -> bool:
    path = folder / "cell.lock"
    if not path.exists():
        return False
    with open(path, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.flock(f, fcntl.LOCK_UN)
    return False


def wait_for_endpoint(path: Path, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and path.read_text().strip():
            return path.read_text().strip()
        time.sleep(1.0)
    raise SystemExit(f"error: no shared labeler: {path} did not appear within {timeout_s:.0f}s "
                     "(is the labeler job running? `squeue`)")


def run_cell(exp_dir: Path, cell_path: str, labeler_wait_s: float) -> int:
    spec, scale = experiment_spec(exp_dir)
    cells = {str(c.path): c for c in spec.cells()}
    if cell_path not in cells:
        print(f"error: {cell_path!r} is not a cell of {spec.name}", file=sys.stderr)
        return 2
    cell = cells[cell_path]
    folder = exp_dir / cell.path
    folder.mkdir(parents=True, exist_ok=True)
    lock = open(folder / "cell.lock", "a")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        print(f"{cell_path}: another process runs this cell; not starting a second", file=sys.stderr)
        return EXIT_BUSY
    if state(spec, cell, exp_dir) == "done":
        print(f"{cell_path}: done already")
        return 0
    endpoint_file = exp_dir / "labeler.endpoint"
    if spec.shares_labeler(cell):
        wait_for_endpoint(endpoint_file, labeler_wait_s)
    shared = _read_endpoint(endpoint_file) if spec.shares_labeler(cell) else None
    info_path = RunDir(folder).cell
    while True:
        code, moved = _attempt(spec, cell, scale, folder, info_path, shared, endpoint_file)
        if moved is None:
            return code
        print(f"{cell_path}: the shared labeler started again (at {moved[0]}; was {shared[0]}): restarting the "
              "run from its checkpoints, connected to it", flush=True)
        shared = moved


def _profile_value(spec: Spec, key: str) -> object:
    """The value of ``key`` (``section.field``) in the spec's profile alone, before the spec's overrides."""
    value: object = load_config(spec.profile).model_dump(mode="json")
    for part in key.split("."):
        value = value.get(part, MISSING) if isinstance(value, dict) else MISSING
    return value


def _attempt(spec: Spec, cell: Cell, scale: float, folder: Path, info_path: Path,
             shared: tuple[str, int] | None, endpoint_file: Path) -> tuple[int, tuple[str, int] | None]:
    """One start of the cell's run. (exit code, None) when it ended; (exit code, the labeler's new
    endpoint) when the shared labeler started again — its file rewritten, on another node or port or
    the same — and the run was stopped to reconnect (a stop the runner asked for is never restarted)."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    extra = [f"run.name={run_name(spec, cell)}", f"run.folder={folder}", f"zenoh.connect=[{endpoint}]",
             f"zenoh.router_listen=[{endpoint}]", "zenoh.start_router=true"]
    if shared is not None:
        extra += ["labeler.external=true", f"labeler.name={spec.name}-labeler", f"zenoh.router_connect=[{shared[0]}]"]
    login = spec.credentials(endpoint_file.parent)          # the experiment's folder holds the endpoint file
    if login is not None:      # the experiment's own: its router, its labeler's and the link between them
        extra.append(f"zenoh.credentials={login}")
    cfg = spec.config(cell, scale, extra)
    digest = config_hash(cfg)
    info = json.loads(info_path.read_text()) if info_path.exists() else {}
    added: list[str] = []
    if info.get("config_hash") not in (None, digest):
        before = RunDir(folder).cell_config
        changes = config_changes(yaml.safe_load(before.read_text()) or {}, cfg) if before.exists() else []
        if changes and all(old is MISSING and new == _profile_value(spec, key) for key, old, new in changes):
            # only options newer code added, each at the value the profile gives it (no spec or axis sets
            # it): a change of code, which a cell may resume across (its summary's code_version says which
            # ran last), not of its settings
            added = [change_text(c) for c in changes]
            print(f"note: {folder} resumes with options its first attempts did not have: {'; '.join(added)}",
                  file=sys.stderr)
        else:
            texts = [change_text(c) for c in changes]
            print(f"error: {folder} holds a run of another config (hash {info['config_hash']}, the spec now makes "
                  f"{digest}){': ' + '; '.join(texts[:12]) if texts else ''}"
                  f"{f' (and {len(texts) - 12} more)' if len(texts) > 12 else ''}. Run it with the code and spec "
                  f"that started it (its summary.json names the code version), use a new experiment name, or "
                  f"delete the folder to start this cell again", file=sys.stderr)
            return EXIT_CHANGED, None
    attempt = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "host": socket.gethostname(), "pid": os.getpid(),
               **({"added_options": added} if added else {}),
               **({"labeler": shared[0]} if shared else {}),
               **{k.lower(): os.environ[k] for k in SLURM_VARS if k in os.environ}}
    info.update({"experiment": spec.name, "task": cell.task, "method": cell.method, "seed": cell.seed,
                 "axes": dict(cell.axes), "scale": scale, "budget": cfg.run.steps, "run": cfg.run.name,
                 "profile": spec.profile, "config_hash": digest, "shared_labeler": shared is not None,
                 "attempts": [*info.get("attempts", []), attempt]})
    write_atomic(info_path, json.dumps(info, indent=2))
    cfg_path = RunDir(folder).cell_config          # the cell's whole config; the launcher copies it to config.yaml
    dump_config(cfg, cfg_path)
    cmd = [sys.executable, "-m", "services.up", "--profile", spec.profile, "--config", str(cfg_path)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ, PYTHONUNBUFFERED="1"), preexec_fn=die_with_parent)
    asked_to_stop = []

    def forward(signum, _frame):          # the launcher stops cleanly
        asked_to_stop.append(signum)
        proc.send_signal(signum)

    signal.signal(signal.SIGTERM, forward)
    signal.signal(signal.SIGINT, forward)
    moved = None
    while True:
        try:
            code = proc.wait(timeout=LABELER_CHECK_S)
            break
        except subprocess.TimeoutExpired:
            pass
        now = _read_endpoint(endpoint_file) if shared is not None else None
        if now is not None and now != shared and moved is None:   # the labeler (job) started again
            moved = now
            proc.send_signal(signal.SIGTERM)             # checkpoints stay; the next attempt resumes from them
    attempt["exit_code"] = code
    if moved is not None and not asked_to_stop:
        attempt["ended"] = f"the shared labeler started again at {moved[0]}"
    else:
        moved = None
    write_atomic(info_path, json.dumps(info, indent=2))
    return code, moved


def _read_endpoint(path: Path) -> tuple[str, int] | None:
    """(endpoint, when the file was written): a labeler that starts again rewrites it, even at the same place."""
    try:
        text, written = path.read_text().strip(), path.stat().st_mtime_ns
    except OSError:
        return None        # none now (the labeler is between starts): the run waits for labels meanwhile
    return (text, written) if text else None


def _summary(folder: Path) -> dict | None:
    try:
        return json.loads(RunDir(folder).summary.read_text())
    except (OSError, ValueError):
        return None


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.cell", description=__doc__.split("\n\n")[0])
    ap.add_argument("experiment", type=Path)
    ap.add_argument("cell", nargs="?", help="the cell's path inside the experiment folder")
    ap.add_argument("--list", type=Path, help="a file of cell paths, one per line (Slurm arrays)")
    ap.add_argument("--index", type=int, help="which line of --list")
    ap.add_argument("--labeler-wait-s", type=float, default=3600.0,
                    help="how long to wait for the shared labeler's endpoint file")
    args = ap.parse_args()
    cell = args.cell
    if cell is None:
        if args.list is None or args.index is None:
            ap.error("give a cell path, or --list and --index")
        cell = args.list.read_text().splitlines()[args.index]
    try:
        return run_cell(args.experiment.resolve(), cell, args.labeler_wait_s)
    except SpecError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
