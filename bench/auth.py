"""What credentials and the router's access control cost a run: env steps/s and the label round trip,
with ``zenoh.credentials`` on (Zenoh user/password per role + the ACL from common/protocol/keys.py TOPOLOGY) and
off, side by side.

    python bench/auth.py [--steps 2000] [--rounds 2] [--profile smoke]
    python bench/auth.py --micro [--messages 3000]       # start-up and per-message costs, in one process

Each round runs the same whole run twice — the launcher, its router on loopback, every service — once
without and once with a fresh credentials folder (``python -m services.credentials``), alternating, and
reads each run's own records: ``summary.json``'s ``env_steps_per_s`` and the potential trainer's
``labels/round_wait_s`` (a label request sent → its reply taken, per round). The ratio on/off is the
figure; on this machine's busy cores the absolute numbers move from run to run.

``--micro`` measures the parts, alternating off and on in one process, with a router of its own on loopback:
making a credentials folder; opening a client session (the login); a message from the actor role to the
learner role (puts of 1 KB and 256 KB, the transitions key, messages/s until the last arrives); a query
from the trainer role to the labeler role answered at once (round trip, median).
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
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


def micro(messages: int, rounds: int) -> None:
    import zenoh

    from common.bus import credentials
    from common.bus.transport import zenoh_config
    from common.config import ZenohSettings
    from common.protocol import keys
    from common.runtime import free_port

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        credentials.write_credentials(Path(tmp) / "c", ["tcp/127.0.0.1:7447"])
        made_ms = 1e3 * (time.perf_counter() - t0)
        results: dict[str, dict[str, list[float]]] = {"off": {}, "on": {}}
        for _ in range(rounds):
            for mode in ("off", "on"):
                at = f"tcp/127.0.0.1:{free_port()}"
                z = ZenohSettings(connect=[at], router_listen=[at], router_timeout_s=5,
                                  **({"credentials": str(Path(tmp) / "c")} if mode == "on" else {"auth": "none"}))
                router = zenoh.open(zenoh_config(z, mode="router", listen=[at]))
                try:
                    for name, value in _parts(zenoh, z, zenoh_config, keys, messages).items():
                        results[mode].setdefault(name, []).append(value)
                finally:
                    router.close()
    print(f"make a credentials folder: {made_ms:.1f} ms (once per checkout or experiment)")
    print(f"{rounds} rounds, off and on alternating, medians:")
    for name in results["off"]:
        off, on = statistics.median(results["off"][name]), statistics.median(results["on"][name])
        print(f"  {name:<34} off {off:9.2f}   on {on:9.2f}   on/off {on / off:.3f}")


def _parts(zenoh, z, zenoh_config, keys, messages: int) -> dict[str, float]:
    """One round's figures against the router ``z`` names: login, puts per second by size, query round trip."""
    out: dict[str, float] = {}
    opens = []
    for _ in range(5):
        t0 = time.perf_counter()
        zenoh.open(zenoh_config(z, mode="client", role="actor-0")).close()
        opens.append(1e3 * (time.perf_counter() - t0))
    out["open a session (ms)"] = statistics.median(opens)
    actor = zenoh.open(zenoh_config(z, mode="client", role="actor-0"))
    learner = zenoh.open(zenoh_config(z, mode="client", role="learner"))
    trainer = zenoh.open(zenoh_config(z, mode="client", role="potential_trainer"))
    labeler = zenoh.open(zenoh_config(z, mode="client", role="labeler"))
    try:
        key = keys.transitions("bench", "actor-0")
        for size in (1024, 256 * 1024):
            got = threading.Semaphore(0)
            sub = learner.declare_subscriber(key, lambda _s: got.release())
            pub = actor.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.3)                                  # the subscription reaches the publisher
            payload = bytes(size)
            t0 = time.perf_counter()
            for _ in range(messages):
                pub.put(payload)
            for _ in range(messages):
                if not got.acquire(timeout=30):
                    raise SystemExit(f"a {size}-byte message never arrived: is the access control refusing it?")
            out[f"actor→learner {size // 1024} KB (msg/s)"] = messages / (time.perf_counter() - t0)
            pub.undeclare()
            sub.undeclare()
        qkey = keys.labeler_queries("bench")
        queryable = labeler.declare_queryable(qkey, lambda q: q.reply(q.key_expr, b"ok"))
        time.sleep(0.3)
        trips = []
        for _ in range(200):
            t0 = time.perf_counter()
            replies = [r for r in trainer.get(qkey, payload=b"q", timeout=5.0) if r.ok is not None]
            if not replies:
                raise SystemExit("a label query got no answer: is the access control refusing it?")
            trips.append(1e3 * (time.perf_counter() - t0))
        out["trainer→labeler query (ms)"] = statistics.median(trips)
        queryable.undeclare()
    finally:
        for s in (actor, learner, trainer, labeler):
            s.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--profile", default="smoke")
    ap.add_argument("--micro", action="store_true", help="start-up and per-message costs only, in one process")
    ap.add_argument("--messages", type=int, default=3000, help="--micro: puts per size and round")
    a = ap.parse_args()
    if a.micro:
        micro(a.messages, max(a.rounds, 3))
        return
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
