# Ablation of label accuracy (paper: "Ablation of VLM Preference Label Accuracy"): VLM-PBRS on door-open
# with an oracle that flips each label with chance 1 − a; 20 seeds, 1M env steps.
# The paper does not state its grid of a (its figure shows a = 0.0 up to 1.0); this one is ours:
# {0.0, 0.2, 0.4, 0.5, 0.6, 0.8, 1.0}. An axis over labeler.* gives every cell its own oracle labeler.
# The sparse baseline the paper draws with it: the door-open sparse cells of main-metaworld.yaml.
name: accuracy
profile: paper
budget: 1000000
tasks: [door-open]
methods: [vlm-pbrs]
seeds: 20
axes:
  labeler.accuracy: [0.0, 0.2, 0.4, 0.5, 0.6, 0.8, 1.0]
labeler: {backend: oracle}
slurm: {time: "24:00:00", cpus_per_task: 8}
