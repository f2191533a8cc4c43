#!/usr/bin/env bash
# GPU check (issue 13): one go, under 8 minutes on one GPU, no network needed.
#
#   bench/gpu.sh            # on a machine with PyTorch + CUDA and the project's deps installed
#   bench/gpu.sh --cpu      # reduced dry run on the CPU (2-4 min on 2 cores): checks that the script itself works
#
# Measures, each step under its own time limit (a step that fails or runs out is reported and the
# rest go on; the exit code is the number of failed steps):
#   1. machine: torch, CUDA, GPU, cores
#   2. the CUDA tests: SAC manual == autograd, CUDA graphs == eager, Potential's streamed Φ on CUDA
#   3. SAC updates/s at the paper's networks and batch on CUDA: ours (CUDA graphs), ours-eager,
#      ours-autograd, plain torch, Stable-Baselines3 — side by side in one process
#   4. Φ: raw forward and full relabel img/s of the CNN at 300 px and ResNet-18 at 360 px, the
#      relabel over 200k images streamed through pinned memory from a memory-mapped file
#   5. EGL render fps, Meta-World at 300 px, Franka Kitchen at 360 px
#   6. a 20k-step PROFILE=paper run (oracle labels): its env steps/s and updates/s, from the
#      run's summary.json and metrics.csv
# Everything printed is also written to runs/gpu-check-<time>/gpu-check.log.
#
# Without network: bring the project's Python dependencies as wheels (see docs/benchmarks.md, "GPU check"):
#   (on a machine with network, same Python version and platform)
#   pip download -d wheels -e '.[test,bench]'   # or: pip download -d wheels -r requirements.txt
#   (on the GPU machine, whose PyTorch with CUDA is already installed)
#   python -m venv --system-site-packages .venv && .venv/bin/pip install --no-index --find-links wheels -e '.[test,bench]'
set -u
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
export MUJOCO_GL=${MUJOCO_GL:-egl}

MODE=gpu
case "${1:-}" in
  --cpu|--dry) MODE=cpu ;;
  "") ;;
  *) echo "usage: bench/gpu.sh [--cpu|--dry]" >&2; exit 2 ;;
esac

STAMP=$(date -u +%Y%m%d-%H%M%S)
OUT=runs/gpu-check-$STAMP
mkdir -p "$OUT"
LOG=$OUT/gpu-check.log
FAILED=0
T0=$(date +%s)

say() { echo "$*" | tee -a "$LOG"; }

# step NAME LIMIT_S COMMAND...: run it under a time limit, output to the screen and the log
step() {
  local name=$1 limit=$2; shift 2
  local t=$(date +%s)
  say ""
  say "=== $name (limit ${limit}s): $*"
  timeout --kill-after=10 "$limit" "$@" 2>&1 | grep -v "environment's reward functions were updated" | tee -a "$LOG"
  local rc=${PIPESTATUS[0]}
  local took=$(( $(date +%s) - t ))
  if [ "$rc" -eq 0 ]; then
    say "--- $name: ok in ${took}s"
  else
    FAILED=$((FAILED + 1))
    [ "$rc" -eq 124 ] && say "--- $name: TIMED OUT after ${limit}s" || say "--- $name: FAILED (exit $rc) after ${took}s"
  fi
}

say "GPU check, mode $MODE, $(date -u +%FT%TZ), code $(git rev-parse --short HEAD 2>/dev/null || echo '?')"
step machine 20 "$PY" bench/gpu_check.py env

if [ "$MODE" = gpu ]; then
  "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" || {
    say "torch sees no CUDA device: nothing to check on a GPU (bench/gpu.sh --cpu runs the reduced CPU mode)"; exit 1; }
  step "CUDA tests" 50 "$PY" -m pytest -q -p no:cacheprovider tests/test_sac.py tests/test_preference.py -k "cuda"
  step "SAC updates/s on CUDA" 80 "$PY" bench/sac_updates.py --device cuda --seconds 7 --rounds 3
  step "Phi, CNN 300 px" 50 "$PY" bench/relabel.py --paper --device cuda --models cnn \
      --images 200000 --store 20000 --seconds 4 --max-seconds 30 --tmp "$OUT"
  step "Phi, ResNet-18 360 px" 75 "$PY" bench/relabel.py --paper --device cuda --models resnet18 \
      --images 200000 --store 20000 --seconds 4 --max-seconds 45 --tmp "$OUT"
  step "EGL render fps" 30 "$PY" bench/gpu_check.py render --seconds 4
  RUN=gpu-check-paper-$STAMP
  step "PROFILE=paper run, 20k steps" 160 "$PY" -m services.up --profile paper run.steps=20000 run.name=$RUN \
      eval.episodes=2
else
  # the same steps, reduced to what two CPU cores do in a few minutes (no figure here is a GPU's)
  step "graph snapshot test (CPU)" 90 "$PY" -m pytest -q -p no:cacheprovider tests/test_sac.py tests/test_preference.py \
      -k "graph or cuda or memory_mapped"
  step "SAC updates/s on the CPU" 60 "$PY" bench/sac_updates.py --threads 2 --seconds 4 --rounds 2 \
      --contenders ours,plain,sb3,ours-reduced,sb3-reduced
  step "Phi forward + relabel (CNN 300 px, CPU)" 60 "$PY" bench/relabel.py --paper --models cnn \
      --images 256 --store 128 --seconds 3 --tmp "$OUT"
  step "Phi forward + relabel (ResNet-18 360 px, CPU)" 60 "$PY" bench/relabel.py --paper --models resnet18 \
      --images 16 --store 16 --slice 8 --chunk 8 --seconds 3 --tmp "$OUT"
  step "EGL render fps" 60 "$PY" bench/gpu_check.py render --seconds 2
  RUN=gpu-check-cpu-$STAMP
  step "PROFILE=paper run, reduced to 400 steps" 150 "$PY" -m services.up --profile paper run.name=$RUN \
      run.steps=400 actors.count=1 sac.initial_exploration_steps=200 sac.replay_capacity=2000 sac.batch_size=128 \
      potential.label_every_steps=200 potential.reservoir_size=1000 eval.every_steps=400 eval.episodes=1
fi
if [ -f "runs/$RUN/summary.json" ]; then
  step "run figures" 15 "$PY" bench/gpu_check.py run-figures "runs/$RUN"
else
  FAILED=$((FAILED + 1)); say "--- run figures: no runs/$RUN/summary.json"
fi

say ""
say "=== GPU check ($MODE) done in $(( $(date +%s) - T0 ))s, $FAILED step(s) failed; log: $LOG"
exit $FAILED
