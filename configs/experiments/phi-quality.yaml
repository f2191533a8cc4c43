# Φ quality per task (issue #11): VLM-PBRS on the four Meta-World tasks at CPU scale with a perfect
# oracle (a = 1.0), one seed, 30k env steps — the run metric potential/progress_spearman (ρ of Φ against
# progress along a held-out expert trajectory) after each of the ~28 potential versions.
#   make experiment SPEC=configs/experiments/phi-quality.yaml
name: phi-quality
profile: cpu
budget: 30000
tasks: [button-press, door-open, drawer-open, window-open]
methods: [vlm-pbrs]
seeds: [0]
labeler: {backend: oracle, accuracy: 1.0}
parallel: 1
