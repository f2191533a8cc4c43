"""Order-debiased querying (``labeler.order=both``): each pair asked in both orders, its label kept
only when the two answers name the same image."""

import math

import numpy as np
import pytest

from common.config import LabelerSettings
from common.cores.labeler import LabelerCore, both_orders, mirrored
from common.labeling import make_backend
from common.labeling.oracle import NO_PREFERENCE, preference, truth_mapping
from common.protocol.messages import LabelRequest, decode, encode


def _request(truth0, truth1, order, run="r"):
    m = len(truth0)
    img = np.zeros((m, 2, 2, 3), np.uint8)
    img1 = img.copy()
    img1[:, 0, 0, 0] = 1                       # the two sides differ, so a reversed pair is a different pair
    return LabelRequest(run=run, request_id=f"{run}-{order}", task="button-press", goal="Press the button.",
                        images0=img, images1=img1, truth0=np.asarray(truth0, np.float32),
                        truth1=np.asarray(truth1, np.float32), order=order)


def _balanced(n, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 1, (n, 1))
    b = a + rng.uniform(0.05, 0.5, (n, 1)) * rng.choice([-1, 1], (n, 1))
    grip = np.full((n, 1), 0.1)
    t0, t1 = np.hstack([a, grip]), np.hstack([b, grip])
    return np.vstack([t0, t1]), np.vstack([t1, t0])       # both orders: truth 0 and 1 equally often


def test_the_two_answers_combine_by_agreement():
    assert [mirrored(y) for y in (0, 1, -1)] == [1, 0, -1]
    forward = ([1, 0, 1, -1, 0], [True] * 5, ["a", "b", "c", "d", "e"])
    reverse = ([0, 1, 1, -1, 0], [True, True, True, True, False], ["A", "B", "C", "D", "E"])
    ys, parsed, answers, contradictions = both_orders(forward, reverse)
    # pair 0: "image 2" then (reversed) "image 1": the same image both times → kept; pair 1 likewise;
    # pair 2: "image 2" both times — the position, not the picture: contradicts → −1; pair 3: −1 both;
    # pair 4: the reversed answer held no label → no label
    assert ys == [1, 0, NO_PREFERENCE, NO_PREFERENCE, NO_PREFERENCE]
    assert parsed == [True, True, True, True, False] and contradictions == 1
    assert answers[2] == "c\n[the same pair reversed] C"


@pytest.mark.slow
def test_both_orders_remove_an_80_percent_second_image_bias():
    """An oracle answering "image 2" 80 % of the time regardless. Single order: 80 % "image 2", accuracy
    0.6. Both orders: what is kept is balanced and right (a biased answer can only agree with an honest
    one that names the same image), at a yield of P(agree) = 0.2·0.2 + 2·0.8·0.2·0.5 = 0.2 labels per pair,
    0.1 per VLM call; 80 % of the pairs contradict."""
    truth0, truth1 = _balanced(5000)
    n = len(truth0)
    truth = np.array([preference(truth_mapping(a), truth_mapping(b)) for a, b in zip(truth0, truth1)])
    core = LabelerCore(make_backend(LabelerSettings(order_bias=0.8, seed=3)))
    single = np.array(core.answer([_request(truth0, truth1, "single", "s")], [0.0])[0].labels)
    both = np.array(core.answer([_request(truth0, truth1, "both", "b")], [0.0])[0].labels)
    se = lambda p, k: 4.5 * math.sqrt(p * (1 - p) / k)      # noqa: E731 — 4.5 binomial SE
    assert abs((single == 1).mean() - 0.9) <= se(0.9, n)     # 0.8 + 0.2 · ½
    assert abs((single == truth).mean() - 0.6) <= se(0.6, n)
    kept = both != NO_PREFERENCE
    assert abs(kept.mean() - 0.2) <= se(0.2, n)
    assert (both[kept] == truth[kept]).all()                  # every kept label is right
    assert abs((both[kept] == 1).mean() - 0.5) <= se(0.5, kept.sum())   # and the bias is gone
    single_stats = core.report(set(), 0, 1.0)["s"][1]
    both_stats = core.report(set(), 0, 1.0)["b"][1]
    assert both_stats["labeler/calls"] == 2 * n and single_stats["labeler/calls"] == n
    assert abs(both_stats["labeler/order_disagreement_fraction"] - 0.8) <= se(0.8, n)
    assert abs(both_stats["labeler/usable_per_call"] - 0.1) <= se(0.1, 2 * n)
    assert single_stats["labeler/usable_per_call"] == 1.0 and "labeler/order_disagreement_fraction" not in single_stats
    assert both_stats["labeler/truth_agreement"] == 1.0


def test_a_request_and_a_single_order_request_share_one_backend_call():
    calls = []

    class Spy:
        name, uses_truth = "spy", True

        def label(self, batch):
            from common.labeling.backend import Labels
            calls.append(len(batch.goal))
            return Labels([1] * len(batch.goal))       # "image 2", always

    core = LabelerCore(Spy())
    truth0, truth1 = _balanced(3)
    a, b = core.answer([_request(truth0, truth1, "both", "x"), _request(truth0, truth1, "single", "y")], [0.0, 0.0])
    assert calls == [6 * 2 + 6]                        # one call: 6 pairs twice, 6 once
    assert a.labels == [NO_PREFERENCE] * 6             # always "image 2": it contradicts itself on every pair
    assert b.labels == [1] * 6


def test_the_order_travels_in_the_request_and_a_bad_one_is_rejected():
    truth0, truth1 = _balanced(2)
    assert decode(encode(_request(truth0, truth1, "both")), LabelRequest).order == "both"
    with pytest.raises(ValueError):
        _request(truth0, truth1, "twice")
