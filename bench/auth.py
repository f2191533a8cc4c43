"""What credentials and the router's access control cost a run: env steps/s and the label round trip,
with ``zenoh.credentials`` on (Zenoh user/password per role + the ACL from common/protocol/keys.py TOPOLOGY) and
off, side by side.

    python bench/auth.py [--steps 2000] [--rounds 2] [--profile smoke]

Each round runs the same whole run twice — the launcher, its router on loopback, every service — once
without and once with a fresh credentials folder (``python -m services.credentials``), alternating, and
reads each run's own records: ``summary.json``'s ``env_steps_per_s`` and the potential trainer's
``labels/round_wait_s`` (a label request sent → its reply taken, per round). The ratio on/off is the
figure; on this machine's busy cores the absolute numbers move from run to run.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def one_run(profile: str, steps: int, runs_dir: Path, name: str, credentials: Path | None) -> tuple[float, list[float]]:
    args = [sys.executable, "-m", "services.up", "--profile", profile, f"run.steps={steps}", f"run.name={name}",
            f"run.runs_dir={runs_dir}"]
    args.append(f"zenoh.credentials={credentials}" if credentials is not None else "zenoh.auth=none")
    proc = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=1800)
    run = runs_dir / name
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    if proc.returncode != 0 or summary.get("status") != "ok":
        raise SystemExit(f"run {name} did not end ok (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
    with open(run / "metrics.csv") as f:
        waits = [float(r["value"]) for r in csv.DictReader(f) if r["metric"] == "labels/round_wait_s"]
    return float(summary["env_steps_per_s"]), waits


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--profile", default="smoke")
    a = ap.parse_args()
    rate = {"off": [], "on": []}
    wait = {"off": [], "on": []}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        creds = tmp / "credentials"
        subprocess.run([sys.executable, "-m", "services.credentials", "--out", str(creds)], cwd=ROOT, check=True,
                       capture_output=True)
        for r in range(a.rounds):
            for mode in ("off", "on"):
                s, w = one_run(a.profile, a.steps, tmp / "runs", f"auth-{mode}-{r}", creds if mode == "on" else None)
                rate[mode].append(s)
                wait[mode] += w
                print(f"round {r + 1}, credentials+ACL {mode:3}: {s:6.1f} env steps/s, label round trip median "
                      f"{1e3 * statistics.median(w):6.1f} ms over {len(w)} rounds", flush=True)
    off, on = statistics.mean(rate["off"]), statistics.mean(rate["on"])
    w_off, w_on = statistics.median(wait["off"]), statistics.median(wait["on"])
    print(f"{a.profile} profile, {a.steps} env steps a run, {a.rounds} runs each")
    print(f"env steps/s          off {off:6.1f}   on {on:6.1f}   on/off {on / off:.3f}")
    print(f"label round trip (ms) off {1e3 * w_off:6.1f}   on {1e3 * w_on:6.1f}   on/off {w_on / w_off:.3f}")


if __name__ == "__main__":
    main()
