"""experiments.pair_fit on a hand-made run folder: the kinds of pair and r_ψ's accuracy on each are known."""

import numpy as np
import torch

from common.config import dump_config, load_config
from common.cores.learner import preference_model
from common.data.preferences import PreferenceDataset
from experiments.pair_fit import by_gap, main, pair_fit, pair_kinds


def test_pair_kinds_split_on_the_objects_distance_from_its_median():
    t0 = np.array([[0.5, 0.1], [0.2, 0.0], [0.5, 0.3], [0.1, 0.0], [0.5, 0.4], [0.505, 0.0]], np.float32)
    t1 = np.array([[0.5, 0.2], [0.5, 0.0], [0.3, 0.1], [0.2, 0.0], [0.5, 0.1], [0.5, 0.2]], np.float32)
    k = pair_kinds(t0, t1, 0.01)                 # the median obj_to_goal is 0.5; 0.505 is within 0.01 of it
    assert k["neither"].tolist() == [True, False, False, False, True, True]
    assert k["one moved"].tolist() == [False, True, True, False, False, False]
    assert k["both moved"].tolist() == [False, False, False, True, False, False]


def test_the_neither_labels_by_quarter_of_the_grippers_gap():
    """Eight pairs with gaps 0.01 … 0.08, right only on the four largest: the lower two quarters 0, the upper
    two 1; a pair outside the mask counts nowhere."""
    gap = np.array([0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.5])
    right = np.array([0, 0, 0, 0, 1, 1, 1, 1, 0], bool)
    mask = np.array([True] * 8 + [False])
    bins = by_gap(gap, right, mask)
    assert [b["labels"] for b in bins] == [2, 2, 2, 2]
    assert [b["accuracy"] for b in bins] == [0.0, 0.0, 1.0, 1.0]
    assert bins[0]["from"] == 0.01 and bins[-1]["to"] == 0.08
    assert by_gap(gap, right, np.zeros(9, bool)) == []


def test_the_accuracy_of_the_runs_last_r_psi_on_each_kind_of_its_labels(tmp_path, capsys):
    """Labels made to agree with the saved r_ψ on every pair with both frames moved and to disagree on every
    pair with one moved: accuracy 1 and 0; the CLI prints both and the counts, ties (y = −1) left out."""
    cfg = load_config("smoke", overrides=[f"run.runs_dir={tmp_path}", "run.name=fit", "run.method=vlm-pbrs"])
    run = cfg.files                               # RunDir of runs_dir/name
    dump_config(cfg, run.config)
    torch.manual_seed(0)
    model = preference_model(cfg)
    run.checkpoints.mkdir(parents=True)
    torch.save({"model": model.state_dict(), "version": 3}, run.potential_checkpoint)
    rng = np.random.default_rng(0)
    n, size = 24, cfg.env.image_size
    i0, i1 = (rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8) for _ in range(2))
    from common.algo.phi_quality import preference_scores

    s0, s1 = preference_scores(model, i0), preference_scores(model, i1)
    rest = np.full(n, 0.5, np.float32)
    t0 = np.stack([rest, np.zeros(n, np.float32)], 1)
    t1 = t0.copy()
    t0[:6, 0], t1[:6, 0] = 0.2, 0.3               # both moved: 6 pairs
    t1[6:10, 0] = 0.1                             # one moved: 4 pairs
    y = np.where(s1 > s0, 1, 0).astype(np.int8)
    y[6:10] = 1 - y[6:10]                         # one moved: every label against r_ψ
    y[20:] = -1                                   # ties: not decisive
    d = PreferenceDataset(run.preferences)
    d.add(i0[:12], i1[:12], y[:12], t0[:12], t1[:12], ["1"] * 12, [True] * 12)
    d.add(i0[12:], i1[12:], y[12:], t0[12:], t1[12:], ["1"] * 12, [True] * 12)
    out = pair_fit(run.root)
    assert out["version"] == 3 and out["labels"] == 20
    k = out["kinds"]
    assert (k["both moved"]["labels"], k["both moved"]["accuracy"]) == (6, 1.0)
    assert (k["one moved"]["labels"], k["one moved"]["accuracy"]) == (4, 0.0)
    assert (k["neither"]["labels"], k["neither"]["accuracy"]) == (10, 1.0)
    assert main([str(run.root)]) == 0
    printed = capsys.readouterr().out
    assert "r_ψ v3 on its 20 decisive labels" in printed and "both moved      6 labels" in printed
    assert main([str(tmp_path / "nothing")]) == 2


def test_the_tools_that_read_a_run_refuse_a_folder_that_is_not_one(tmp_path, capsys):
    from experiments import evaluate

    for tool in (main, evaluate.main):
        assert tool([str(tmp_path)]) == 2
        assert f"{tmp_path} has no config.yaml: not a run's folder" in capsys.readouterr().err
