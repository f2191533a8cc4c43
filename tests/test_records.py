"""What one run records, without starting it: TensorBoard tags per source, the labeler's env step,
the summary's code version. (The whole run's records: tests/test_system.py.)"""

import subprocess

import msgpack
import numpy as np

from common.protocol.messages import LabelRequest, Metrics, decode, encode


def _request(run="r", env_step=0):
    img = np.zeros((2, 4, 4, 3), np.uint8)
    return LabelRequest(run=run, request_id=f"{run}-{env_step}", task="button-press", goal="g", images0=img,
                        images1=img, truth0=np.full((2, 2), 0.1, np.float32), truth1=np.full((2, 2), 0.9, np.float32),
                        env_step=env_step)


def test_one_tensorboard_tag_per_metric_and_source(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from common.cores.launcher import Recorder, evaluated_at

    rec = Recorder(tmp_path)
    for source, step, version in (("learner", 400, 1.0), ("potential_trainer", 400, 2.0), ("learner", 700, 2.0)):
        rec.offer(Metrics(source=source, env_step=step, wall_time=1.0, values={"potential/version": version}))
    rec.offer(Metrics(source="evaluator", env_step=500, wall_time=1.0, values={"eval/return_discounted": 0.5}))
    assert rec.write() == 4
    assert not evaluated_at(rec, 1000) and evaluated_at(rec, 500)
    rec.close()
    acc = EventAccumulator(str(tmp_path / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert tags == {"potential/version/learner", "potential/version/potential_trainer",
                    "eval/return_discounted/evaluator"}
    assert [(e.step, e.value) for e in acc.Scalars("potential/version/learner")] == [(400, 1.0), (700, 2.0)]
    rows = (tmp_path / "metrics.csv").read_text().splitlines()
    assert rows[0] == "wall_time,env_step,source,metric,value" and len(rows) == 5


def test_a_label_request_without_an_env_step_still_decodes():
    body = _request().model_dump(mode="python")
    del body["env_step"]                                  # as a trainer of the previous build sends it
    old = msgpack.packb({**body, "t": LabelRequest.TAG, "v": 1}, use_bin_type=True)
    assert decode(old, LabelRequest).env_step == 0
    assert decode(encode(_request(env_step=700)), LabelRequest).env_step == 700


def test_a_single_order_request_is_read_by_a_labeler_of_the_build_before_order():
    """LabelRequest.order came later: at its default it is not sent, so a shared labeler of the earlier
    build (which forbids unknown fields) still answers; a debiased request says so to it."""
    single = msgpack.unpackb(encode(_request()), raw=False)
    assert "order" not in single
    debiased = msgpack.unpackb(encode(_request().model_copy(update={"order": "both"})), raw=False)
    assert debiased["order"] == "both"
    assert decode(encode(_request()), LabelRequest).order == "single"


def test_labeler_reports_each_run_at_its_latest_env_step():
    from common.config import LabelerSettings
    from common.cores.labeler import LabelerCore
    from common.labeling import make_backend

    core = LabelerCore(make_backend(LabelerSettings()))     # the oracle
    assert core.report({"a"}, 0, 0.0)["a"][0] == 0       # before any query: step 0
    core.answer([_request("a", 400), _request("b", 700)], [0.0, 0.0])
    core.answer([_request("a", 1000)], [0.0])
    report = core.report({"a"}, 0, 1.0)
    assert {run: step for run, (step, _) in report.items()} == {"a": 1000, "b": 700}
    assert report["a"][1]["labeler/served"] == 4


def test_code_version_is_the_commit_and_never_fails(tmp_path, monkeypatch):
    from pathlib import Path

    from common.cores.launcher import code_version

    root = Path(__file__).resolve().parent.parent
    got = code_version(root)
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True).stdout.strip()
    if head:
        assert got.removesuffix("-dirty") == head
    assert code_version(tmp_path) == "unknown"            # not a git checkout
    monkeypatch.setenv("PATH", str(tmp_path))             # no git at all
    assert code_version(root) == "unknown"


def test_the_services_a_config_starts():
    """services_of (the launcher core) names what the shell starts: no labeler or trainer without labels, none
    of its own labeler with an external one, N actors."""
    from common.config import load_config
    from common.cores.launcher import services_of

    assert services_of(load_config("smoke", overrides=["actors.count=2"])) == [
        "router", "labeler", "potential_trainer", "learner", "evaluator", "actor-0", "actor-1"]
    assert services_of(load_config("smoke", overrides=["run.method=sparse", "actors.count=1"])) == [
        "router", "learner", "evaluator", "actor-0"]
    assert "labeler" not in services_of(load_config("smoke", overrides=["labeler.external=true"]))


def test_the_resume_line_waits_for_the_resumed_learners_report_and_says_what_it_holds(tmp_path):
    from common.cores.launcher import Recorder, resume_line

    rec = Recorder(tmp_path)
    assert resume_line(rec, tmp_path / "checkpoints", disk_replay=True) is None      # nothing reported yet
    rec.offer(Metrics(source="potential_trainer", env_step=950, wall_time=1.0, values={"potential/version": 3.0}))
    rec.write()
    assert resume_line(rec, tmp_path / "checkpoints", disk_replay=True) is None      # not the learner's
    rec.offer(Metrics(source="learner", env_step=950, wall_time=2.0,
                      values={"learner/env_steps": 950.0, "replay/size": 940.0, "potential/version": 2.0}))
    rec.write()
    line = resume_line(rec, tmp_path / "checkpoints", disk_replay=True)
    assert line.startswith("resumed from 950 env steps: replay 940 transitions (on disk, kept), Φ v2 "), line
    assert "starts empty" in resume_line(rec, tmp_path / "checkpoints", disk_replay=False)
    assert "previous checkpoint" not in line
    rec.offer(Metrics(source="learner", env_step=960, wall_time=3.0,
                      values={"learner/env_steps": 960.0, "learner/resumed_from_previous_checkpoint": 1.0}))
    rec.write()
    assert "SAC from the previous checkpoint, learner.pt was unreadable" in resume_line(
        rec, tmp_path / "checkpoints", disk_replay=True)
