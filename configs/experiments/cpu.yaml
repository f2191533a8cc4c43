# The main comparison on button-press at CPU scale (the cpu profile: 84 px images, small replay), oracle
# labels (a = 1.0), 3 seeds: something a 2-core machine without a GPU finishes in a few hours.
#   make experiment SPEC=configs/experiments/cpu.yaml           (add SCALE=0.5 to halve every budget)
name: cpu
profile: cpu
budget: 50000
tasks: [button-press]
methods: [sparse, dense, rl-vlm-f, vlm-pbrs, pbrs-truth]
seeds: 3
labeler: {backend: oracle, accuracy: 1.0}
parallel: 1
