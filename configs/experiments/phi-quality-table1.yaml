# As phi-quality.yaml, with the labels of the paper's Table 1 simulated (labeler.profile=table1: Ovis2-16B's
# accuracy, order bias and no-preference rate per Meta-World task).
#   make experiment SPEC=configs/experiments/phi-quality-table1.yaml
name: phi-quality-table1
profile: cpu
budget: 30000
tasks: [button-press, door-open, drawer-open, window-open]
methods: [vlm-pbrs]
seeds: [0, 1, 2]
labeler: {backend: oracle, profile: table1}
parallel: 1
