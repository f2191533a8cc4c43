"""`make down`: stop every service process a run left behind (standard library only).

Looks at ``runs/*/pids`` written by the launcher and at any ``python -m services.*`` process
whose working directory is this checkout.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path


def _ours(root: Path) -> set[int]:
    pids: set[int] = set()
    for f in root.glob("runs/*/pids"):
        for line in f.read_text().splitlines():
            words = line.split()
            if words and words[-1].isdigit():
                pids.add(int(words[-1]))
        f.unlink(missing_ok=True)
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            cmd = (proc / "cmdline").read_bytes().split(b"\0")
            if b"-m" in cmd and any(c.startswith(b"services.") for c in cmd) and \
                    Path(os.readlink(proc / "cwd")).resolve() == root:
                pids.add(int(proc.name))
        except OSError:
            continue
    pids.discard(os.getpid())
    return pids


def main() -> int:
    root = Path.cwd().resolve()
    pids = _ours(root)
    found = len(pids)
    for sig in (signal.SIGTERM, signal.SIGKILL):
        live = []
        for pid in pids:
            try:
                os.kill(pid, sig)
                live.append(pid)
            except ProcessLookupError:
                pass
        if not live:
            break
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(_alive(p) for p in live):
            time.sleep(0.2)
        pids = {p for p in live if _alive(p)}
    print(f"stopped {found} leftover service process(es)" if found else "nothing left running")
    return 0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except (OSError, IndexError):
        return False


if __name__ == "__main__":
    raise SystemExit(main())
