"""Label round trip over Zenoh with the oracle: ms per pair, M pairs per query.

    python bench/oracle_roundtrip.py [--pairs 20] [--size 84] [--queries 200]

The labeler service runs as its own process behind a router on loopback, exactly as in a run;
this process plays the potential trainer (LabelRequest → LabelReply). Also prints the bare
in-process oracle cost per pair, side by side, so the transport's share is visible.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from common.bus.transport import Bus, zenoh_config  # noqa: E402
from common.config import dump_config, load_config  # noqa: E402
from common.labeling import make_backend  # noqa: E402
from common.labeling.backend import PairBatch  # noqa: E402
from common.protocol import keys  # noqa: E402
from common.protocol.messages import LabelReply, LabelRequest  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--port", type=int, default=17631)
    a = ap.parse_args()
    endpoint = f"tcp/127.0.0.1:{a.port}"
    cfg = load_config("cpu", overrides=[f"zenoh.connect=[{endpoint}]", "labeler.name=bench", "run.follow_launcher=false"])
    router = zenoh.open(zenoh_config(cfg.zenoh, mode="router", listen=[endpoint]))
    rng = np.random.default_rng(0)
    m, s = a.pairs, a.size
    req = LabelRequest(run="bench", request_id="b", task="button-press", goal="Press a button.",
                       images0=rng.integers(0, 256, (m, s, s, 3), dtype=np.uint8),
                       images1=rng.integers(0, 256, (m, s, s, 3), dtype=np.uint8),
                       truth0=rng.random((m, 2)).astype(np.float32), truth1=rng.random((m, 2)).astype(np.float32))
    backend = make_backend(cfg.labeler)
    batch = PairBatch(goal=[req.goal] * m, images0=req.images0, images1=req.images1, truth0=req.truth0,
                      truth1=req.truth1)
    t0 = time.perf_counter()
    for _ in range(a.queries):
        backend.label(batch)
    bare = (time.perf_counter() - t0) / (a.queries * m)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "config.yaml"
        dump_config(cfg, path)
        proc = subprocess.Popen([sys.executable, "-m", "services.labeler", "--profile", "paper", "--config", str(path)],
                                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                env=dict(os.environ))
        bus = Bus(cfg.zenoh, "bench", "potential_trainer")
        try:
            key = keys.labeler_queries("bench")
            while bus.request(key, req, LabelReply, 1.0) is None:
                time.sleep(0.2)
            times = []
            for _ in range(a.queries):
                t0 = time.perf_counter()
                reply = bus.request(key, req, LabelReply, 5.0)
                times.append(time.perf_counter() - t0)
                assert reply is not None and len(reply.labels) == m
        finally:
            bus.close()
            proc.terminate()
            proc.wait(10)
    router.close()
    t = np.array(times)
    print(f"{a.queries} queries of M={m} pairs at {s}px ({2 * m * s * s * 3 / 1e6:.2f} MB of images each)")
    print(f"round trip per query : median {np.median(t) * 1e3:7.2f} ms, p95 {np.percentile(t, 95) * 1e3:7.2f} ms")
    print(f"per pair over Zenoh  : {np.median(t) / m * 1e3:7.3f} ms   (target ≤ 2 ms)")
    print(f"per pair, bare oracle: {bare * 1e3:7.3f} ms   ratio zenoh/bare {np.median(t) / m / bare:6.1f}")


if __name__ == "__main__":
    main()
