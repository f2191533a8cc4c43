"""make show-labels: a run's label round as a contact sheet, each pair marked against the truth."""

import numpy as np
import pytest

from common.config import dump_config, load_config
from common.data.preferences import PreferenceDataset
from experiments.show_labels import main, sheet


def _run_with_a_round(tmp_path, same_state_tol=1e-3):
    dump_config(load_config("smoke", overrides=[f"labeler.same_state_tol={same_state_tol}"]), tmp_path / "run" / "config.yaml")
    d = PreferenceDataset(tmp_path / "run" / "preferences")
    img = np.zeros((4, 8, 8, 3), np.uint8)
    t_near, t_far = [0.1, 0.1], [0.9, 0.1]          # obj_to_goal, grip_to_obj: image 1 better when near
    d.add(img, img + 50, np.array([0, 1, 1, -1], np.int8), np.array([t_near, t_near, t_far, t_near], np.float32),
          np.array([t_far, t_far, t_near, t_far], np.float32), ["the answer is 0", "the answer is 1", "…", "?"],
          [True, True, True, False])
    return tmp_path / "run"


def test_the_sheet_marks_each_label_against_the_truth(tmp_path, capsys):
    run = _run_with_a_round(tmp_path)
    out = sheet(run)
    assert out == run / "labels-round-0.png" and out.stat().st_size > 1000
    # pair 0 right (image 1), pair 1 wrong (truth image 1), pair 2 right (image 2), pair 3 no label
    assert "4 of 4 pairs, 2 right" in capsys.readouterr().out


def test_a_run_without_rounds_or_a_wrong_round_says_so(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="no label rounds"):
        sheet(tmp_path / "empty")
    run = _run_with_a_round(tmp_path)
    with pytest.raises(SystemExit, match="rounds 0 … 0"):
        sheet(run, 3)
    assert main([str(tmp_path / "nowhere")]) == 2


@pytest.mark.slow
def test_the_sheet_judges_with_the_runs_same_state_tol(tmp_path, capsys):
    """Under the run's labeler.same_state_tol = 1 every pair's obj_to_goal (0.1 against 0.9) is "the same" and the
    gripper distances are equal: the truth is "no preference" for every pair, so no label is right — the verdict
    labels/truth_agreement would give, not the default tolerance's."""
    run = _run_with_a_round(tmp_path, same_state_tol=1.0)
    sheet(run)
    assert "4 of 4 pairs, 0 right" in capsys.readouterr().out
    (run / "config.yaml").unlink()
    with pytest.raises(SystemExit, match="no config.yaml"):
        sheet(run)
