"""The label study (experiments/label_study.py): the paper's Table 1 protocol through the labeler
service — its statistics on hand-made answers, on a configured noisy oracle, and a killed study
that continues without asking a pair twice."""

import csv
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments.label_study import analyse, confusion, ground_truth, ordered_pairs
from tests.conftest import wait_for

ROOT = Path(__file__).resolve().parent.parent
ENV = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))


def test_statistics_of_hand_made_answers():
    pairs = np.array([(0, 1), (1, 0), (0, 0), (1, 2), (2, 1), (0, 2), (2, 0)])
    truth = np.array([0, 1, -1, 1, 0, 0, 1])
    labels = np.array([0, 1, 1, 1, 1, -1, 1])
    parsed = np.array([True, True, True, True, True, True, False])
    s = analyse(pairs, truth, labels, parsed)
    assert (s["total"], s["prefers_image_1"], s["prefers_image_2"], s["no_preference"], s["no_label"]) == (7, 1, 4, 1, 1)
    # answered 0/1: pairs 0, 1, 2, 3, 4 → right: 0, 1, 3 (pair 2 is an image with itself: answering is wrong)
    assert s["accuracy"] == pytest.approx(3 / 5)
    assert s["order_bias"] == pytest.approx((4 - 1) / 5)
    assert s["majority_baseline"] == pytest.approx(3 / 7)          # truth 0: 3, truth 1: 3 of 7 pairs
    # (0,1)/(1,0): 0 then 1 — the same image (image 1 of the first order) → agree;
    # (1,2)/(2,1): 1 and 1 — "image 2" both times → disagree; (0,2)/(2,0): not answered both ways
    assert s["order_agreement"] == 0.5 and s["order_pairs"] == 2
    # order=both on these answers: of the 3 pairs asked twice, (0,1) is kept (and right); 6 calls
    assert s["both_usable_per_call"] == pytest.approx(1 / 6) and s["both_accuracy"] == 1.0
    assert s["single_usable_per_call"] == pytest.approx(5 / 7)
    assert confusion(truth, labels, parsed) == [[1, 1, 1, 0], [0, 2, 0, 1], [0, 1, 0, 0]]


def test_every_ordered_pair_once():
    p = ordered_pairs(100)
    assert len(p) == 10_000 == len({tuple(x) for x in p}) and (p[:, 0] == p[:, 1]).sum() == 100


def _study(out, *extra, wait=True):
    cmd = [sys.executable, "-m", "experiments.label_study", "--task", "button-press", "--profile", "smoke",
           "--out", str(out), *extra]
    if not wait:
        return subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True)
    return subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=600)


def _stats(folder):
    with open(folder / "stats.csv", newline="") as f:
        return {r["statistic"]: float(r["value"]) for r in csv.DictReader(f)}


@pytest.mark.system
def test_a_noisy_oracle_study_measures_the_accuracy_and_order_bias_it_was_given(tmp_path):
    a, b = 0.8, 0.3
    proc = _study(tmp_path, f"labeler.accuracy={a}", f"labeler.order_bias={b}")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    s = _stats(tmp_path / "button-press")
    # expected counts from the truth of these 10,000 pairs: the rule on the study's own images
    truth = ground_truth(np.load(tmp_path / "button-press" / "images.npz")["truth"], ordered_pairs(), 1e-3)
    n0, n1, nn, N = (truth == 0).sum(), (truth == 1).sum(), (truth == -1).sum(), len(truth)
    assert n0 == n1 and nn >= 100 and s["total"] == N                # both orders; the i = j pairs
    expect = {"prefers_image_2": N * b + (1 - b) * (n1 * a + n0 * (1 - a)),
              "prefers_image_1": (1 - b) * (n0 * a + n1 * (1 - a)), "no_preference": (1 - b) * nn}
    for key, mean in expect.items():          # 4.5 binomial standard errors (a chance failure < 1e-5)
        p = mean / N
        assert abs(s[key] - mean) <= 4.5 * math.sqrt(N * p * (1 - p)), (key, s[key], mean)
    answered = N - expect["no_preference"]
    acc = (b * n1 + (1 - b) * (n0 + n1) * a) / answered
    assert abs(s["accuracy"] - acc) <= 4.5 * math.sqrt(acc * (1 - acc) / answered), (s["accuracy"], acc)
    assert s["majority_baseline"] == pytest.approx(n0 / N)
    assert (tmp_path / "button-press" / "disagreed.png").stat().st_size > 1000     # wrong answers, drawn
    table = (tmp_path / "table.md").read_text()
    assert "↳ paper" in table and "8,094" in table                  # the paper's row beneath ours


@pytest.mark.system
def test_a_killed_study_continues_without_asking_a_pair_twice(tmp_path):
    first = _study(tmp_path, "labeler.delay_s=0.1", "--batch", "100", wait=False)   # ~100 queries, each 0.1 s+
    answers = tmp_path / "button-press" / "answers.csv"
    lines = lambda: answers.read_text().count("\n") - 1 if answers.exists() else 0     # noqa: E731
    assert wait_for(lambda: lines() >= 2000, 300), first.communicate(timeout=30)[0][-3000:]
    os.killpg(first.pid, signal.SIGKILL)
    first.wait(30)
    time.sleep(0.5)
    before = lines()
    assert 2000 <= before < 10_000
    second = _study(tmp_path)
    assert second.returncode == 0, second.stdout[-2000:] + second.stderr[-2000:]
    assert f"{before:,} answered already, {10_000 - before:,} to ask" in second.stdout, second.stdout
    with open(answers, newline="") as f:
        rows = [(r["i"], r["j"]) for r in csv.DictReader(f)]
    assert len(rows) == len(set(rows)) == 10_000                    # every pair once: none asked twice
    assert _stats(tmp_path / "button-press")["accuracy"] == 1.0
