"""VLM labeler throughput and latency on this machine (no GPU, no model hub needed).

    python bench/labeler.py [--pairs 64] [--size 84] [--max-tokens 32] [--skip-transformers]

Measures, each printed as a figure:
  1. ``openai`` backend against the local stub chat-completions server (its own process on
     127.0.0.1, answers at once): labels/s and per-request latency (sent → answered; each worker
     encodes its pair's PNGs before, beside the other workers' requests) at concurrency 1 and 4 — the overhead
     (PNG encoding, JSON, HTTP) a real server's generation time adds to. The pairs are drawn from 24
     frames, so a batch holds each frame several times and the backend encodes it once; the lines
     "every image distinct" send the same pairs with one pixel changed in each image, so that every
     image is encoded (as in a batch of pairs from a large replay, asked in one order);
  2. the same through the labeler service over Zenoh (M = 20 pairs per query, as the paper's
     potential trainer asks, at the labeler's default concurrency 8): query round-trip latency and
     labels/s, cold, from the cache, and cold with every image distinct;
  3. ``transformers`` backend on the tiny random Qwen3-VL (~0.2M parameters) on the CPU, with
     ``max_tokens`` new tokens per answer: labels/s and per-batch latency (processor + generate).

These are the system's own costs. A real VLM's figures (Qwen3-VL-8B, Ovis2-16B on a GPU) are
dominated by generation and are NOT measured here.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.config import LabelerSettings, load_config  # noqa: E402
from common.labeling.backend import PairBatch  # noqa: E402
from common.labeling.vlm.openai_backend import OpenAIBackend  # noqa: E402
from common.runtime import free_port  # noqa: E402


@contextlib.contextmanager
def stub_server_process():
    """The stub chat-completions server in its own process (so its work does not share our GIL)."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "testing.stub_server", "--port", str(port)],
                            cwd=Path(__file__).resolve().parent.parent, stdout=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.05)
        yield f"http://127.0.0.1:{port}/v1"
    finally:
        proc.terminate()
        proc.wait(10)


def frames(size: int, k: int = 24, seed: int = 0) -> np.ndarray:
    """``k`` real renders of button-press along one random-action trajectory: what the labeler is sent in
    a run. (Uniform noise, which this bench once used, is incompressible and makes PNG encoders spend
    their time on filter search a real render never needs.)"""
    from common.envs import TaskEnv, action_dim

    rng = np.random.default_rng(seed)
    out = []
    with TaskEnv("button-press", image_size=size, seed=seed, render=True) as env:
        _, img, _ = env.reset()
        out.append(img)
        while len(out) < k:
            for _ in range(4):
                step = env.step(rng.uniform(-1, 1, action_dim("button-press")).astype(np.float32))
            out.append(step.image)
    return np.stack(out)


_FRAMES: dict[int, np.ndarray] = {}
WARM = 500          # warm-up pairs come from past every measured range


def pairs(n: int, size: int, start: int = 0) -> PairBatch:
    """Pairs ``start`` … ``start + n`` of one fixed shuffle of every ordered pair of real renders: disjoint
    ranges never share a pair, so a cold labeler cannot answer from its cache."""
    if size not in _FRAMES:
        _FRAMES[size] = frames(size)
    f = _FRAMES[size]
    k = len(f)
    order = np.random.default_rng(0).permutation([(i, j) for i in range(k) for j in range(k) if i != j])
    if start + n > len(order):
        raise ValueError(f"pairs {start}…{start + n} asked, {len(order)} distinct pairs of {k} frames")
    i, j = order[start:start + n, 0], order[start:start + n, 1]
    return PairBatch(goal=["Press a button."] * n, images0=f[i], images1=f[j],
                     truth0=np.zeros((n, 2), np.float32), truth1=np.zeros((n, 2), np.float32),
                     task=["button-press"] * n, run=["bench"] * n)


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, max(0, int(round(q * (len(xs) - 1)))))]


def line(name: str, n: int, wall: float, lat: list[float]) -> None:
    print(f"  {name:<44} {n / wall:8.1f} labels/s   latency mean {1e3 * statistics.mean(lat):8.1f} ms"
          f"  p50 {1e3 * pct(lat, 0.5):8.1f}  p95 {1e3 * pct(lat, 0.95):8.1f}  ({n} pairs)", flush=True)


def bench_openai(n: int, size: int) -> None:
    print(f"openai backend → stub server (own process, 127.0.0.1), {size}×{size} images:")
    with stub_server_process() as url:
        for conc in (1, 4):
            be = OpenAIBackend(LabelerSettings(backend="openai", base_url=url, concurrency=conc, cache_path=""))
            lat: list[float] = []
            ask = be._ask

            def timed(body, ask=ask, lat=lat):    # one request, sent → answered (encoding is before it)
                t = time.perf_counter()
                a = ask(body)
                lat.append(time.perf_counter() - t)
                return a

            be._ask = timed
            be.label(pairs(4, size, start=WARM))     # warm-up
            for b, what in ((pairs(n, size), ""), (distinct(pairs(n, size)), ", every image distinct")):
                lat.clear()
                t0 = time.perf_counter()
                out = be.label(b)
                wall = time.perf_counter() - t0
                assert len(out.labels) == n and all(out.parsed)
                line(f"concurrency {conc}{what}", n, wall, lat)
            be.close()


def distinct(b: PairBatch) -> PairBatch:
    """The same pairs with one pixel of every image changed so that no two images of the batch are equal."""
    for images, side in ((b.images0, 0), (b.images1, 1)):
        for i in range(len(images)):
            v = 2 * i + side
            images[i, 0, 0] = (v & 255, v >> 8 & 255, 7)
    return b


def bench_service(n_queries: int, size: int) -> None:
    import zenoh

    from common.bus.transport import Bus, zenoh_config
    from common.config import ZenohSettings
    from common.protocol import keys
    from common.protocol.messages import LabelReply, LabelRequest
    from services import labeler

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    zs = ZenohSettings(connect=[endpoint], router_listen=[endpoint])
    router = zenoh.open(zenoh_config(zs, mode="router", listen=[endpoint]))
    print(f"labeler service over Zenoh, openai backend → stub server, {n_queries} queries × 20 pairs, {size} px:")
    with stub_server_process() as url, tempfile.TemporaryDirectory() as tmp:
        cfg = load_config("paper", overrides=[f"zenoh.connect=[{endpoint}]", "labeler.name=bench",
                                              "labeler.backend=openai", f"labeler.base_url={url}",
                                              f"labeler.cache_path={tmp}/cache.sqlite",
                                              "run.follow_launcher=false"])
        stop = threading.Event()
        th = threading.Thread(target=labeler.main, args=(cfg, argparse.Namespace(), stop), daemon=True)
        th.start()
        client = Bus(zs, "bench", "potential_trainer")
        try:
            def queries(make):
                out = []
                for q in range(n_queries):
                    b = make(pairs(20, size, start=20 * q))
                    out.append(LabelRequest(run="bench", request_id=f"q{q}", task="button-press", goal=b.goal[0],
                                            images0=b.images0, images1=b.images1, truth0=b.truth0, truth1=b.truth1))
                return out

            reqs, distinct_reqs = queries(lambda b: b), queries(distinct)
            warm = LabelRequest(**{**reqs[0].__dict__, "request_id": "warm", "images0": reqs[0].images1,
                                   "images1": reqs[0].images0})
            for _ in range(100):
                if client.request(keys.labeler_queries("bench"), warm, LabelReply, 5.0) is not None:
                    break
                time.sleep(0.1)
            for label, asked in (("cold (every pair to the server)", reqs),
                                 ("repeat (every pair from the cache)", reqs),
                                 ("cold, every image distinct", distinct_reqs)):
                lat = []
                t0 = time.perf_counter()
                for r in asked:
                    t = time.perf_counter()
                    reply = client.request(keys.labeler_queries("bench"), r, LabelReply, 60.0)
                    lat.append(time.perf_counter() - t)
                    assert reply is not None and len(reply.labels) == 20
                wall = time.perf_counter() - t0
                line(label, 20 * n_queries, wall, lat)
                print(f"  {'':<44} {1e3 * statistics.mean(lat) / 20:8.2f} ms per pair (query latency / 20)")
        finally:
            stop.set()
            th.join(10)
            client.close()
            router.close()


def bench_transformers(n: int, size: int, max_tokens: int, batch: int) -> None:
    try:
        import torch

        from common.labeling.vlm.transformers_backend import TransformersBackend
        from testing.tiny_model import build_tiny_qwen3_vl
    except ImportError as e:
        print(f"transformers backend: skipped ({e}); pip install 'vlm-pbrs[transformers]'")
        return
    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as tmp:
        path, _ = build_tiny_qwen3_vl(Path(tmp))
        be = TransformersBackend(LabelerSettings(backend="transformers", model=str(path), device="cpu",
                                                 max_tokens=max_tokens, generate_batch=batch, cache_path=""))
        print(f"transformers backend, tiny random Qwen3-VL on the CPU (2 threads), {size} px, "
              f"{max_tokens} new tokens, generate batch {batch}:")
        lat: list[float] = []
        gen = be._generate

        def timed(qs, gen=gen):
            t = time.perf_counter()
            a = gen(qs)
            lat.append(time.perf_counter() - t)
            return a

        be._generate = timed
        be.label(pairs(batch, size, start=WARM))   # warm-up
        lat.clear()
        t0 = time.perf_counter()
        out = be.label(pairs(n, size))
        wall = time.perf_counter() - t0
        print(f"  {'processor + generate':<44} {n / wall:8.1f} labels/s   latency per batch of {batch}: mean "
              f"{1e3 * statistics.mean(lat):8.1f} ms  p95 {1e3 * pct(lat, 0.95):8.1f}  ({n} pairs, "
              f"{sum(not p for p in out.parsed)} no label)", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=64)
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--queries", type=int, default=5)
    ap.add_argument("--max-tokens", type=int, default=32)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--skip-transformers", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("labeler.vlm").setLevel(logging.ERROR)    # the tiny model's "no label" warnings
    bench_openai(args.pairs, args.size)
    bench_openai(args.pairs // 2, 300)
    bench_service(args.queries, args.size)
    if not args.skip_transformers:
        bench_transformers(args.pairs // 2, args.size, args.max_tokens, args.batch)
    print("not measured here: a real VLM's labels/s and accuracy (Qwen3-VL-8B, Ovis2-16B need a GPU)")


if __name__ == "__main__":
    main()
