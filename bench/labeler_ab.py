"""The labeler's throughput at another revision beside this checkout's, side by side, alternating.

    python bench/labeler_ab.py --before REV [--rounds 4] [--pairs 64] [--size 84] [--queries 5]

``bench/labeler.py`` prints this checkout's figures; its figures from an older report are not
comparable with them — the machine drifts by 10–30 % from minute to minute, and that bench's images
changed (uniform noise until real renders replaced it). This runs both revisions on the same
images against one stub server, each measurement in a fresh process, the two sides alternating
in every round (and which goes first alternating between rounds), and prints the medians and
their ratio. ``REV`` is checked out into a temporary git worktree, removed at the end.

Cases, as ``bench/labeler.py`` has them (84 px real renders of button-press, pairs drawn from 24
frames, so a batch holds each frame several times; "distinct": one pixel changed in every image, so
that no two images of a batch are equal, as in pairs from a large replay):

  * ``openai cC``: the backend alone, a batch of ``--pairs`` pairs at concurrency C (1, 4, and 8,
    the labeler's default) — labels/s, the best of 3 batches;
  * ``service``: the labeler service over Zenoh with its cache (cold: every pair to the server),
    ``--queries`` queries of M = 20 pairs at the configured concurrency (8) — labels/s.

A revision needs the labeler's core/shell split (``services.labeler.main(cfg, args, stop)``) and the
openai backend; older ones fail with the error, and the table says so. Revisions from before ``common/``
was split into domain packages are read too: each side imports a module by its path today or, failing
that, by its flat path then (``_module``).
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CASES = [(kind, conc, distinct) for kind, conc in (("openai", 1), ("openai", 4), ("openai", 8), ("service", 8))
         for distinct in (False, True)]


def case_name(kind: str, conc: int, distinct: bool) -> str:
    return (f"openai c{conc}" if kind == "openai" else "service cold") + (", distinct" if distinct else "")


# ---------------------------------------------------------------- one side, in its own process

def pair_batch(PairBatch, frames: np.ndarray, start: int, n: int, distinct: bool):
    """Pairs ``start`` … ``start + n`` of one fixed shuffle of every ordered pair of frames (disjoint ranges
    share no pair, so a cold cache cannot answer); ``distinct``: one pixel of every image changed."""
    k = len(frames)
    order = np.random.default_rng(0).permutation([(i, j) for i in range(k) for j in range(k) if i != j])
    i, j = order[start:start + n, 0], order[start:start + n, 1]
    images0, images1 = frames[i].copy(), frames[j].copy()
    if distinct:
        for images, side in ((images0, 0), (images1, 1)):
            for q in range(n):
                v = 2 * (start + q) + side
                images[q, 0, 0] = (v & 255, v >> 8 & 255, 7)
    return PairBatch(goal=["Press a button."] * n, images0=images0, images1=images1,
                     truth0=np.zeros((n, 2), np.float32), truth1=np.zeros((n, 2), np.float32),
                     task=["button-press"] * n, run=["bench"] * n)


def _module(*paths: str):
    """The first of ``paths`` this tree has (a module's path today, then its path before the packages)."""
    import importlib

    for path in paths:
        try:
            return importlib.import_module(path)
        except ModuleNotFoundError as e:
            if not path.startswith(e.name or "\0"):        # a module the found one imports is missing: say so
                raise
    raise ModuleNotFoundError(f"none of {', '.join(paths)} in this tree")


def side(args: argparse.Namespace) -> float:
    """labels/s of one case, with the modules of the tree ``args.side``."""
    sys.path.insert(0, args.side)
    from common.config import LabelerSettings

    PairBatch = _module("common.labeling.backend", "common.labeling").PairBatch

    frames = np.load(args.frames)
    if args.kind == "openai":
        OpenAIBackend = _module("common.labeling.vlm.openai_backend", "common.vlm.openai_backend").OpenAIBackend

        be = OpenAIBackend(LabelerSettings(backend="openai", base_url=args.url, concurrency=args.conc, cache_path=""))
        try:
            be.label(pair_batch(PairBatch, frames, 500, 4, args.distinct))      # warm-up, from past every range
            best = 0.0
            for r in range(3):
                b = pair_batch(PairBatch, frames, r * args.pairs, args.pairs, args.distinct)
                t = time.perf_counter()
                out = be.label(b)
                best = max(best, args.pairs / (time.perf_counter() - t))
                if not all(out.parsed):
                    raise RuntimeError(f"{sum(not p for p in out.parsed)} of {args.pairs} pairs without a label")
            return best
        finally:
            be.close()
    return service(args, frames, LabelerSettings, PairBatch)


def service(args, frames, LabelerSettings, PairBatch) -> float:
    import zenoh

    from common.config import ZenohSettings, load_config
    from services import labeler

    transport = _module("common.bus.transport", "common.transport")
    Bus, zenoh_config = transport.Bus, transport.zenoh_config
    keys = _module("common.protocol.keys", "common.keys")
    messages = _module("common.protocol.messages", "common.messages")
    LabelReply, LabelRequest = messages.LabelReply, messages.LabelRequest
    free_port = getattr(_module("common.runtime"), "free_port", None) or _module("experiments.cell").free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    zs = ZenohSettings(connect=[endpoint], router_listen=[endpoint])
    router = zenoh.open(zenoh_config(zs, mode="router", listen=[endpoint]))
    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_config("paper", overrides=[f"zenoh.connect=[{endpoint}]", "labeler.name=bench",
                                              "labeler.backend=openai", f"labeler.base_url={args.url}",
                                              f"labeler.concurrency={args.conc}",
                                              f"labeler.cache_path={tmp}/cache.sqlite", "run.follow_launcher=false"])
        stop = threading.Event()
        th = threading.Thread(target=labeler.main, args=(cfg, argparse.Namespace(), stop), daemon=True)
        th.start()
        client = Bus(zs, "bench", "potential_trainer")
        try:
            def request(b, rid):
                return LabelRequest(run="bench", request_id=rid, task="button-press", goal=b.goal[0],
                                    images0=b.images0, images1=b.images1, truth0=b.truth0, truth1=b.truth1)

            warm = request(pair_batch(PairBatch, frames, 500, 4, args.distinct), "warm")
            for _ in range(100):
                if client.request(keys.labeler_queries("bench"), warm, LabelReply, 5.0) is not None:
                    break
                time.sleep(0.1)
            reqs = [request(pair_batch(PairBatch, frames, 20 * q, 20, args.distinct), f"q{q}")
                    for q in range(args.queries)]
            t = time.perf_counter()
            for r in reqs:
                reply = client.request(keys.labeler_queries("bench"), r, LabelReply, 60.0)
                if reply is None or len(reply.labels) != 20:
                    raise RuntimeError(f"query {r.request_id}: no reply")
            return 20 * len(reqs) / (time.perf_counter() - t)
        finally:
            stop.set()
            th.join(10)
            client.close()
            router.close()


# ---------------------------------------------------------------- both sides

@contextlib.contextmanager
def worktree(rev: str):
    tmp = Path(tempfile.mkdtemp(prefix="labeler-ab-"))
    path = tmp / "tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet", str(path), rev], check=True)
    try:
        yield path
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], check=False)
        with contextlib.suppress(OSError):
            tmp.rmdir()


def run_side(tree: Path, url: str, frames: Path, case: tuple[str, int, bool], args) -> float | str:
    kind, conc, distinct = case
    cmd = [sys.executable, str(Path(__file__).resolve()), "--side", str(tree), "--url", url, "--frames", str(frames),
           "--kind", kind, "--conc", str(conc), "--pairs", str(args.pairs), "--queries", str(args.queries)]
    if distinct:
        cmd.append("--distinct")
    p = subprocess.run(cmd, cwd=tree, capture_output=True, text=True, timeout=300)
    if p.returncode:
        return (p.stderr.strip().splitlines() or [f"exit {p.returncode}"])[-1][:160]
    return float(p.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", help="the revision to compare this checkout with (e.g. a commit, a tag, HEAD~3)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--pairs", type=int, default=64)
    ap.add_argument("--queries", type=int, default=5)
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--side", help=argparse.SUPPRESS)        # one measurement, in the tree given
    ap.add_argument("--url", help=argparse.SUPPRESS)
    ap.add_argument("--frames", help=argparse.SUPPRESS)
    ap.add_argument("--kind", help=argparse.SUPPRESS)
    ap.add_argument("--conc", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--distinct", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.side:
        print(side(args))
        return
    if not args.before:
        ap.error("--before REV is required")
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "bench"))
    from labeler import frames, stub_server_process

    rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", args.before], check=True,
                         capture_output=True, text=True).stdout.strip()
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], check=True,
                          capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    now = f"{head}{' + uncommitted changes' if dirty else ''}"
    print(f"labeler, before = {args.before} ({rev}), after = this checkout ({now}); {args.size} px, "
          f"{args.rounds} rounds, each side alternating; labels/s:", flush=True)
    results: dict[tuple, dict[str, list]] = {c: {"before": [], "after": []} for c in CASES}
    with worktree(args.before) as tree, tempfile.TemporaryDirectory() as tmp, stub_server_process() as url:
        frames_path = Path(tmp) / "frames.npy"
        np.save(frames_path, frames(args.size))
        for r in range(args.rounds):
            for case in CASES:
                order = (("before", tree), ("after", ROOT)) if r % 2 == 0 else (("after", ROOT), ("before", tree))
                for label, path in order:
                    results[case][label].append(run_side(path, url, frames_path, case, args))
            print(f"  round {r + 1} of {args.rounds} done", flush=True)
    print(f"  {'case':<28} {'before':>8} {'after':>8} {'after/before':>13}   all before | all after")
    failed = 0
    for case in CASES:
        got = results[case]
        errors = [x for side_ in got.values() for x in side_ if isinstance(x, str)]
        if errors:
            failed += 1
            print(f"  {case_name(*case):<28} failed: {errors[0]}")
            continue
        b, a = statistics.median(got["before"]), statistics.median(got["after"])
        print(f"  {case_name(*case):<28} {b:8.1f} {a:8.1f} {a / b:13.3f}   "
              f"{' '.join(f'{x:.0f}' for x in got['before'])} | {' '.join(f'{x:.0f}' for x in got['after'])}")
    if failed:
        sys.exit(f"{failed} of {len(CASES)} cases failed")


if __name__ == "__main__":
    main()
