"""Does SAC learn the same with ``sac.matmul_precision=reduced``? Pendulum-v1, side by side.

    python bench/sac_precision.py [--steps 8000] [--seeds 0,1] [--threads 1]

``reduced`` runs the SAC update's fp32 matmuls at the device's fast precision (bfloat16 products
on AMX / AVX512-BF16 CPUs, TF32 on CUDA; common/algo/sac.py).  It is ~1.8x faster per update on such
a CPU (``bench/sac_updates.py``), and about 3 significant digits per product are lost.  This runs
the project's SAC (the paper's 3x256 networks and batch 512) on Gymnasium's Pendulum-v1, a dense-
reward task SAC solves in a few thousand steps, with each precision from the same seed, and prints
per run the mean return of the last 10 training episodes and of 10 deterministic evaluation
episodes, and the wall time.  Pendulum's returns run from about -1800 (early in training) to about
-150 (swung up and held).  One update per env step after 1,000 random steps.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from common.algo.sac import SAC  # noqa: E402
from common.algo.sac_nets import check_matmul_precision  # noqa: E402


def run(precision: str, seed: int, steps: int, batch: int, random_steps: int = 1000) -> dict:
    import gymnasium as gym

    env = gym.make("Pendulum-v1")
    low, high = env.action_space.low, env.action_space.high
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    sac = SAC(obs_dim, act_dim, low, high, seed=seed, matmul_precision=precision)
    cap = steps
    O = np.zeros((cap, obs_dim), np.float32)
    A = np.zeros((cap, act_dim), np.float32)
    R = np.zeros(cap, np.float32)
    O2 = np.zeros((cap, obs_dim), np.float32)
    D = np.zeros(cap, np.float32)
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)  # the actor's exploration noise (Actor.act draws from torch's generator)
    obs, _ = env.reset(seed=seed)
    ep_ret, returns, t0 = 0.0, [], time.perf_counter()
    for t in range(steps):
        if t < random_steps:
            a = rng.uniform(low, high).astype(np.float32)
        else:
            a = sac.actor.act(obs, deterministic=False)
        nxt, r, term, trunc, _ = env.step(a)
        O[t], A[t], R[t], O2[t], D[t] = obs, a, r, nxt, float(term)
        ep_ret += float(r)
        obs = nxt
        if term or trunc:
            returns.append(ep_ret)
            ep_ret = 0.0
            obs, _ = env.reset()
        if t + 1 >= random_steps:
            idx = torch.from_numpy(rng.integers(0, t + 1, batch))
            sac.update(*(torch.from_numpy(x)[idx] for x in (O, A, R, O2, D)))
    train_s = time.perf_counter() - t0
    evals = []
    for k in range(10):
        o, _ = env.reset(seed=10_000 + seed * 100 + k)
        total, done = 0.0, False
        while not done:
            o, r, term, trunc, _ = env.step(sac.actor.act(o, deterministic=True))
            total += float(r)
            done = term or trunc
        evals.append(total)
    return {"train_last10": statistics.mean(returns[-10:]), "eval": statistics.mean(evals), "seconds": train_s,
            "updates": sac.updates}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=8000)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        check_matmul_precision("reduced", torch.device("cpu"))
    except ValueError as e:
        print(f"nothing to compare on this CPU: {e}")
        return 0
    print(f"Pendulum-v1, SAC 3x256, batch {args.batch}, {args.steps} env steps, threads {args.threads}")
    print(f"{'precision':<10}{'seed':>5}{'train last 10':>15}{'eval (10 det.)':>16}{'updates':>9}{'wall s':>8}")
    results: dict[str, list[dict]] = {"ieee": [], "reduced": []}
    for seed in (int(s) for s in args.seeds.split(",")):
        for precision in ("ieee", "reduced"):  # alternated, so machine noise falls on both alike
            r = run(precision, seed, args.steps, args.batch)
            results[precision].append(r)
            print(f"{precision:<10}{seed:>5}{r['train_last10']:>15.1f}{r['eval']:>16.1f}{r['updates']:>9}"
                  f"{r['seconds']:>8.1f}", flush=True)
    for precision, rs in results.items():
        print(f"{precision}: eval mean {statistics.mean(r['eval'] for r in rs):.1f}, "
              f"wall {sum(r['seconds'] for r in rs):.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
