# Does shaping help at all at the budget of the phi-quality cells (issue #23, item 4)? Sparse SAC against the
# same SAC shaped by the truth potential (pbrs-truth: Φ = λ·p(s) from the privileged distances, the upper
# bound) on button-press, 3 seeds, 30k env steps — the phi-quality spec's budget, profile and seeds, so its
# VLM-PBRS cells (oracle a = 1) are the third arm (experiments.report --with results/phi-quality). The full
# comparison at 100k on two tasks is configs/experiments/shaping.yaml.
#   make experiment SPEC=configs/experiments/shaping-30k.yaml
name: shaping-30k
profile: cpu
budget: 30000
tasks: [button-press]
methods: [sparse, pbrs-truth]
seeds: [0, 1, 2]
labeler: {backend: oracle, accuracy: 1.0}
parallel: 1
