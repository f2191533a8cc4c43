# Smoke profile: the whole system in a couple of minutes (tests, and `make smoke`).
run:
  steps: 2000
  checkpoint_every_steps: 1000
env:
  image_size: 48
actors:
  count: 2
  chunk_steps: 25
sac:
  hidden: 64
  layers: 2
  replay_capacity: 1500        # smaller than the run, so the ring wraps and relabels wrap too
  replay_storage: memory       # paper profile: disk (common/config.py); the restart tests ask for disk
  batch_size: 64
  initial_exploration_steps: 400
  updates_per_step: 0.5
  policy_publish_every: 50
potential:
  label_every_steps: 300
  queries_per_round: 10
  reservoir_size: 1000
  updates_per_round: 10        # with potential.regimen=fixed only
  batch_size: 32
  channels: [8, 8, 16, 16]
eval:
  every_steps: 500
  episodes: 1
