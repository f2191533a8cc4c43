# VLM-PBRS — `make up` runs one experiment, `make test` runs the tests. Both set themselves up.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# torch is pinned: on a CPU-only machine this pin picks the CPU wheel where one is provided;
# on a GPU machine the same pin installs the CUDA build from PyPI.  It must lie inside
# pyproject.toml's torch range (>=2.4,<2.14; the upper bound is this pin's minor release, the
# newest that common/algo/sac_fast.py's private torch calls are tested on): move both together.
TORCH  ?= torch==2.13.0
STAMP  := $(VENV)/.installed
# the console entry point (services/cli.py): the same commands as these targets, from any directory
CLI    := $(VENV)/bin/vlm-pbrs

# make up overrides: STEPS, ACTORS, SEED, RUN, TASK, METHOD, PROFILE, plus any ARGS="section.field=value ..."
# DRY_RUN=1 prints the resolved config and the services that would start, and exits.
OVERRIDES := $(if $(STEPS),run.steps=$(STEPS)) $(if $(ACTORS),actors.count=$(ACTORS)) \
             $(if $(SEED),run.seed=$(SEED)) $(if $(RUN),run.name=$(RUN)) $(if $(TASK),env.task=$(TASK)) \
             $(if $(METHOD),run.method=$(METHOD)) $(ARGS)
PROFILE_ARG := $(if $(PROFILE),--profile $(PROFILE)) $(if $(DRY_RUN),--dry-run)

export MUJOCO_GL ?= egl

.PHONY: lint test-long test-loaded eval tasks tasks-check up down router credentials test test-fast smoke experiment plot keep label-study show-labels bench bench-system bench-learner bench-relabel bench-labeler bench-auth labeler install clean

# First use: a few minutes of installing, said step by step (pip's own progress bars on a terminal).
$(STAMP): pyproject.toml
	@echo "== setting up $(VENV) (once, a few minutes): 1/3 the virtual environment and pip"
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade --quiet pip
	@echo "== 2/3 $(TORCH) (the largest download)"
	$(PY) -m pip install --progress-bar on "$(TORCH)" | grep -v "^Requirement already satisfied" || true
	@$(PY) -c "import torch" || { echo "error: $(TORCH) did not install"; exit 1; }
	@echo "== 3/3 this project and its packages (mujoco, metaworld, zenoh, …)"
	$(PY) -m pip install --progress-bar on -e ".[test]" | grep -E "^(Collecting|Successfully|ERROR)" || true
	@$(PY) -c "import common, configs, zenoh, mujoco, metaworld" && test -x $(CLI) || \
	  { echo "error: the install did not finish (above)"; exit 1; }
	touch $(STAMP)
	@echo "== set up; $(VENV) is reused from now on"

install: $(STAMP)

up: $(STAMP)
	$(CLI) up $(PROFILE_ARG) $(OVERRIDES)

smoke: $(STAMP)
	$(CLI) up --profile smoke $(OVERRIDES)

# make down RUN=<name>: stop that run; make down: every run of this checkout (never another checkout's)
down:
	@if [ -x $(PY) ]; then $(PY) -m services.down $(if $(RUN),--run $(RUN)); else $(PYTHON) -m services.down $(if $(RUN),--run $(RUN)); fi

# A standalone Zenoh router that several runs share and that outlives each of them; runs use it with
#   make up ARGS="zenoh.start_router=false"      (zenohd -c deploy/router.json5 does the same job)
router: $(STAMP)
	$(PY) -m services.router --profile paper $(ARGS)

# Per-role Zenoh credentials and the router's access control, for a shared network (deploy/security.md):
#   make credentials [CREDENTIALS=credentials] [LISTEN=tcp/0.0.0.0:7447] [ACTORS=16]   (again: new passwords, then restart)
#   (ACTORS: actor logins actor-0 … actor-<ACTORS-1>, each allowed to speak only as itself)
#   make up ARGS="zenoh.credentials=credentials"        zenohd -c credentials/router.json5 does the router's job
CREDENTIALS ?= credentials
credentials: $(STAMP)
	$(PY) -m services.credentials --out $(CREDENTIALS) $(if $(LISTEN),--listen $(LISTEN)) $(if $(ACTORS),--actors $(ACTORS))

# An experiment (configs/experiments/<name>.yaml): every cell, resumable; its figures at the end.
#   make experiment SPEC=configs/experiments/cpu.yaml [SCALE=0.5] [EXECUTOR=slurm] [ARGS="--partition cpu --time 24:00:00"]
#   make plot EXP=cpu            (figures and report of runs/cpu/ again, e.g. while it runs)
#   make plot RUN=<run>          (one run's page: runs/<run>/plot.png and the plot.csv it was drawn from)
experiment: $(STAMP)
	$(CLI) experiment $(SPEC) $(if $(SCALE),--scale $(SCALE)) $(if $(EXECUTOR),--executor $(EXECUTOR)) $(ARGS)

plot: $(STAMP)
	$(CLI) plot $(if $(RUN),--run runs/$(RUN)) $(if $(EXP),--experiment runs/$(EXP)) --runs-dir runs

# Keep an experiment's ended cells (their cell.json, summary.json, metrics.csv, config.yaml) in results/<EXP>/,
# to commit: its figures then rebuild from a clone with `python -m experiments.report results/<EXP>`
keep: $(STAMP)
	$(CLI) keep runs/$(EXP)

# Every task: family, goal text (or "needs env.goal"), its oracle rule and whether it passed the expert check.
tasks: $(STAMP)
	@$(CLI) tasks

# The expert check of every Meta-World v3 task outside the paper's four (or TASKS="reach-v3 push-v3"):
# picks each task's oracle rule into runs/tasks-check/ (ARGS=--update-table: the stored common/envs/metaworld_oracle_check.json)
tasks-check: $(STAMP)
	$(PY) -m common.envs.catalog --check $(TASKS) $(ARGS)

# the whole suite: the unit tests on every worker (as test-fast, at full fuzzing depth), then the system tests
# one at a time (whole runs that time themselves must not share the cores); fails if either part failed
# make test: the unit tests, then the whole-system runs of seconds (under 15 min on 2 cores with the install).
# make test-long: the whole-system runs of minutes (experiments killed and resumed, Slurm, network namespaces,
# a fuzzed run, killed learners and emptied checkpoints resumed, full disks: ~27 min on 2 cores); CI (.ci/run) runs both.
test: $(STAMP)
	@rc=0; $(PY) -m pytest -q -m "not system" -n $(TEST_WORKERS) --dist loadgroup || rc=1; \
	$(PY) -m pytest -q -m "system and not long" || rc=1; exit $$rc

test-long: $(STAMP)
	$(PY) -m pytest -q -m long

# make test beside CPU burners (twice the cores, at normal priority), 3 times: timing that holds under load
test-loaded: $(STAMP)
	@BURNERS=$(BURNERS) RUNS=$(RUNS) MAKE="$(MAKE)" tests/under_load.sh

# pyflakes, pycodestyle's defaults and import order over the whole tree ([tool.ruff] in pyproject.toml)
lint: $(STAMP)
	$(PY) -m ruff check .

# the inner loop: everything but the whole-system runs and the unit tests of seconds (marked slow: every env
# built and rendered, a model trained, a subprocess; make test runs them) (pytest-xdist). Tests marked xdist_group("envs") share one
# worker, so the simulators they share are built once; the "net" group (tests that mostly wait on Zenoh and
# timeouts) runs on a worker of its own, so one worker more than cores: its waits overlap the others' work.
TEST_WORKERS ?= $(shell echo $$(( $$(nproc 2>/dev/null || echo 1) + 1 )))
test-fast: lint
	PBRS_TEST_PROFILE=fast $(PY) -m pytest -q -m "not system and not slow" -n $(TEST_WORKERS) --dist loadgroup

# The paper's label study (Table 1) for a labeler: TASK=<task>|all, BACKEND=oracle|vllm|openai|transformers,
# MODEL=..., ARGS="labeler.profile=table1 env.image_size=300 ..."  → runs/label-study/<task>/report.md
label-study: $(STAMP)
	$(CLI) label-study --task $(or $(TASK),button-press) $(if $(PROFILE),--profile $(PROFILE)) \
	  $(if $(BACKEND),labeler.backend=$(BACKEND)) $(if $(MODEL),labeler.model=$(MODEL)) $(ARGS)

# Evaluate a run's saved policy again with the evaluator's episodes: make eval RUN=<name> [EPISODES=n] [VIDEO=1]
#   (CHECKPOINT=learner: the learner's last checkpoint instead of the policy the final evaluation evaluated)
eval: $(STAMP)
	$(CLI) eval runs/$(RUN) $(if $(EPISODES),--episodes $(EPISODES)) $(if $(VIDEO),--video) \
	  $(if $(CHECKPOINT),--checkpoint $(CHECKPOINT))

# A contact sheet of a run's labelled pairs (label, truth, answer): RUN=<name> [ROUND=n]
show-labels: $(STAMP)
	$(PY) -m experiments.show_labels $(RUN) $(if $(ROUND),--round $(ROUND))

bench: bench-system bench-learner bench-relabel bench-labeler bench-auth

bench-system: $(STAMP)
	$(PY) bench/system_throughput.py

bench-learner: $(STAMP)
	$(PY) -m pip install --quiet -e ".[bench]"
	$(PY) bench/sac_updates.py --threads 2 --batch 512

bench-relabel: $(STAMP)
	$(PY) bench/relabel.py

# what credentials and the access control cost a login and a message (python bench/auth.py: whole runs, on/off)
bench-auth: $(STAMP)
	$(PY) bench/auth.py --micro $(ARGS)

# A standalone labeler that several runs share (deploy/labeler.md). It also runs the Zenoh router
# unless one already listens on zenoh.router_listen. Runs point to it with
#   make up RUN=a ARGS="zenoh.start_router=false labeler.external=true labeler.name=shared"
# e.g.  make labeler BACKEND=vllm MODEL=/models/Qwen3-VL-8B-Instruct      (pip install -e '.[vllm]' first)
#       make labeler BACKEND=openai ARGS="labeler.base_url=http://gpu-node:8000/v1 labeler.model=Qwen/Qwen3-VL-8B-Instruct"
LABELER ?= shared
labeler: $(STAMP)
	$(PY) -m services.labeler --router --profile paper labeler.name=$(LABELER) \
	  $(if $(BACKEND),labeler.backend=$(BACKEND)) $(if $(MODEL),labeler.model=$(MODEL)) $(ARGS)

bench-labeler: $(STAMP)
	$(PY) bench/labeler.py

clean:
	rm -rf $(VENV) .pytest_cache
