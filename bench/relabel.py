"""Φ recompute over a full (wrapped) replay buffer ÷ a raw CNN forward over the same images.

    python bench/relabel.py [--capacity 20000] [--size 84] [--threads 2] [--batch 1024]

Both sides run the same preference CNN (paper Table 2) over the same number of images, in
alternating rounds in one process; the ratio is what the design targets (≤ 1.1).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.preference import Potential, PreferenceCNN  # noqa: E402
from common.replay import ReplayBuffer, Transitions  # noqa: E402


def fill(buf: ReplayBuffer, n: int, size: int, chunk: int = 50, episode_steps: int = 500) -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (chunk, size, size, 3), dtype=np.uint8)
    obs = np.zeros((chunk, 39), np.float32)
    act = np.zeros((chunk, 4), np.float32)
    z = np.zeros(chunk, np.float32)
    for c in range(n // chunk):
        t = c * chunk
        ep = t // episode_steps
        start = np.zeros(chunk, bool)
        start[0] = t % episode_steps == 0
        trunc = np.zeros(chunk, bool)
        trunc[-1] = (t + chunk) % episode_steps == 0
        buf.add(f"actor-{c % 2}", Transitions(obs, act, z, obs, np.zeros(chunk, bool), trunc, np.full(chunk, ep),
                                              start, img, img[:1] if start[0] else img[:0]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--capacity", type=int, default=20_000)
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    buf = ReplayBuffer(a.capacity, 39, 4, (a.size, a.size, 3), gamma=0.99)
    fill(buf, int(a.capacity * 1.25), a.size)          # wrapped: relabel must cover every slot
    assert buf.size == a.capacity and buf.inserted > a.capacity
    potential = Potential(PreferenceCNN(a.size), lam=0.9, batch=a.batch)
    images = buf.next_image                             # the same images, read raw
    with torch.no_grad():
        potential(images[: a.batch])                    # warm-up
    raw_t, relabel_t = [], []
    for r in range(a.rounds):
        t0 = time.perf_counter()
        with torch.no_grad():
            for i in range(0, len(images), a.batch):
                potential.model(torch.from_numpy(images[i:i + a.batch]))
        raw_t.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        buf.begin_relabel(r + 1, potential)
        while not buf.relabel_step(a.batch):
            pass
        relabel_t.append(time.perf_counter() - t0)
    raw, rel = min(raw_t), min(relabel_t)
    print(f"buffer {a.capacity} transitions at {a.size}px (wrapped), {a.threads} threads, batch {a.batch}")
    print(f"raw CNN forward : {raw:7.3f} s  ({a.capacity / raw:8.0f} img/s)")
    print(f"full Φ relabel  : {rel:7.3f} s  ({a.capacity / rel:8.0f} transitions/s)")
    print(f"ratio relabel/raw = {rel / raw:.3f}  (target ≤ 1.1)")


if __name__ == "__main__":
    main()
