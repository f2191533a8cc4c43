# The paper's main comparison on Meta-World (Figure: results per environment): four tasks × the four
# methods, 5 seeds, 1M env steps, the paper's VLM for Meta-World (Ovis2-16B, vLLM on a GPU).
# One experiment shares one labeler, and the paper labels Meta-World and Kitchen with different VLMs:
# the Kitchen half is main-kitchen.yaml.
#   make experiment SPEC=configs/experiments/main-metaworld.yaml EXECUTOR=slurm ARGS="--partition gpu"
name: main-metaworld
profile: paper
budget: 1000000
tasks: [button-press, window-open, drawer-open, door-open]
methods: [sparse, dense, rl-vlm-f, vlm-pbrs]
seeds: 5
labeler: {backend: vllm, model: AIDC-AI/Ovis2-16B}
slurm:
  time: "24:00:00"
  cpus_per_task: 8
  labeler: {gres: "gpu:1", time: "72:00:00"}
