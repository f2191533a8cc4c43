# The paper's main comparison on Franka Kitchen: three tasks × the four methods, 5 seeds, 1M env steps,
# the paper's VLM for Kitchen (Qwen3-VL-8B-Instruct, vLLM on a GPU). Meta-World: main-metaworld.yaml.
name: main-kitchen
profile: paper
budget: 1000000
tasks: [microwave, light-switch, top-burner]
methods: [sparse, dense, rl-vlm-f, vlm-pbrs]
seeds: 5
labeler: {backend: vllm, model: Qwen/Qwen3-VL-8B-Instruct}
slurm:
  time: "24:00:00"
  cpus_per_task: 8
  labeler: {gres: "gpu:1", time: "72:00:00"}
