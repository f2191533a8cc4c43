"""The simulated VLM calibrated to label statistics (common.labeling.oracle.noise_from_stats, the paper's
Table 1 as ``labeler.profile=table1``): its labels reproduce the statistics they were derived from."""

import math

import numpy as np
import pytest

from common.config import ConfigError, load_config
from common.labeling import make_backend
from common.labeling.backend import PairBatch
from common.labeling.oracle import (
    NO_PREFERENCE,
    TABLE1,
    Oracle,
    OracleNoise,
    noise_from_stats,
    preference,
    table1_noise,
)

N_UNORDERED = 10_000       # 20,000 ordered pairs per task: both orders of each


def T(obj, grip):
    return {"obj_to_goal": obj, "grip_to_obj": grip}


def _balanced_pairs(n, seed=0):
    """Both orders of ``n`` pairs of distinct states: the truth is 0 for exactly half, 1 for the other
    half — the order balance of the paper's protocol (every ordered pair of its image set)."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0.0, 1.0, n)
    b = a + rng.uniform(0.01, 0.5, n) * rng.choice([-1, 1], n)
    pairs = [(T(x, 0.1), T(y, 0.1)) for x, y in zip(a, b)]
    pairs += [(q, p) for p, q in pairs]
    truth = np.array([preference(*p) for p in pairs])
    assert (truth == 0).sum() == (truth == 1).sum() == n
    return pairs, truth


def _stats(labels, truth):
    """The paper's Table 1 columns, as fractions: image 1, image 2, no preference, accuracy excl. no pref."""
    labels = np.asarray(labels)
    answered = labels != NO_PREFERENCE
    return ((labels == 0).mean(), (labels == 1).mean(), (~answered).mean(),
            (labels[answered] == truth[answered]).mean())


def _sigma(p, n):
    return math.sqrt(max(p * (1 - p), 1e-12) / n)


@pytest.mark.slow
@pytest.mark.parametrize("task", list(TABLE1))
def test_the_table1_profile_reproduces_each_column_of_the_papers_table(task):
    pairs, truth = _balanced_pairs(N_UNORDERED)
    n = len(pairs)
    p1, p2, pn, acc = _stats(Oracle(table1_noise(task), seed=3).label_batch(pairs), truth)
    c1, c2, cn, cacc = TABLE1[task]
    total = c1 + c2 + cn
    # 4.5 binomial standard errors (a chance failure < 1e-5 per number; 28 numbers): the fractions over
    # n labels, the accuracy over the answered ones. Seeded, so the outcome is fixed anyway.
    for got, want, over in ((p1, c1 / total, n), (p2, c2 / total, n), (pn, cn / total, n),
                            (acc, cacc, n * (1 - cn / total))):
        assert abs(got - want) <= 4.5 * _sigma(want, over), (task, got, want)


def test_noise_from_stats_inverts_the_label_model():
    """Derive noise from the statistics a known noise makes: the same noise comes back."""
    for noise in (OracleNoise(accuracy=0.7, order_bias=0.5, no_preference_rate=0.05),
                  OracleNoise(accuracy=0.9, first_image_bias=0.2, no_preference_rate=0.1),
                  OracleNoise(accuracy=0.3)):
        h = 1 - noise.no_preference_rate - noise.order_bias - noise.first_image_bias
        p1, p2 = noise.first_image_bias + h / 2, noise.order_bias + h / 2
        acc = ((noise.order_bias + noise.first_image_bias) / 2 + h * noise.accuracy) / (1 - noise.no_preference_rate)
        back = noise_from_stats(p1, p2, noise.no_preference_rate, acc)
        for field in ("accuracy", "order_bias", "first_image_bias", "no_preference_rate"):
            assert getattr(back, field) == pytest.approx(getattr(noise, field), abs=1e-12), (noise, back)


@pytest.mark.parametrize("stats, match", [
    ((100, 0, 0, 0.9), "explained by bias alone"),
    ((8000, 2000, 0, 0.05), "no accuracy a in"),      # 60 % bias toward image 1 is right ≥ 30 % of the time
    ((-1, 5, 5, 0.5), "counts >= 0"),
    ((1, 1, 0, 1.5), "accuracy in"),
])
def test_statistics_no_noise_explains_are_refused(stats, match):
    with pytest.raises(ValueError, match=match):
        noise_from_stats(*stats)


def test_first_image_bias_answers_image_one_regardless():
    pairs = [(T(0.9, 0.1), T(0.1, 0.1))] * 20_000          # the truth is always image 2
    labels = np.array(Oracle(OracleNoise(first_image_bias=0.3), seed=1).label_batch(pairs))
    assert abs((labels == 0).mean() - 0.3) <= 5 * _sigma(0.3, len(pairs))


def test_the_oracle_backend_gives_each_task_its_own_calibrated_noise():
    cfg = load_config("smoke", overrides=["labeler.profile=table1"])
    backend = make_backend(cfg.labeler)
    pairs, truth = _balanced_pairs(2000, seed=5)
    n = len(pairs)
    tasks = ["button-press", "microwave"] * (n // 2)   # one batch, two tasks interleaved (a shared labeler)
    batch = PairBatch(goal=["g"] * n, images0=np.zeros((n, 1, 1, 3), np.uint8), images1=np.zeros((n, 1, 1, 3), np.uint8),
                      truth0=np.array([[p[0]["obj_to_goal"], p[0]["grip_to_obj"]] for p in pairs], np.float32),
                      truth1=np.array([[p[1]["obj_to_goal"], p[1]["grip_to_obj"]] for p in pairs], np.float32),
                      task=tasks, run=["r"] * n)
    labels = np.array(backend.label(batch).labels)
    bp, mw = np.array(tasks) == "button-press", np.array(tasks) == "microwave"
    assert (labels[bp] == 1).mean() > 0.75         # Ovis2's "image 2" (Table 1: 81 %)
    assert (labels[mw] == 0).mean() > 0.5          # Qwen3-VL's lean to image 1 on microwave (54 %)
    assert (labels[mw] == NO_PREFERENCE).mean() > 0.03 and (labels[bp] == NO_PREFERENCE).sum() == 0
    again = make_backend(cfg.labeler).label(batch).labels
    assert list(labels) == again                   # seeded: the same labels from a fresh labeler


@pytest.mark.parametrize("overrides, match", [
    (["labeler.profile=table1", "labeler.accuracy=0.7"], "do not set labeler.accuracy too"),
    (["labeler.profile=table1", "labeler.stats=[1,2,0,0.6]"], "both set"),
    (["labeler.stats=[1,2,3]"], "got 3 numbers"),
    (["labeler.profile=table1", "labeler.backend=openai", "labeler.base_url=http://vlm:8000/v1"], "calibrates the oracle backend"),
    (["labeler.profile=tabel1"], "profile"),
])
def test_a_wrong_calibration_is_a_config_error(overrides, match):
    with pytest.raises(ConfigError, match=match):
        load_config("smoke", overrides=overrides)


def test_stats_from_a_label_study_configure_the_oracle():
    cfg = load_config("smoke", overrides=["labeler.stats=[1906,8094,0,0.594]"])
    backend = make_backend(cfg.labeler)
    assert backend._oracle("button-press").noise == table1_noise("button-press")


def test_every_service_reads_a_calibrated_runs_config_back(tmp_path):
    """The launcher writes the whole resolved config; each service loads it. The noise fields are in it
    at their defaults — a check on the fields *set* refused every service of a labeler.profile run."""
    from common.config import dump_config

    for overrides in (["labeler.profile=table1"], ["labeler.stats=[1906,8094,0,0.594]", "labeler.order=both"]):
        path = tmp_path / "config.yaml"
        dump_config(load_config("smoke", overrides=overrides), path)
        again = load_config("paper", files=[path])
        assert again.labeler.profile == load_config("smoke", overrides=overrides).labeler.profile
