# Φ quality with half of every label round's frames from demo episodes (potential.demo_share=0.5, ours;
# docs/fidelity.md), 16 of them: the live counterpart of the offline finding (experiments.phi_offline
# --expert-every 2, door-open seed 1: ρ 0.93 of a 0.99 ceiling after 11 rounds, the object's phase +0.78),
# where a pair has both frames from the pool one time in four, one of them half the time. Read against
# phi-quality-demos (a quarter of the frames), phi-quality-demo-pairs and phi-quality (none).
#   make experiment SPEC=configs/experiments/phi-quality-demos-half.yaml ARGS="--tasks door-open --seeds 1"
name: phi-quality-demos-half
profile: cpu
budget: 30000
tasks: [door-open, drawer-open, window-open, button-press]
methods: [vlm-pbrs]
seeds: [0, 1, 2]
overrides: {potential.demo_episodes: 16, potential.demo_share: 0.5}
labeler: {backend: oracle, accuracy: 1.0}
parallel: 1
