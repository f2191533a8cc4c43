# CPU profile: what `make up` uses on a machine without a GPU (2 cores here).
# Everything not named here keeps the paper's value (common/config.py says which table).
run:
  steps: 6000                  # a short demonstration budget; STEPS=80000 for a real CPU run
  checkpoint_every_steps: 5000
env:
  image_size: 84               # paper: 300 (Table 2); rendering dominates on the CPU
actors:
  count: 2
sac:
  replay_capacity: 100000      # paper: 200,000 (Table 3); 84 px images: ~2.1 GB
  replay_storage: disk         # memory-mapped in the run folder; a restarted learner keeps its replay
  batch_size: 256              # paper: 512 (Table 3)
  initial_exploration_steps: 2000   # paper: 10,000 (Table 3)
  relabel_batch: 512
potential:
  label_every_steps: 1000      # K; paper: 4000 (Table 2)
  reservoir_size: 10000
  updates_per_round: 50        # 𝒩_r with potential.regimen=fixed (the default, reference, trains by passes over 𝓓)
eval:
  every_steps: 2000
  episodes: 3
