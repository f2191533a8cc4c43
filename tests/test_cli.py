"""The console entry point `vlm-pbrs`: every command from a directory outside the checkout, with the
packaged profiles and specs."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

CLI = Path(sys.executable).parent / "vlm-pbrs"
pytestmark = pytest.mark.skipif(not CLI.exists(), reason="vlm-pbrs is not installed (pip install -e .)")


def _cli(*args, cwd):
    return subprocess.run([str(CLI), *args], cwd=cwd, capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_the_entry_point_works_outside_the_checkout(tmp_path):
    r = _cli(cwd=tmp_path)
    assert r.returncode == 2 and "vlm-pbrs up" in r.stdout and "vlm-pbrs eval" in r.stdout
    r = _cli("tasks", cwd=tmp_path)
    assert r.returncode == 0 and "button-press" in r.stdout and "metaworld-" in r.stdout
    r = _cli("up", "--profile", "cpu", "--dry-run", "run.steps=1000", cwd=tmp_path)   # a packaged profile
    assert r.returncode == 0, r.stderr[-2000:]
    assert "steps: 1000" in r.stdout and "services that would start" in r.stdout
    r = _cli("experiment", "cpu", "--dry-run", "--runs-dir", str(tmp_path / "runs"), cwd=tmp_path)   # a packaged spec
    assert r.returncode == 0 and "new         button-press/sparse/seed-0" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    r = _cli("plot", "--runs-dir", str(tmp_path / "runs"), cwd=tmp_path)
    assert r.returncode == 2 and "make plot RUN=<run>" in r.stderr
    r = _cli("evl", cwd=tmp_path)
    assert r.returncode == 2 and "did you mean 'eval'" in r.stderr


def test_examples_import_from_anywhere(tmp_path):
    r = subprocess.run([sys.executable, "-c", "import examples.point_reach, json; print(json.dumps(examples.point_reach.__name__))"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and json.loads(r.stdout) == "examples.point_reach", r.stderr[-2000:]
