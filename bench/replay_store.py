"""The replay's image store in RAM vs memory-mapped on disk: resident memory and SAC updates/s.

    python bench/replay_store.py [--sizes 100000 200000] [--px 84] [--threads 1] [--folder DIR]

1. RSS: one subprocess per (storage, size) fills a ReplayBuffer with random 84 px transitions
   (50-step chunks, 500-step episodes, a commit per chunk as the learner's credits make them), then
   runs SAC updates at batch 512 sampled from it; it reports VmRSS, split into RssAnon (the
   process's own memory) and RssFile (mapped pages of the store, which the page cache may drop),
   and VmHWM (peak).
2. updates/s, side by side in one process: an in-memory and a disk-backed buffer with the same
   inserts, alternating short rounds of SAC updates (paper networks 3×256, batch 512) on each;
   median updates/s of each and the ratio disk ÷ memory.
3. The page cache not holding the store: the disk-backed buffer is closed, its files' pages are
   dropped (fsync + posix_fadvise DONTNEED; fincore says what is left), it is reopened from its
   commit, and the first updates after that are timed (cold) against the warm rate.

The store's files go in a temporary folder under --folder (default: the system's temp dir), removed after.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.data.replay import ReplayBuffer, Transitions

OBS, ACT, CHUNK, EPISODE = 39, 4, 50, 500


def proc_status() -> dict[str, float]:
    """VmRSS, RssAnon, RssFile, VmHWM of this process, in MB."""
    out = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        k, _, v = line.partition(":")
        if k in ("VmRSS", "RssAnon", "RssFile", "VmHWM"):
            out[k] = int(v.split()[0]) / 1024
    return out


def make(n: int, px: int, folder: Path | None) -> ReplayBuffer:
    return ReplayBuffer(n, OBS, ACT, (px, px, 3), gamma=0.99, seed=0, folder=folder, slack=1024 if folder else 0)


def fill(buf: ReplayBuffer, n: int, px: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (8 * CHUNK, px, px, 3), dtype=np.uint8)   # reused: filling is not the point
    for c in range(n // CHUNK):
        t = c * CHUNK
        start = np.zeros(CHUNK, bool)
        start[0] = t % EPISODE == 0
        trunc = np.zeros(CHUNK, bool)
        trunc[-1] = (t + CHUNK) % EPISODE == 0
        img = images[(c % 8) * CHUNK:(c % 8 + 1) * CHUNK]
        obs = rng.normal(size=(CHUNK, OBS)).astype(np.float32)
        buf.add(f"actor-{c % 2}", Transitions(obs, rng.uniform(-1, 1, (CHUNK, ACT)).astype(np.float32),
                                              (rng.random(CHUNK) < 0.1).astype(np.float32), obs, np.zeros(CHUNK, bool),
                                              trunc, np.full(CHUNK, t // EPISODE), start, img,
                                              img[:1] if start[0] else img[:0]))
        buf.commit({"chunk": c})          # the learner commits before each Credit that acknowledges more


def sac_and_step(threads: int, batch: int):
    import torch

    from common.algo.sac import SAC

    torch.set_num_threads(threads)
    sac = SAC(OBS, ACT, -np.ones(ACT, np.float32), np.ones(ACT, np.float32), hidden=256, layers=3, seed=0)

    def step(buf: ReplayBuffer) -> None:
        b = buf.sample(batch)
        t = torch.from_numpy
        sac.update(t(b.obs), t(b.action), t(b.reward), t(b.next_obs), t(b.terminated))
    return step


def rss_child(a) -> None:
    folder = Path(a.folder) / "replay" if a.storage == "disk" else None
    step = sac_and_step(a.threads, a.batch)
    base = proc_status()                 # torch and the networks, before the buffer
    buf = make(a.n, a.px, folder)
    t0 = time.perf_counter()
    fill(buf, a.n, a.px)
    filled_s = time.perf_counter() - t0
    after_fill = proc_status()
    t0 = time.perf_counter()
    for _ in range(a.updates):
        step(buf)
    ups = a.updates / (time.perf_counter() - t0)
    print(json.dumps({"storage": a.storage, "n": a.n, "fill_s": filled_s, "base": base, "after_fill": after_fill,
                      "after_updates": proc_status(), "updates_per_s": ups}))


def drop_page_cache(folder: Path) -> None:
    for f in folder.glob("*.npy"):
        fd = os.open(f, os.O_RDONLY)
        try:
            os.fsync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def cached_mb(folder: Path) -> float:
    """Resident page-cache MB of the store's files (util-linux fincore), or NaN without it."""
    try:
        out = subprocess.run(["fincore", "--bytes", "--noheadings", "--output", "RES", *map(str, folder.glob("*.npy"))],
                             capture_output=True, text=True, check=True).stdout
        return sum(int(x) for x in out.split()) / 2**20
    except (OSError, subprocess.CalledProcessError, ValueError):
        return float("nan")


def speed_child(a) -> None:
    folder = Path(a.folder) / "replay"
    mem, disk = make(a.n, a.px, None), make(a.n, a.px, folder)
    fill(mem, a.n, a.px)
    fill(disk, a.n, a.px)
    step = sac_and_step(a.threads, a.batch)

    def rate(buf: ReplayBuffer) -> float:
        t0 = time.perf_counter()
        for _ in range(a.updates):
            step(buf)
        return a.updates / (time.perf_counter() - t0)

    for _ in range(5):                     # warm-up
        step(mem)
        step(disk)
    rates = {"memory": [], "disk": []}
    for _ in range(a.rounds):
        rates["memory"].append(rate(mem))
        rates["disk"].append(rate(disk))
    ratios = [d / m for d, m in zip(rates["disk"], rates["memory"])]
    # the page cache without the store: drop its pages, reopen from the commit, time the first updates
    disk.commit({"bench": True})
    disk.close()
    del disk
    gc.collect()                           # the mappings go with the buffer: mapped pages cannot be dropped
    drop_page_cache(folder)
    left = cached_mb(folder)
    t0 = time.perf_counter()
    disk = make(a.n, a.px, folder)
    reopen_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    step(disk)
    first_s = time.perf_counter() - t0
    cold = [rate(disk) for _ in range(3)]
    paged_in = cached_mb(folder)            # what sampling read back: the states, not the images
    # a full relabel's read of every image, cold, against warm (a trivial Φ: the read is what is timed)
    disk.close()
    del disk
    gc.collect()
    drop_page_cache(folder)
    left_before_read = cached_mb(folder)
    disk = make(a.n, a.px, folder)
    read = {}
    for phase in ("cold", "warm"):
        disk.begin_relabel(disk.version + 1, lambda images: images.reshape(len(images), -1).max(1).astype(np.float32))
        t0 = time.perf_counter()
        while not disk.relabel_step(1024):
            pass
        read[phase] = time.perf_counter() - t0
        disk.commit({})
    print(json.dumps({"n": a.n, "rates": rates, "ratios": ratios, "cached_mb_after_drop": left, "reopen_s": reopen_s,
                      "cold_rates": cold, "relabel_read_s": read, "cached_mb_before_read": left_before_read,
                      "first_update_s": first_s, "cached_mb_after_cold": paged_in, "images_gb": disk.next_image.nbytes / 1e9}))


def child(a, mode: str, **kw) -> dict:
    folder = Path(tempfile.mkdtemp(prefix="replay-bench-", dir=a.folder))
    try:
        args = [sys.executable, __file__, "--child", mode, "--folder", str(folder), "--px", str(a.px),
                "--threads", str(a.threads), "--batch", str(a.batch)]
        for k, v in kw.items():
            args += [f"--{k}", str(v)]
        out = subprocess.run(args, capture_output=True, text=True, check=False)
        if out.returncode != 0:
            raise SystemExit(f"{mode} {kw} failed:\n{out.stderr[-3000:]}")
        return json.loads(out.stdout.strip().splitlines()[-1])
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 200_000])
    ap.add_argument("--px", type=int, default=84)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--updates", type=int, default=30, help="updates per timed round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--speed-size", type=int, default=200_000, help="buffer size of the side-by-side run")
    ap.add_argument("--folder", default=None, help="where the store's files go (default: the temp dir)")
    ap.add_argument("--skip-rss", action="store_true", help="only the side-by-side part")
    ap.add_argument("--child", default=None)
    ap.add_argument("--storage", default="memory")
    ap.add_argument("--n", type=int, default=0)
    a = ap.parse_args()
    if a.child == "rss":
        return rss_child(a)
    if a.child == "speed":
        return speed_child(a)
    print(f"{a.px} px, batch {a.batch}, {a.threads} torch thread(s), SAC 3×256")
    print(f"{'storage':8} {'transitions':>11} {'VmRSS MB':>9} {'RssAnon':>8} {'RssFile':>8} {'VmHWM':>8}"
          f"  (after the updates; before the buffer: VmRSS/RssAnon)")
    for n in [] if a.skip_rss else a.sizes:
        for storage in ("memory", "disk"):
            r = child(a, "rss", storage=storage, n=n, updates=a.updates)
            s, b = r["after_updates"], r["base"]
            print(f"{storage:8} {n:>11} {s['VmRSS']:9.0f} {s['RssAnon']:8.0f} {s['RssFile']:8.0f} {s['VmHWM']:8.0f}"
                  f"  ({b['VmRSS']:.0f}/{b['RssAnon']:.0f})  fill {r['fill_s']:.1f} s, {r['updates_per_s']:.1f} updates/s")
    r = child(a, "speed", n=a.speed_size, updates=a.updates, rounds=a.rounds)
    m, d = statistics.median(r["rates"]["memory"]), statistics.median(r["rates"]["disk"])
    print(f"\nside by side, {a.speed_size} transitions ({r['images_gb']:.1f} GB of images), {a.rounds} rounds × "
          f"{a.updates} updates:")
    print(f"  memory {m:6.1f} updates/s   disk {d:6.1f} updates/s   ratio disk/memory {d / m:.3f} "
          f"(median of per-round ratios {statistics.median(r['ratios']):.3f})")
    print(f"  page cache dropped ({r['cached_mb_after_drop']:.0f} MB of the store left cached), reopened in "
          f"{r['reopen_s']:.2f} s: first update {r['first_update_s']:.2f} s, then "
          f"{', '.join(f'{x:.1f}' for x in r['cold_rates'])} updates/s ({r['cached_mb_after_cold']:.0f} MB paged in)")
    rr = r["relabel_read_s"]
    print(f"  a full relabel's read of every image ({r['cached_mb_before_read']:.0f} MB cached before): "
          f"cold {rr['cold']:.2f} s, warm {rr['warm']:.2f} s")


if __name__ == "__main__":
    main()
