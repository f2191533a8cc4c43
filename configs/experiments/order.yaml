# Order-debiased querying (issue #11): VLM-PBRS on button-press at CPU scale, labels from the simulated
# VLM calibrated to the paper's Table 1 (labeler.profile=table1), asked in one order (single) or both
# (both: a label only where the two orders agree), at the same budget in VLM calls.
#   make experiment SPEC=configs/experiments/order.yaml
name: order
profile: cpu
budget: 30000
tasks: [button-press]
methods: [vlm-pbrs]
seeds: [0]
axes:
  labeler.order: [single, both]
labeler: {backend: oracle, profile: table1}
parallel: 1
