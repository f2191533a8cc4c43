# Ablation of the loss (paper: "Ablation of Loss Function"): VLM-PBRS with the Bradley–Terry
# cross-entropy (Eq. 3) vs the MAE loss (Eq. 4) on the four Meta-World tasks; 5 seeds, 1M env steps.
name: loss
profile: paper
budget: 1000000
tasks: [button-press, window-open, drawer-open, door-open]
methods: [vlm-pbrs]
seeds: 5
axes:
  potential.loss: [ce, mae]
labeler: {backend: vllm, model: AIDC-AI/Ovis2-16B}
slurm:
  time: "24:00:00"
  cpus_per_task: 8
  labeler: {gres: "gpu:1", time: "72:00:00"}
