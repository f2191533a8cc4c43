"""Actor env steps/s inside the system ÷ a bare single-process `env.step + render` loop.

    python bench/system_throughput.py [--task button-press] [--size 84] [--steps 1500] [--rounds 2]

The system side is the real actor service (`python -m services.actor`) as its own process,
acting with a published policy π_θ (3×256), building chunks, publishing them over a Zenoh
router on loopback, and waiting for credit; this process plays the learner's part of the
protocol (it acknowledges each chunk at once), so the figure is the actor's own overhead per
core. The bare side is `TaskEnv.step` + render with random actions at the same settings.
Rounds alternate bare / system in one run; the ratio is the target's (≥ 0.9).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import zenoh  # noqa: E402

from common import keys  # noqa: E402
from common.config import ZenohSettings, dump_config, load_config  # noqa: E402
from common.envs import TaskEnv  # noqa: E402
from common.messages import Credit, TransitionChunk, Weights, decode, encode  # noqa: E402
from common.sac import Actor  # noqa: E402
from common.transport import zenoh_config  # noqa: E402


def bare(task: str, size: int, steps: int) -> float:
    env = TaskEnv(task, image_size=size, seed=0, render=True)
    rng = np.random.default_rng(0)
    env.reset()
    for _ in range(20):
        env.step(rng.uniform(env.action_low, env.action_high))
    t0 = time.perf_counter()
    done = 0
    env.reset()
    while done < steps:
        s = env.step(rng.uniform(env.action_low, env.action_high))
        done += 1
        if s.truncated:
            env.reset()
    dt = time.perf_counter() - t0
    env.close()
    return steps / dt


def system(task: str, size: int, steps: int, port: int) -> float:
    endpoint = f"tcp/127.0.0.1:{port}"
    run = "bench"
    cfg = load_config("cpu", overrides=[f"env.task={task}", f"env.image_size={size}", f"run.name={run}",
                                        f"zenoh.connect=[{endpoint}]", "run.follow_launcher=false"])
    settings = ZenohSettings(connect=[endpoint])
    router = zenoh.open(zenoh_config(settings, mode="router", listen=[endpoint]))
    session = zenoh.open(zenoh_config(settings))
    env = TaskEnv(task, image_size=16, seed=0, render=False)
    pi = Actor(env.obs_dim, env.act_dim, env.action_low, env.action_high, cfg.sac.hidden, cfg.sac.layers)
    env.close()
    policy = Weights(kind="policy", version=1, tensors={k: v.detach().numpy() for k, v in pi.state_dict().items()})
    session.declare_queryable(keys.policy(run), lambda q: q.reply(q.key_expr, encode(policy)))
    stamps: list[tuple[float, int]] = []
    lock = threading.Lock()
    acked: dict[str, int] = {}

    def on_chunk(sample: zenoh.Sample) -> None:
        c = decode(sample.payload.to_bytes(), TransitionChunk)
        with lock:
            stamps.append((time.perf_counter(), c.steps))
            acked[f"{c.actor}/{c.incarnation}"] = c.seq
            msg = Credit(acked=dict(acked), env_steps=0, updates=0)
        session.put(keys.credit(run), encode(msg))

    sub = session.declare_subscriber(keys.all_transitions(run), on_chunk)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "config.yaml"
        dump_config(cfg, path)
        proc = subprocess.Popen([sys.executable, "-m", "services.actor", "--profile", "paper", "--config", str(path)],
                                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            warm = 100
            while True:
                with lock:
                    total = sum(n for _, n in stamps)
                if total >= warm + steps:
                    break
                if proc.poll() is not None:
                    raise RuntimeError("actor exited")
                if not total:       # the actor waits for a first Credit (the learner's "I listen")
                    session.put(keys.credit(run), encode(Credit(acked={}, env_steps=0, updates=0)))
                time.sleep(0.05)
        finally:
            proc.terminate()
            proc.wait(10)
    del sub
    session.close()
    router.close()
    # steps/s between the chunk that crossed the warm-up and the last one
    cum, t_start, n_start = 0, None, 0
    for t, n in stamps:
        cum += n
        if t_start is None and cum >= warm:
            t_start, n_start = t, cum
    t_end = stamps[-1][0]
    return (cum - n_start) / (t_end - t_start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--task", default="button-press")
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--port", type=int, default=17611)
    a = ap.parse_args()
    b, s = [], []
    for r in range(a.rounds):
        b.append(bare(a.task, a.size, a.steps))
        s.append(system(a.task, a.size, a.steps, a.port + r))
        print(f"round {r + 1}: bare {b[-1]:7.1f} steps/s   actor service {s[-1]:7.1f} steps/s", flush=True)
    print(f"{a.task} at {a.size}px, {a.steps} steps per side, one actor process (one core)")
    print(f"bare step+render     : {np.mean(b):7.1f} steps/s")
    print(f"actor in the system  : {np.mean(s):7.1f} steps/s")
    print(f"ratio system/bare = {np.mean(s) / np.mean(b):.3f}  (target ≥ 0.9)")


if __name__ == "__main__":
    main()
