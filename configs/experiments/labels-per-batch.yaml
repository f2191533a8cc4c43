# Ablation of the number of labels per batch M (paper: "Ablation of Number of VLM Preference Labels"):
# VLM-PBRS on the four Meta-World tasks with M ∈ {5, 10, 20, 40}; 5 seeds, 1M env steps, Ovis2-16B.
name: labels-per-batch
profile: paper
budget: 1000000
tasks: [button-press, window-open, drawer-open, door-open]
methods: [vlm-pbrs]
seeds: 5
axes:
  potential.queries_per_round: [5, 10, 20, 40]
labeler: {backend: vllm, model: AIDC-AI/Ovis2-16B}
slurm:
  time: "24:00:00"
  cpus_per_task: 8
  labeler: {gres: "gpu:1", time: "72:00:00"}
