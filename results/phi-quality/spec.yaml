# Φ quality per task (issue #23, item 3): VLM-PBRS on the four Meta-World tasks at CPU scale with a perfect
# oracle (a = 1.0), 3 seeds, 30k env steps — the run metric potential/progress_spearman (ρ of Φ against
# progress along a held-out expert trajectory, read against potential/progress_spearman_ceiling) after
# each of the ~28 potential versions, beside potential/truth_spearman (r_ψ against the truth potential on
# the images the run saw). r_ψ is trained with the reference regimen (potential.regimen=reference).
#   make experiment SPEC=configs/experiments/phi-quality.yaml
#   the same with the Table 1 simulator's labels: configs/experiments/phi-quality-table1.yaml
name: phi-quality
profile: cpu
budget: 30000
tasks: [button-press, door-open, drawer-open, window-open]
methods: [vlm-pbrs]
seeds: [0, 1, 2]
labeler: {backend: oracle, accuracy: 1.0}
parallel: 1
