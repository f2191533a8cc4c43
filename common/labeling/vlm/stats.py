"""Labeler metrics per run: throughput, latency, parse failures, label distribution, order bias.

Published by the labeler every ``run.report_every_s`` on ``pbrs/<run>/metrics/labeler`` of
each run it served, at the env step of that run's latest query (``LabelRequest.env_step``; 0 before
the first), so they land in that run's ``metrics.csv`` and TensorBoard on the run's own clock:

| metric | what |
|---|---|
| ``labeler/served`` | pairs answered for this run (cumulative) |
| ``labeler/labels_per_s`` | pairs answered for this run per second, over the last window |
| ``labeler/latency_mean_s``, ``_p95_s``, ``_max_s`` | query arrival → reply, over the last window |
| ``labeler/backend_pairs_per_s`` | pairs the backend itself labelled per second of backend time (all runs) |
| ``labeler/parse_failures`` | answers that held no label (backend errors included), cumulative |
| ``labeler/backend_errors`` | pairs the backend could not answer at all, cumulative |
| ``labeler/cache_hits`` | pairs answered from the label cache, cumulative |
| ``labeler/image1_fraction``, ``image2_fraction``, ``no_preference_fraction``, ``no_label_fraction`` | label distribution over all served pairs (image 1 / image 2 / −1 / none) |
| ``labeler/order_bias`` (± ``_se``) | (n_image2 − n_image1) / (n_image1 + n_image2) over decisive labels: pairs are sampled uniformly, so an unbiased labeler sits at 0; the paper's Ovis2 (≥ 80 % "image 2") would read ≥ 0.6 |
| ``labeler/calls`` | pairs the backend was asked for this run (cumulative): the label budget in VLM calls — twice the pairs served with ``labeler.order=both`` |
| ``labeler/usable_per_call`` | decisive (0/1) labels served per call: what a budget of calls buys |
| ``labeler/order_disagreement_fraction`` | with ``labeler.order=both``: pairs whose two orders got contradicting answers (served as no preference) |
| ``labeler/truth_agreement`` | among decisive labels of pairs whose privileged state has a preference, the fraction that agrees with it (the paper's label accuracy); computed by the labeler service, never shown to the VLM (the run's summary shows the trainer's own ``labels/truth_agreement``: common/cores/potential.py) |
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field


@dataclass
class RunStats:
    served: int = 0
    counts: Counter = field(default_factory=Counter)   # 0, 1, -1, "none"
    parse_failures: int = 0
    backend_errors: int = 0
    cache_hits: int = 0
    agree: int = 0
    agree_n: int = 0
    window_served: int = 0
    window_start: float = field(default_factory=time.monotonic)
    latencies: list[float] = field(default_factory=list)
    env_step: int = 0            # the run's env step of its latest query
    calls: int = 0               # pairs the backend was asked (both orders count twice)
    both_pairs: int = 0          # pairs asked in both orders
    disagreements: int = 0       # of those, the ones whose two answers contradict each other


class LabelerStats:
    def __init__(self):
        self.runs: dict[str, RunStats] = {}
        self.backend_pairs = 0
        self.backend_s = 0.0

    def backend_call(self, pairs: int, seconds: float) -> None:
        if pairs:
            self.backend_pairs += pairs
            self.backend_s += seconds

    def record(self, run: str, labels: list[int], parsed: list[bool], cached: list[bool], failed: list[bool],
               truth: list[int | None], latency_s: float, env_step: int = 0, calls: int | None = None,
               both_orders: int = 0, disagreements: int = 0) -> None:
        r = self.runs.setdefault(run, RunStats())
        r.env_step = max(r.env_step, env_step)
        n = len(labels)
        r.calls += n if calls is None else calls
        r.both_pairs += both_orders
        r.disagreements += disagreements
        r.served += n
        r.window_served += n
        r.latencies.append(latency_s)
        for i, y in enumerate(labels):
            ok = parsed[i] if parsed else True
            r.counts[y if ok else "none"] += 1
            r.parse_failures += not ok
            r.backend_errors += bool(failed[i]) if failed else 0
            r.cache_hits += bool(cached[i]) if cached else 0
            t = truth[i] if truth else None
            if ok and y in (0, 1) and t in (0, 1):
                r.agree_n += 1
                r.agree += int(y == t)

    def env_step(self, run: str) -> int:
        """The run's env step of its latest query (0 before any)."""
        r = self.runs.get(run)
        return r.env_step if r is not None else 0

    def snapshot(self, run: str, now: float | None = None) -> dict[str, float]:
        """This run's metrics; starts a new window for the rates and latencies."""
        now = time.monotonic() if now is None else now
        r = self.runs.setdefault(run, RunStats())
        total = max(1, r.served)
        n0, n1 = r.counts[0], r.counts[1]
        out = {
            "labeler/served": float(r.served),
            "labeler/labels_per_s": r.window_served / max(now - r.window_start, 1e-9),
            "labeler/parse_failures": float(r.parse_failures),
            "labeler/backend_errors": float(r.backend_errors),
            "labeler/cache_hits": float(r.cache_hits),
            "labeler/image1_fraction": n0 / total,
            "labeler/image2_fraction": n1 / total,
            "labeler/no_preference_fraction": r.counts[-1] / total,
            "labeler/no_label_fraction": r.counts["none"] / total,
            "labeler/calls": float(r.calls),
            "labeler/usable_per_call": (n0 + n1) / max(1, r.calls),
        }
        if r.both_pairs:
            out["labeler/order_disagreement_fraction"] = r.disagreements / r.both_pairs
        if n0 + n1:
            p = n1 / (n0 + n1)
            out["labeler/order_bias"] = 2 * p - 1
            out["labeler/order_bias_se"] = 2 * math.sqrt(p * (1 - p) / (n0 + n1))
        if r.agree_n:
            out["labeler/truth_agreement"] = r.agree / r.agree_n
        if r.latencies:
            lat = sorted(r.latencies)
            out["labeler/latency_mean_s"] = sum(lat) / len(lat)
            out["labeler/latency_p95_s"] = lat[min(len(lat) - 1, math.ceil(0.95 * len(lat)) - 1)]
            out["labeler/latency_max_s"] = lat[-1]
        if self.backend_s > 0:
            out["labeler/backend_pairs_per_s"] = self.backend_pairs / self.backend_s
        r.window_served, r.window_start, r.latencies = 0, now, []
        return out
