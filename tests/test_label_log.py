"""Each label round in TensorBoard (common/labeling/label_log.py): the pairs' image with a verdict bar per pair,
and the table of labels, truth and answers — read back from the event file."""

import numpy as np

from common.labeling.label_log import BAR, COLOURS, RoundLog, round_grid, round_table
from common.labeling.oracle import pair_truth
from common.protocol.messages import LabelReply, LabelRequest

NEAR, FAR = [0.1, 0.1], [0.9, 0.1]       # obj_to_goal, grip_to_obj


def _round():
    img0 = np.full((4, 6, 6, 3), 10, np.uint8)
    img1 = np.full((4, 6, 6, 3), 200, np.uint8)
    request = LabelRequest(run="r", request_id="q", task="button-press", goal="g", images0=img0, images1=img1,
                           truth0=np.array([NEAR, NEAR, FAR, NEAR], np.float32),
                           truth1=np.array([FAR, FAR, NEAR, NEAR], np.float32))
    reply = LabelReply(request_id="q", labels=[0, 1, -1, 0], backend="oracle",
                       answers=["the answer is 0", "a | b: the answer is 1", "?", "the answer is 0"],
                       parsed=[True, True, False, True])
    return request, reply


def test_the_grid_shows_each_pair_and_marks_it_against_the_truth():
    request, reply = _round()
    truth = pair_truth(request.truth0, request.truth1, 1e-3)
    assert truth == [0, 0, 1, -1]
    grid = round_grid(request.images0, request.images1, reply.labels, reply.parsed, truth)
    h = 6 + BAR + 2
    assert grid.shape == (4 * h, 14, 3)
    assert (grid[0:6, :6] == 10).all() and (grid[0:6, 8:] == 200).all()        # image 1 | image 2
    bars = [tuple(grid[k * h + 6, 0]) for k in range(4)]
    assert bars == [COLOURS["right"], COLOURS["wrong"], COLOURS["none"], COLOURS["tie"]]
    table = round_table(reply.labels, reply.parsed, truth, reply.answers)
    assert "| 1 | image 2 | image 1 | wrong | a \\| b: the answer is 1 |" in table
    assert "| 2 | no label |" in table


def test_a_round_reaches_tensorboard(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    request, reply = _round()
    log = RoundLog(tmp_path / "labels", 1e-3)
    log.write(request, reply, 400)
    log.close()
    acc = EventAccumulator(str(tmp_path / "labels"), size_guidance={"images": 0, "tensors": 0})
    acc.Reload()
    assert [e.step for e in acc.Images("labels/pairs")] == [400]
    texts = acc.Tensors("labels/answers_text/text_summary") if "labels/answers_text/text_summary" in acc.Tags()["tensors"] \
        else acc.Tensors("labels/answers/text_summary")
    assert texts[0].step == 400 and b"wrong" in texts[0].tensor_proto.string_val[0]


def test_pair_truth_follows_the_tolerance_and_names_a_missing_truth():
    near, nearish = [0.100, 0.5], [0.105, 0.1]     # obj_to_goal 5 mm apart; the second's gripper is closer
    assert pair_truth([near], [nearish], 1e-3) == [0]          # the object moved: it decides
    assert pair_truth([near], [nearish], 1e-2) == [1]          # "the same" object state: the gripper decides
    assert pair_truth([[np.nan, np.nan]], [near], 1e-3) == [None]   # a VLM run's unrecorded truth
