# Φ quality with demo frames and whole demo pairs for labels (potential.demo_pair_share, ours;
# docs/fidelity.md): phi-quality-demos.yaml's cells with, besides a quarter of the frames one by one, a quarter
# of every round's pairs drawn whole from the demo pool, so labels also order two frames of the object's own
# phase. Read against results/phi-quality-demos (frames only) and results/phi-quality (no demos).
#   make experiment SPEC=configs/experiments/phi-quality-demo-pairs.yaml ARGS="--tasks door-open --seeds 1"
name: phi-quality-demo-pairs
profile: cpu
budget: 30000
tasks: [door-open, drawer-open, window-open, button-press]
methods: [vlm-pbrs]
seeds: [0, 1, 2]
overrides: {potential.demo_episodes: 8, potential.demo_share: 0.25, potential.demo_pair_share: 0.25}
labeler: {backend: oracle, accuracy: 1.0}
parallel: 1
