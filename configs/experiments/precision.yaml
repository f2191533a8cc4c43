# Does SAC learn the same with its matmuls in bfloat16 (sac.matmul_precision=reduced, common/algo/sac.py)?
# SAC on the dense Meta-World reward of reach, CPU scale, one seed, exact fp32 against reduced.
#   make experiment SPEC=configs/experiments/precision.yaml
name: precision
profile: cpu
budget: 50000
tasks: [metaworld-reach-v3]
goals:
  metaworld-reach-v3: "Move the gripper to the goal position."   # a goal is required; dense SAC never reads it
methods: [dense]
seeds: [0]
axes:
  sac.matmul_precision: [ieee, reduced]
parallel: 2
