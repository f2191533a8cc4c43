"""`make down [RUN=<name>]`: stop what runs left behind (standard library only).

With ``RUN``, only that run: the launcher and services listed in ``<runs>/<RUN>/pids``. Without,
every run of this checkout: each ``<runs>/*/pids`` plus any ``python -m services.*`` process
whose working directory is this checkout. A pid is stopped only while it is still a
``services.*`` process of this checkout (pids are reused; other checkouts are never touched).
The launcher goes first (SIGTERM: it stops its own services cleanly), then whatever is left.
"""

from __future__ import annotations

import argparse
import os
import signal
import time
from pathlib import Path

from common.run_dir import RunDir


def _cmdline(pid: int) -> list[bytes]:
    return Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")


def _is_ours(pid: int, root: Path) -> str | None:
    """The ``services.<name>`` module if pid is one of this checkout's service processes, else None."""
    try:
        cmd = _cmdline(pid)
        if Path(os.readlink(f"/proc/{pid}/cwd")).resolve() != root:
            return None
    except OSError:
        return None
    if b"-m" not in cmd:
        return None
    module = cmd[cmd.index(b"-m") + 1] if cmd.index(b"-m") + 1 < len(cmd) else b""
    return module.decode(errors="replace") if module.startswith(b"services.") else None


def _listed(pids_file: Path) -> list[tuple[str, int]]:
    out = []
    for line in pids_file.read_text().splitlines():
        words = line.split()
        if len(words) == 2 and words[1].isdigit():
            out.append((words[0], int(words[1])))
    return out


def targets(root: Path, runs_dir: Path, run: str | None) -> list[tuple[str, str, int]]:
    """(run, service, pid) of every live process to stop, launchers first."""
    found: dict[int, tuple[str, str, int]] = {}
    files = [RunDir(runs_dir / run).pids] if run else sorted(runs_dir.glob(f"*/{RunDir('.').pids.name}"))
    for f in files:
        if f.exists():
            for name, pid in _listed(f):
                if _is_ours(pid, root):
                    found[pid] = (f.parent.name, name, pid)
    if not run:   # also services whose pids file is gone (a launcher killed mid-write)
        for proc in Path("/proc").glob("[0-9]*"):
            pid = int(proc.name)
            module = _is_ours(pid, root) if pid not in found else None
            if module and pid != os.getpid() and module != "services.down":
                name = "launcher" if module == "services.up" else module.removeprefix("services.")
                found[pid] = ("?", name, pid)
    return sorted(found.values(), key=lambda t: (t[1] != "launcher", t[0], t[1]))


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except (OSError, IndexError):
        return False


def _wait_gone(pids: list[int], timeout_s: float) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.2)
    return [p for p in pids if alive(p)]


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m services.down", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", default=os.environ.get("RUN") or None, help="stop only this run")
    parser.add_argument("--runs-dir", default=os.environ.get("RUNS_DIR", "runs"), help="the runs folder (run.runs_dir)")
    args = parser.parse_args()
    root = Path.cwd().resolve()
    runs_dir = Path(args.runs_dir).resolve()
    if args.run and not (runs_dir / args.run).is_dir():
        print(f"no run {args.run!r} in {runs_dir}")
        return 1
    todo = targets(root, runs_dir, args.run)
    if not todo:
        print(f"nothing of {'run ' + args.run if args.run else 'this checkout'} is running")
        return 0
    for run, name, pid in todo:
        print(f"stopping {name:<18} pid {pid:<8} run {run}")
    launchers = [pid for _, name, pid in todo if name == "launcher"]
    for pid in launchers:                        # a launcher stops its own services cleanly
        os.kill(pid, signal.SIGTERM)
    _wait_gone(launchers, 30)
    rest = [pid for _, _, pid in todo if alive(pid)]
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in rest:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        rest = _wait_gone(rest, 10)
        if not rest:
            break
    gone = sum(not alive(pid) for _, _, pid in todo)
    print(f"stopped {gone} of {len(todo)} process(es)")
    return 0 if gone == len(todo) else 1


if __name__ == "__main__":
    raise SystemExit(main())
