# Φ quality with half of every label round's frames from 16 demo episodes (as phi-quality-demos-half) and
# up to 30 passes over 𝓓 a round instead of the reference's 10 (potential.max_epochs; RL-VLM-F's
# reward_update=10 on Meta-World, docs/fidelity.md). With demos, r_ψ's training accuracy on perfect labels
# stayed at 0.78–0.87 on every door-open and drawer-open seed, and the early stop at 0.97 never fired:
# every round ran its 10 passes. Does r_ψ underfit the rare labels inside the object's phase? Read against
# phi-quality-demos-half (the same pool, 10 passes).
#   make experiment SPEC=configs/experiments/phi-quality-demos-epochs.yaml ARGS="--tasks drawer-open --seeds 1"
name: phi-quality-demos-epochs
profile: cpu
budget: 30000
tasks: [drawer-open, door-open, window-open, button-press]
methods: [vlm-pbrs]
seeds: [0, 1, 2]
overrides: {potential.demo_episodes: 16, potential.demo_share: 0.5, potential.max_epochs: 30}
labeler: {backend: oracle, accuracy: 1.0}
parallel: 1
