# A tiny experiment for tests and a first try: 2 methods × 2 seeds at smoke sizes (about a minute per cell
# on 2 cores). `make experiment SPEC=configs/experiments/tiny.yaml`
name: tiny
profile: smoke
budget: 600
tasks: [button-press]
methods: [sparse, vlm-pbrs]
seeds: 2
overrides:
  actors.count: 1
  eval.every_steps: 200
  potential.label_every_steps: 200
  sac.initial_exploration_steps: 200
  run.checkpoint_every_steps: 200
labeler: {backend: oracle}
parallel: 2
