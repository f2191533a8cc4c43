"""Φ recompute: over a full replay buffer ÷ a raw CNN forward, and at the paper's scale.

    python bench/relabel.py [--capacity 20000] [--size 84] [--threads 2] [--batch 1024]
    python bench/relabel.py --paper [--device cuda] [--images 200000] [--store 20000]

Default mode: both sides run the same preference CNN (paper Table 2) over the same number of
images, in alternating rounds in one process; the ratio is what the design targets (≤ 1.1).

``--paper``: for r_ψ = the CNN at 300 px (Meta-World) and ResNet-18 at 360 px (Franka Kitchen),
Table 2: (a) the raw forward, img/s, on a batch already on the device; (b) a full relabel, img/s
and seconds, of ``--images`` images through :class:`common.algo.preference.Potential` (on CUDA:
pinned double buffers, copies overlapping compute) read from a memory-mapped uint8 file of
``--store`` distinct images, cycled when ``--images`` is larger (so the file is page-cached: the
case of a disk-backed replay whose working set the page cache holds).  Where fewer than
200,000 images were relabelled, the time of 200,000 is extrapolated from the measured rate
and printed as such (also when ``--max-seconds`` stopped it early).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.algo.preference import Potential, PreferenceCNN, build_preference_model  # noqa: E402

PAPER_IMAGES = 200_000  # the paper's replay size (Table "Hyperparameters of SAC")
PAPER_MODELS = (("cnn", 300), ("resnet18", 360))  # Table 2: Meta-World CNN at 300 px, Kitchen ResNet-18 at 360 px


def fill(buf, n: int, size: int, chunk: int = 50, episode_steps: int = 500) -> None:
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
        from common.data.replay import Transitions

        buf.add(f"actor-{c % 2}", Transitions(obs, act, z, obs, np.zeros(chunk, bool), trunc, np.full(chunk, ep),
                                              start, img, img[:1] if start[0] else img[:0]))


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def paper_scale(a) -> None:
    """(a) raw forward and (b) full relabel img/s for each of Table 2's models at its image size."""
    device = torch.device(a.device)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {a.threads} threads"
    print(f"Φ at paper scale on {where}, torch {torch.__version__}, fp32 (cuDNN's default TF32 convolutions on CUDA)")
    models = [m for m in PAPER_MODELS if m[0] in a.models.split(",")]
    for name, px in models:
        cnn = dict(kernels=(5, 3, 3, 3), channels=(16, 32, 64, 128), strides=(3, 2, 2, 2))
        pot = Potential(build_preference_model(px, model=name, **cnn), lam=0.9, device=device,
                        batch=a.batch, chunk=a.chunk)
        rng = np.random.default_rng(0)
        # (a) raw forward on a device-resident batch
        x = torch.from_numpy(rng.integers(0, 256, (a.chunk, px, px, 3), dtype=np.uint8)).to(device)
        with torch.inference_mode():
            for _ in range(2):
                pot.model(x)
            _sync(device)
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < a.seconds:
                for _ in range(8 if device.type == "cuda" else 1):  # a sync per 8 batches on CUDA
                    pot.model(x)
                    n += len(x)
                _sync(device)
            raw = n / (time.perf_counter() - t0)
        # (b) full relabel through Potential, streamed from a memory-mapped store
        store_n = min(a.store, a.images)
        path = Path(a.tmp) / f"relabel-bench-{name}-{px}.u8"
        store = np.memmap(path, np.uint8, "w+", shape=(store_n, px, px, 3))
        block = rng.integers(0, 256, (min(1000, store_n), px, px, 3), dtype=np.uint8)
        for i in range(0, store_n, len(block)):  # a random block, repeated (values do not matter to speed)
            store[i:i + len(block)] = block[: store_n - i]
        store.flush()
        pot(store[: a.chunk])  # warm-up (pinned buffers, cuDNN autotune)
        t0 = time.perf_counter()
        done = 0
        while done < a.images and time.perf_counter() - t0 < a.max_seconds:
            lo = done % store_n
            m = min(a.slice, store_n - lo, a.images - done)
            pot(store[lo:lo + m])  # one slice, as the learner's relabel_step between updates
            done += m
        took = time.perf_counter() - t0
        del store
        path.unlink()
        rate = done / took
        full = (f"{took:8.1f} s for {done} images" if done >= PAPER_IMAGES else
                f"{took:8.1f} s for {done} images -> {PAPER_IMAGES / rate:8.0f} s for {PAPER_IMAGES} (EXTRAPOLATED)")
        print(f"{name:>9} {px} px: raw forward {raw:9.1f} img/s | full relabel {rate:9.1f} img/s "
              f"(÷ raw {raw / rate:.2f}), {full}; store {store_n} images ({store_n * px * px * 3 / 1e9:.1f} GB), "
              f"slices of {a.slice}, chunks of {a.chunk}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capacity", type=int, default=20_000)
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--paper", action="store_true", help="paper-scale mode (see above)")
    ap.add_argument("--device", default="cpu", help="--paper: cpu or cuda")
    ap.add_argument("--images", type=int, default=PAPER_IMAGES, help="--paper: images per full relabel")
    ap.add_argument("--store", type=int, default=20_000, help="--paper: distinct images in the memory-mapped file")
    ap.add_argument("--slice", type=int, default=1024, help="--paper: images per Potential call (sac.relabel_batch)")
    ap.add_argument("--chunk", type=int, default=256, help="--paper: Potential's CUDA chunk / raw forward batch")
    ap.add_argument("--seconds", type=float, default=5.0, help="--paper: seconds of raw forward per model")
    ap.add_argument("--models", default="cnn,resnet18", help="--paper: subset of cnn,resnet18")
    ap.add_argument("--max-seconds", type=float, default=float("inf"),
                    help="--paper: stop a full relabel after this long (and extrapolate to 200k)")
    ap.add_argument("--tmp", default="/tmp", help="--paper: folder for the memory-mapped file")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.paper:
        paper_scale(a)
        return
    from common.data.replay import ReplayBuffer  # the replay's own relabel path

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
