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


def test_kept_files_name_no_path_of_this_machine(tmp_path):
    exp = tmp_path / "runs" / "exp"
    cell = _cell(exp, "button-press/sparse/seed-0", "ok")
    (cell / "config.yaml").write_text(f"run:\n  folder: {cell.resolve()}\nzenoh:\n  credentials: "
                                      f"{(tmp_path / 'runs' / '.credentials').resolve()}\n")
    keep(exp, tmp_path / "results")
    text = (tmp_path / "results" / "exp" / "button-press/sparse/seed-0" / "config.yaml").read_text()
    assert str(tmp_path) not in text
    assert "folder: runs/exp/button-press/sparse/seed-0" in text and "credentials: runs/.credentials" in text
