"""`--dry-run` with the Slurm executor writes the sbatch scripts it would submit, with the spec's preamble."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_dry_run_writes_the_sbatch_scripts_with_the_specs_setup_lines(tmp_path):
    spec = tmp_path / "tiny.yaml"
    spec.write_text("name: tiny\nprofile: smoke\nbudget: 1000\ntasks: [button-press]\nmethods: [sparse, vlm-pbrs]\n"
                    "seeds: [0, 1]\nlabeler: {backend: oracle}\n"
                    "slurm: {partition: cpu, time: '01:00:00', setup: ['module load cuda/12.4', "
                    "'source /shared/venv/bin/activate']}\n")
    r = subprocess.run([sys.executable, "-m", "experiments.run", str(spec), "--executor", "slurm", "--dry-run",
                        "--runs-dir", str(tmp_path / "runs")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    folder = tmp_path / "runs" / "tiny" / "slurm" / "dry-run"
    assert f"would submit {folder / 'cells.sbatch'}" in r.stdout and f"would submit {folder / 'labeler.sbatch'}" in r.stdout
    for name in ("cells.sbatch", "labeler.sbatch"):
        lines = (folder / name).read_text().splitlines()
        assert "#SBATCH --partition=cpu" in lines and "#SBATCH --time=01:00:00" in lines
        setup = lines.index("module load cuda/12.4")
        assert lines[setup + 1] == "source /shared/venv/bin/activate"
        assert setup > max(i for i, ln in enumerate(lines) if ln.startswith("#SBATCH"))   # after the header
        command = next(i for i, ln in enumerate(lines) if "-m experiments.cell" in ln or "-m services.labeler" in ln)
        assert command > setup                                                        # before the command
    assert "#SBATCH --array=0-3%" in (folder / "cells.sbatch").read_text()             # 4 cells, none submitted
    assert not list((tmp_path / "runs" / "tiny" / "slurm").glob("cells-*.txt"))
