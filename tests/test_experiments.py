"""Experiments: specs, cells and the local executor end to end — killed mid-way, resumed without
redoing finished cells, aggregated."""

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from experiments.cell import locked, run_name
from experiments.spec import SpecError, load_spec
from tests.conftest import wait_for

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "configs" / "experiments" / "tiny.yaml"
ENV = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))


def _spec(tmp_path, **fields):
    raw = {**yaml.safe_load(TINY.read_text()), **fields}
    path = tmp_path / f"{raw['name']}.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


# ----------------------------------------------------------------------------- specs
def test_cells_are_the_product_and_name_their_folders(tmp_path):
    spec = load_spec(_spec(tmp_path, axes={"labeler.accuracy": [0.5, 1.0], "potential.loss": ["ce", "mae"]}))
    cells = spec.cells()
    assert len(cells) == 1 * 2 * 4 * 2                       # tasks × methods × axis grid × seeds
    paths = {str(c.path) for c in cells}
    assert "button-press/vlm-pbrs/labeler.accuracy=0.5,potential.loss=mae/seed-1" in paths
    assert len(paths) == len(cells)
    names = {run_name(spec, c) for c in cells}
    assert len(names) == len(cells) and all("/" not in n for n in names)
    c = next(c for c in cells if c.method == "vlm-pbrs")
    assert not spec.shares_labeler(c)                         # the axis varies the labeler: its own
    cfg = spec.config(c, scale=0.5)
    assert cfg.run.steps == 300 and cfg.env.task == "button-press" and cfg.labeler.accuracy == c.axes[0][1]
    plain = load_spec(_spec(tmp_path))
    assert [plain.shares_labeler(c) for c in plain.cells()] == [False, False, True, True]


@pytest.mark.parametrize("fields,match", [
    ({"methods": ["sparse", "magic"]}, "run.method"),
    ({"axes": {"labeler.acuracy": [1.0]}}, "acuracy"),
    ({"tasks": ["no-such-task"]}, "no-such-task"),
    ({"seeds": [1, 1]}, "repeat"),
    ({"budgett": 5}, "unknown field"),
    ({"tasks": ["metaworld-reach-v3"]}, "env.goal"),                       # outside the paper's table: no goal text
    ({"goals": {"door-open": "Open the door."}}, "not among the spec's tasks"),
    ({"goals": {"button-press": ""}}, "goal sentence"),
])
def test_a_bad_spec_is_refused_naming_the_field(tmp_path, fields, match):
    with pytest.raises(SpecError, match=match):
        load_spec(_spec(tmp_path, **fields))


def test_goals_give_each_task_its_cells_env_goal(tmp_path):
    spec = load_spec(_spec(tmp_path, tasks=["button-press", "metaworld/reach-v3"],
                           goals={"metaworld/reach-v3": "Move the gripper to the goal. "}))
    assert spec.goals == {"metaworld-reach-v3": "Move the gripper to the goal."}
    by_task = {c.task: spec.config(c, 1.0).env.goal for c in spec.cells()}
    assert by_task == {"button-press": "", "metaworld-reach-v3": "Move the gripper to the goal."}


@pytest.mark.slow
def test_every_shipped_spec_loads():
    specs = sorted((ROOT / "configs" / "experiments").glob("*.yaml"))
    assert specs
    for path in specs:
        spec = load_spec(path)
        assert spec.cells(), path


@pytest.mark.slow
def test_methods_tasks_and_seeds_pick_part_of_a_sweep(tmp_path):
    """--methods, --tasks and --seeds select cells (the others stay as they are); a value the spec does not
    sweep is refused with exit 2, naming it."""
    spec = _spec(tmp_path, seeds=[0, 1, 2])

    def dry(*flags):
        return subprocess.run([sys.executable, "-m", "experiments.run", str(spec), "--runs-dir",
                               str(tmp_path / "runs"), "--dry-run", *flags], cwd=ROOT, env=ENV,
                              capture_output=True, text=True, timeout=120)
    everything = dry()
    assert everything.returncode == 0, everything.stderr
    assert len(re.findall(r"seed-\d", everything.stdout)) == 2 * 3
    part = dry("--methods", "sparse", "--seeds", "0,2", "--tasks", "button-press")
    assert part.returncode == 0, part.stderr
    assert re.findall(r"\S+/seed-\d", part.stdout) == ["button-press/sparse/seed-0", "button-press/sparse/seed-2"]
    for flag, value in (("--seeds", "7"), ("--tasks", "door-open"), ("--seeds", "one")):
        bad = dry(flag, value)
        assert bad.returncode == 2 and flag in bad.stderr and value in bad.stderr, bad.stderr


def test_the_shared_labeler_is_restarted_a_bounded_number_of_times_by_either_executor(capsys):
    from experiments.run import MAX_LABELER_RESTARTS, LabelerRestarts

    restarts = LabelerRestarts()
    for n in range(1, MAX_LABELER_RESTARTS + 1):
        restarts.spend("the shared labeler exited with code 1", "starting it again", "exp/labeler.log")
        assert f"starting it again ({n} of {MAX_LABELER_RESTARTS})" in capsys.readouterr().out
    with pytest.raises(RuntimeError, match=rf"code 1, {MAX_LABELER_RESTARTS + 1} times; see exp/labeler.log"):
        restarts.spend("the shared labeler exited with code 1", "starting it again", "exp/labeler.log")


# ----------------------------------------------------------------------------- local executor
_STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _no_runner_outlives_its_test():
    """A test that fails or times out (pytest-timeout) must not leave its runner going: once one ran on for
    minutes after its test, with its cells, against the next tests' cores. Its cells and labeler end with it."""
    yield
    while _STARTED:
        proc = _STARTED.pop()
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)


def _runner(runs, *extra, spec=TINY):
    proc = subprocess.Popen([sys.executable, "-m", "experiments.run", str(spec), "--runs-dir", str(runs),
                             "--every", "5", *extra], cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    _STARTED.append(proc)
    return proc


def _attempts(folder):
    return len(json.loads((folder / "cell.json").read_text())["attempts"])


@pytest.mark.system
@pytest.mark.long
def test_tiny_experiment_killed_and_resumed(tmp_path):
    runs = tmp_path / "runs"
    exp = runs / "tiny"
    spec = load_spec(TINY)
    folders = [exp / c.path for c in spec.cells()]
    pbrs = [f for f in folders if "vlm-pbrs" in str(f)]
    first = _runner(runs, "--no-report")
    # secure by default: the shared labeler's router and every cell's log in with the experiment's credentials
    # (the cells' routers link to the labeler's as the link user); a session without them is refused
    assert wait_for(lambda: (exp / "labeler.endpoint").exists(), 120)
    import zenoh

    from tests.conftest import raw_client

    with pytest.raises(zenoh.ZError):
        raw_client((exp / "labeler.endpoint").read_text().strip(), timeout_ms=500)
    assert (exp / ".credentials" / "link.json").exists()
    # killed (SIGKILL) once the sparse cells are done and a vlm-pbrs cell has a checkpoint
    ok = wait_for(lambda: any((f / "checkpoints" / "learner.pt").exists() for f in pbrs), 300)
    first.kill()
    out1, _ = first.communicate()
    checkpointed = [f for f in pbrs if (f / "checkpoints" / "learner.pt").exists()]
    assert ok, out1[-3000:]
    done_before = [f for f in folders if (f / "summary.json").exists()
                   and json.loads((f / "summary.json").read_text())["status"] == "ok"]
    assert len(done_before) >= 2, out1[-3000:]
    # the killed runner's cells and labeler end with it: no lock is held a little later
    assert wait_for(lambda: not any(locked(f) for f in folders if f.exists()), 90), "cells outlived their runner"
    second = _runner(runs)
    out2, _ = second.communicate(timeout=600)
    assert second.returncode == 0, out2[-4000:]
    for f in folders:
        s = json.loads((f / "summary.json").read_text())
        assert s["status"] == "ok" and s["env_steps"] == 600, (f, s)
        assert s["profile"] == spec.profile == "smoke"       # the summary names the profile the cell was made from
    for f in done_before:
        assert _attempts(f) == 1, f                         # a finished cell is not run again
    resumed = [f for f in pbrs if f not in done_before]
    assert resumed
    for f in resumed:
        assert _attempts(f) == 2
        if f in checkpointed:                                # (one killed before its first checkpoint starts over)
            assert "resumed from" in (f / "logs" / "learner.log").read_text()
        assert json.loads((f / "summary.json").read_text())["labels"] > 0     # the shared labeler answered
    assert any(f in checkpointed for f in resumed)
    # the launcher's terminal (a cell's cell.log) says what the resumed run starts from (its learner's report)
    said = [re.search(r"resumed from [1-9]\d* env steps: replay \d+ transitions \(.*\), Φ v\d+",
                      (f / "cell.log").read_text()) for f in resumed if f in checkpointed]
    assert said and all(said), [(f / "cell.log").read_text()[-2000:] for f in resumed]
    # the report: one curve per method (2 seeds each), on the common grid
    import csv

    rows = list(csv.DictReader(open(exp / "analysis" / "curves.csv")))
    curves = {(r["task"], r["method"], r["metric"]) for r in rows}
    assert {m for _, m, _ in curves} == {"sparse", "vlm-pbrs"}, curves
    for key in curves:
        points = [r for r in rows if (r["task"], r["method"], r["metric"]) == key]
        assert len(points) == len({r["env_step"] for r in points}) >= 3, (key, points)
    assert (exp / "analysis" / "report.md").exists()


@pytest.mark.system
@pytest.mark.long
def test_a_shared_labeler_that_dies_is_started_again_and_its_cells_follow_it(tmp_path):
    """SIGKILL the shared labeler while the vlm-pbrs cells run: the runner starts it again (another
    port), each running cell restarts from its checkpoints connected to the new one, and the sweep ends
    done — the run says what happened, in its output and in each cell's attempts."""
    raw = yaml.safe_load(TINY.read_text())
    raw["labeler"] = {**raw["labeler"], "delay_s": 2.0}      # rounds take a while: cells are caught mid-run
    spec = tmp_path / "tiny.yaml"
    spec.write_text(yaml.safe_dump(raw))
    runs = tmp_path / "runs"
    exp = runs / "tiny"
    pbrs = [exp / c.path for c in load_spec(spec).cells() if c.method == "vlm-pbrs"]
    runner = _runner(runs, "--methods", "vlm-pbrs", "--no-report", spec=spec)
    ok = wait_for(lambda: any((f / "checkpoints" / "learner.pt").exists() for f in pbrs), 300)
    assert ok, runner.communicate(timeout=60)[0][-3000:] if runner.poll() is not None else "no checkpoint in time"
    running = [f for f in pbrs if not (f / "summary.json").exists()]
    checkpointed = [f for f in running if (f / "checkpoints" / "learner.pt").exists()]
    endpoint = (exp / "labeler.endpoint").read_text().strip()
    pids = subprocess.run(["pgrep", "-f", f"services.labeler .*--endpoint-file {exp / 'labeler.endpoint'}"],
                          capture_output=True, text=True).stdout.split()
    assert len(pids) == 1, pids
    os.kill(int(pids[0]), signal.SIGKILL)
    out, _ = runner.communicate(timeout=600)
    assert runner.returncode == 0, out[-4000:]
    assert "the shared labeler exited with code -9: starting it again (1 of 3)" in out, out[-3000:]
    assert (exp / "labeler.endpoint").exists() is False                  # stopped at the end, file removed
    for f in pbrs:
        s = json.loads((f / "summary.json").read_text())
        assert s["status"] == "ok" and s["env_steps"] == 600 and s["labels"] > 0, (f, s)
    assert running
    for f in running:                     # each cell running at the kill: a second attempt, at the new labeler
        attempts = json.loads((f / "cell.json").read_text())["attempts"]
        assert len(attempts) == 2, attempts
        assert attempts[0]["labeler"] == endpoint != attempts[1]["labeler"], attempts
        assert attempts[0]["ended"].startswith("the shared labeler started again at "), attempts
        assert attempts[1]["exit_code"] == 0
    assert checkpointed
    for f in checkpointed:
        assert "resumed from" in (f / "logs" / "learner.log").read_text()


def test_a_cell_whose_spec_changed_is_refused_naming_the_settings_that_differ(tmp_path, capsys, monkeypatch):
    """A cell folder resumed with another config is refused (EXIT_CHANGED, nothing started), and the error
    lists what differs from the config it was started with — not only two hashes. Options that newer code
    added, at the profile's values, are a change of code, not of settings: the cell resumes, says so and
    records them in its attempt; set by the spec instead, they are refused like any other change."""
    import subprocess as sp

    from common.config import dump_config
    from common.run_dir import RunDir
    from experiments import cell as cell_mod
    from experiments.cell import EXIT_CHANGED, _attempt
    from experiments.spec import MISSING, change_text, config_changes, config_hash

    spec = load_spec(_spec(tmp_path))
    cell = next(c for c in spec.cells() if c.method == "vlm-pbrs")
    folder = tmp_path / "runs" / "tiny" / cell.path
    folder.mkdir(parents=True)
    info = folder / "cell.json"
    cfg = spec.config(cell, 1.0, [f"run.folder={folder}"])

    def started_with(changed, drop):
        dump_config(changed, RunDir(folder).cell_config)
        started = yaml.safe_load(RunDir(folder).cell_config.read_text())
        del started["potential"][drop]                      # an option the earlier code did not have
        RunDir(folder).cell_config.write_text(yaml.safe_dump(started))
        info.write_text(json.dumps({"config_hash": config_hash(changed) + "x", "attempts": []}))
        return started

    before = cfg.model_copy(update={"potential": cfg.potential.model_copy(update={"lr": 0.5})})
    changes = config_changes(started_with(before, "demo_share"), cfg)
    assert changes == [("potential.demo_share", MISSING, cfg.potential.demo_share), ("potential.lr", 0.5, cfg.potential.lr)]
    assert change_text(changes[0]) == f"potential.demo_share: (none) → {cfg.potential.demo_share}"
    code, _ = _attempt(spec, cell, 1.0, folder, info, None, folder.parent / "labeler.endpoint")
    err = capsys.readouterr().err
    assert code == EXIT_CHANGED and "potential.lr: 0.5 →" in err and "potential.demo_share: (none)" in err, err
    assert json.loads(info.read_text())["attempts"] == []  # refused before an attempt was recorded

    class Started(Exception):
        pass

    def no_launch(*_a, **_k):
        raise Started

    monkeypatch.setattr(sp, "Popen", no_launch)
    assert cell_mod.subprocess is sp
    started_with(cfg, "demo_pair_window")                  # only an added option, at the profile's value
    with pytest.raises(Started):                          # it goes on to start the launcher
        _attempt(spec, cell, 1.0, folder, info, None, folder.parent / "labeler.endpoint")
    assert "resumes with options its first attempts did not have: potential.demo_pair_window: (none) → 0" in \
        capsys.readouterr().err
    record = json.loads(info.read_text())
    assert not record["config_hash"].endswith("x")        # the new config's: the next resume matches it
    assert record["attempts"][-1]["added_options"] == ["potential.demo_pair_window: (none) → 0"]
    spec.overrides["potential.demo_noise"] = 0.5          # an added option the spec sets: a change of settings
    started_with(cfg, "demo_noise")
    code, _ = _attempt(spec, cell, 1.0, folder, info, None, folder.parent / "labeler.endpoint")
    assert code == EXIT_CHANGED and "potential.demo_noise: (none) → 0.5" in capsys.readouterr().err
