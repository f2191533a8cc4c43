# A Meta-World task outside the paper's four, with a goal sentence of our own (issue #14): VLM-PBRS
# against sparse SAC at CPU scale, perfect oracle (a = 1.0), one seed, 30k env steps.
#   make experiment SPEC=configs/experiments/new-task.yaml
name: new-task
profile: cpu
budget: 30000
tasks: [metaworld-coffee-button-v3]
goals:
  metaworld-coffee-button-v3: "Press the button on the front of the coffee machine."
methods: [sparse, vlm-pbrs]
seeds: [0]
labeler: {backend: oracle, accuracy: 1.0}
parallel: 2
