"""Actor env steps/s inside the system ÷ a bare `env.step + render` loop, with 1, 2, 4 … environments
per actor process (actors.envs_per_actor).

    python bench/system_throughput.py [--task button-press] [--size 84] [--steps 1000] [--rounds 3] [--envs 1,2,4]

For each n, side by side in each round:
  * bare: n `TaskEnv`s stepped + rendered in turn, random actions — the env loop alone;
  * core: the actor's own loop without Zenoh — `VecActor` (common/cores/actor.py) with one batched forward
    of a 3×256 policy π_θ per step for the n environments, chunks built and encoded, acknowledged at once;
  * system: the real actor service (`python -m services.actor`, actors.envs_per_actor=n) as its own
    process, acting with a published policy, publishing chunks over a Zenoh router on loopback and
    waiting for credit; this process plays the learner's part of the protocol (it acknowledges each
    chunk at once), so the figure is the actor's own overhead.
Each side runs in a fresh process of its own. Each figure is env steps/s of all n environments
together, by the wall clock and per CPU-second the stepping process used (all its threads: Mesa's
llvmpipe renders on several) — the per-core figure. The system ÷ bare ratio is the target's (≥ 0.9).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import zenoh  # noqa: E402

from common.algo.sac_nets import Actor  # noqa: E402
from common.bus.transport import zenoh_config  # noqa: E402
from common.config import ZenohSettings, dump_config, load_config  # noqa: E402
from common.cores.actor import ChunkWriter, VecActor  # noqa: E402
from common.envs import TaskEnv  # noqa: E402
from common.protocol import keys  # noqa: E402
from common.protocol.messages import Credit, TransitionChunk, Weights, decode, encode  # noqa: E402


def _warm(envs: list[TaskEnv], rng: np.random.Generator) -> None:
    for env in envs:
        env.reset()
        for _ in range(20):
            env.step(rng.uniform(env.action_low, env.action_high))
        env.reset()


def bare(task: str, size: int, steps: int, n: int) -> tuple[float, float]:
    """(env steps/s, env steps per CPU-second) of n environments stepped + rendered in turn."""
    envs = [TaskEnv(task, image_size=size, seed=i, render=True) for i in range(n)]
    rng = np.random.default_rng(0)
    _warm(envs, rng)
    t0, c0 = time.perf_counter(), time.process_time()
    done = 0
    while done < steps:
        for env in envs:
            s = env.step(rng.uniform(env.action_low, env.action_high))
            if s.truncated:
                env.reset()
        done += n
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    for env in envs:
        env.close()
    return done / dt, done / dc


def _policy(task: str, hidden: int, layers: int) -> Actor:
    env = TaskEnv(task, image_size=16, seed=0, render=False)
    pi = Actor(env.obs_dim, env.act_dim, env.action_low, env.action_high, hidden, layers)
    env.close()
    return pi


def core(task: str, size: int, steps: int, n: int, hidden: int, layers: int, chunk_steps: int) -> tuple[float, float]:
    """(env steps/s, per CPU-second) of the actor's loop without Zenoh: VecActor with the policy, chunks
    encoded and acknowledged at once."""
    envs = [TaskEnv(task, image_size=size, seed=i, render=True) for i in range(n)]
    _warm(envs, np.random.default_rng(0))
    writers = [ChunkWriter("bench", "actor-0", "inc", chunk_steps, 2, 10.0, send=lambda payload: None, env=i)
               for i in range(n)]
    vec = VecActor(envs, writers, list(range(n)), _policy(task, hidden, layers))
    vec.reset()
    for _ in range(10):              # torch's first forwards
        vec.step(policy_version=1)
    vec.steps = 0
    t0, c0 = time.perf_counter(), time.process_time()
    while vec.steps < steps:
        if vec.step(policy_version=1):
            vec.flush(1)
            vec.acked({w.stream: w.seq - 1 for w in writers})
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    for env in envs:
        env.close()
    return vec.steps / dt, vec.steps / dc


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system, all threads) a process has used so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def system(task: str, size: int, steps: int, n: int, port: int) -> tuple[float, float]:
    """(env steps/s, per CPU-second of the actor process) of the actor service with n environments."""
    endpoint = f"tcp/127.0.0.1:{port}"
    run = "bench"
    cfg = load_config("cpu", overrides=[f"env.task={task}", f"env.image_size={size}", f"run.name={run}",
                                        f"zenoh.connect=[{endpoint}]", "run.follow_launcher=false",
                                        f"actors.envs_per_actor={n}"])
    settings = ZenohSettings(connect=[endpoint])
    router = zenoh.open(zenoh_config(settings, mode="router", listen=[endpoint]))
    session = zenoh.open(zenoh_config(settings))
    pi = _policy(task, cfg.sac.hidden, cfg.sac.layers)
    policy = Weights(kind="policy", version=1, tensors={k: v.detach().numpy() for k, v in pi.state_dict().items()})
    session.declare_queryable(keys.policy(run), lambda q: q.reply(q.key_expr, encode(policy)))
    stamps: list[tuple[float, int]] = []
    lock = threading.Lock()
    acked: dict[str, int] = {}

    def on_chunk(sample: zenoh.Sample) -> None:
        c = decode(sample.payload.to_bytes(), TransitionChunk)
        with lock:
            stamps.append((time.perf_counter(), c.steps))
            acked[c.stream] = c.seq
            msg = Credit(acked=dict(acked), env_steps=0, updates=0)
        session.put(keys.credit(run), encode(msg))

    sub = session.declare_subscriber(keys.all_transitions(run), on_chunk)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "config.yaml"
        dump_config(cfg, path)
        proc = subprocess.Popen([sys.executable, "-m", "services.actor", "--profile", "paper", "--config", str(path)],
                                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            warm = 100 * n
            cpu = []            # (env steps, CPU seconds) of the actor as the warm-up ends, and at the end
            while True:
                with lock:
                    total = sum(k for _, k in stamps)
                if total >= warm and not cpu or total >= warm + steps:
                    cpu.append((total, _cpu_s(proc.pid)))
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
    # steps/s between the flush that crossed the warm-up and the last one: the n environments step in
    # lockstep and flush together, so a flush is complete with its n-th chunk
    flushes = [(stamps[i + n - 1][0], sum(k for _, k in stamps[i:i + n])) for i in range(0, len(stamps) - n + 1, n)]
    cum, t_start, n_start = 0, None, 0
    for t, k in flushes:
        cum += k
        if t_start is None and cum >= warm:
            t_start, n_start = t, cum
    t_end = flushes[-1][0]
    (s0, c0), (s1, c1) = cpu[0], cpu[-1]
    return (cum - n_start) / (t_end - t_start), (s1 - s0) / (c1 - c0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="button-press")
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--steps", type=int, default=1000, help="env steps per side, all environments together")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--envs", default="1,2,4", help="environments per actor process to measure, comma-separated")
    ap.add_argument("--port", type=int, default=17611)
    ap.add_argument("--side", choices=("bare", "core", "system"), help=argparse.SUPPRESS)   # one measurement, in this process
    a = ap.parse_args()
    ns = [int(x) for x in a.envs.split(",")]
    cfg = load_config("cpu")
    torch.set_num_threads(cfg.actors.torch_threads)      # as the actor service runs its policy
    if a.side is not None:
        n = ns[0]
        got = {"bare": lambda: bare(a.task, a.size, a.steps, n),
               "core": lambda: core(a.task, a.size, a.steps, n, cfg.sac.hidden, cfg.sac.layers, cfg.actors.chunk_steps),
               "system": lambda: system(a.task, a.size, a.steps, n, a.port)}[a.side]()
        print(json.dumps(got))
        return
    sides = ("bare", "core", "system")
    got: dict[tuple[str, int], list[tuple[float, float]]] = {(side, n): [] for side in sides for n in ns}
    port = a.port

    def measure(side: str, n: int, port: int) -> tuple[float, float]:
        """One side in a fresh process of its own (its CPU seconds its own alone)."""
        out = subprocess.run([sys.executable, __file__, "--side", side, "--envs", str(n), "--task", a.task,
                              "--size", str(a.size), "--steps", str(a.steps), "--port", str(port)],
                             cwd=ROOT, capture_output=True, text=True, check=True).stdout
        return tuple(json.loads(out.strip().splitlines()[-1]))

    for r in range(a.rounds):
        for n in ns:
            for side in sides:
                got[side, n].append(measure(side, n, port))
            port += 1
            line = "   ".join(f"{side} {got[side, n][-1][0]:6.1f}/s ({got[side, n][-1][1]:6.1f}/CPU-s)" for side in sides)
            (sw, sc), (bw, bc) = got["system", n][-1], got["bare", n][-1]
            print(f"round {r + 1}, {n} env{'s' if n > 1 else ' '}: {line}   system/bare {sw / bw:.3f} "
                  f"({sc / bc:.3f}/CPU-s)", flush=True)
    print(f"\n{a.task} at {a.size}px, {a.steps} env steps per side, each side a fresh process, mean of {a.rounds} rounds; "
          "env steps/s of all its environments (per CPU-second in brackets)")
    mean = {k: np.mean(v, axis=0) for k, v in got.items()}
    for n in ns:
        wall, cpu = ([s[i] / b[i] for s, b in zip(got["system", n], got["bare", n])] for i in (0, 1))
        print(f"{n} env{'s' if n > 1 else ' '} per actor: bare {mean['bare', n][0]:6.1f} ({mean['bare', n][1]:6.1f})   "
              f"core {mean['core', n][0]:6.1f} ({mean['core', n][1]:6.1f})   "
              f"system {mean['system', n][0]:6.1f} ({mean['system', n][1]:6.1f})   "
              f"system/bare {np.mean(wall):.3f} ({np.mean(cpu):.3f}/CPU-s; rounds {', '.join(f'{x:.3f}' for x in wall)} "
              f"({', '.join(f'{x:.3f}' for x in cpu)}))   "
              f"system per CPU-s ÷ {ns[0]} env's {mean['system', n][1] / mean['system', ns[0]][1]:.3f}")
    print("target: system/bare ≥ 0.9 (on a core of its own: on a shared machine the per-CPU-second ratio is the one)")


if __name__ == "__main__":
    main()
