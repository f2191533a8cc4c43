# Does shaping help at a budget a CPU can run (issue #23, item 4)? Sparse SAC against the same SAC shaped by
# the truth potential (pbrs-truth: Φ = λ·p(s) from the privileged distances, the upper bound) and by VLM-PBRS
# with perfect oracle labels (a = 1), 3 seeds each, on button-press and drawer-open. The report gives the AUC of
# success, first success and final success with IQM and bootstrap CIs; the target is VLM-PBRS closing at least
# half of the AUC gap between sparse and pbrs-truth. Cells are resumable and may be run across sessions
# (--methods, --tasks, --seeds pick some).
#   make experiment SPEC=configs/experiments/shaping.yaml
name: shaping
profile: cpu
budget: 100000
tasks: [button-press, drawer-open]
methods: [sparse, pbrs-truth, vlm-pbrs]
seeds: [0, 1, 2]
labeler: {backend: oracle, accuracy: 1.0}
parallel: 1
