"""make keep: an experiment's finished cells copied into results/, small files only, re-copied only on change."""

import json

from experiments.keep import keep


def _cell(root, rel, status):
    d = root / rel
    d.mkdir(parents=True)
    (d / "cell.json").write_text(json.dumps({"task": "button-press"}))
    (d / "summary.json").write_text(json.dumps({"status": status}))
    (d / "metrics.csv").write_text("wall_time,env_step,source,metric,value\n")
    (d / "config.yaml").write_text("run: {}\n")
    (d / "replay").mkdir()
    (d / "replay" / "obs.npy").write_bytes(b"x" * 100)
    return d


def test_keep_copies_finished_cells_small_files_only(tmp_path):
    exp = tmp_path / "runs" / "exp"
    _cell(exp, "button-press/vlm-pbrs/seed-0", "ok")
    _cell(exp, "button-press/vlm-pbrs/seed-1", "failed")
    _cell(exp, "button-press/vlm-pbrs/seed-2", "interrupted")       # resumes from its folder: not kept
    (exp / "spec.yaml").write_text("name: exp\n")
    copied = keep(exp, tmp_path / "results")
    assert sorted(map(str, copied)) == ["button-press/vlm-pbrs/seed-0", "button-press/vlm-pbrs/seed-1"]
    out = tmp_path / "results" / "exp"
    assert sorted(p.name for p in (out / "button-press/vlm-pbrs/seed-0").iterdir()) == \
        ["cell.json", "config.yaml", "metrics.csv", "summary.json"]
    assert (out / "spec.yaml").exists() and not (out / "button-press/vlm-pbrs/seed-2").exists()
    assert keep(exp, tmp_path / "results") == []                      # unchanged: nothing copied again
