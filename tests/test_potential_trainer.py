"""The trainer's image reservoir 𝓘 and its persisted preference dataset 𝓓."""

import numpy as np

from common.data.preferences import PreferenceDataset, Reservoir


def test_reservoir_is_uniform_over_everything_seen():
    # 20 slots, 200 images with ids 0..199 offered in order, many seeds: each id kept w.p. 20/200
    counts = np.zeros(200)
    trials = 400
    for seed in range(trials):
        r = Reservoir(20, (1, 1, 3), seed)
        ids = np.arange(200)
        r.offer(ids.reshape(-1, 1, 1, 1).repeat(3, -1).astype(np.uint8), np.stack([ids, ids], 1).astype(np.float32))
        counts[r.truth[:, 0].astype(int)] += 1
    # expected 40 per id; binomial sd = sqrt(400·0.1·0.9) = 6: early and late halves must both be near 40
    assert abs(counts[:100].mean() - 40) < 3 and abs(counts[100:].mean() - 40) < 3
    assert r.size == 20 and r.seen == 200


def test_reservoir_pairs_are_distinct_slots():
    r = Reservoir(10, (1, 1, 3), 0)
    r.offer(np.zeros((10, 1, 1, 3), np.uint8), np.zeros((10, 2), np.float32))
    i, j = r.sample_pairs(1000)
    assert (i != j).all() and i.max() < 10 and j.max() < 10


def test_dataset_survives_a_restart_with_every_label(tmp_path):
    d = PreferenceDataset(tmp_path)
    img = np.zeros((3, 2, 2, 3), np.uint8)
    t = np.zeros((3, 2), np.float32)
    d.add(img, img + 1, np.array([0, 1, -1], np.int8), t, t, ["a", "b", "c"], [True, True, False])
    d.add(img + 2, img + 3, np.array([1, 1, 0], np.int8), t, t, [], [])
    assert d.count == 6
    again = PreferenceDataset(tmp_path)
    assert again.count == 6 and again.rounds == 2
    i0, i1, y = again.arrays()
    assert y.tolist() == [0, 1, -1, 1, 1, 0]
    assert int(i1[3, 0, 0, 0]) == 3
    with np.load(tmp_path / "round-000000.npz") as f:
        assert f["answers"].tolist() == ["a", "b", "c"] and f["parsed"].tolist() == [True, True, False]
    again.add(img, img, np.array([0, 0, 0], np.int8), t, t, [], [])   # new round after the restart
    assert sorted(p.name for p in tmp_path.glob("round-*.npz"))[-1] == "round-000002.npz"
