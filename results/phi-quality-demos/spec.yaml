# Φ quality with demo frames for labels (potential.demo_episodes, ours; docs/fidelity.md): phi-quality.yaml's
# cells (VLM-PBRS, oracle a = 1.0, cpu profile, 30k env steps) with 8 noisy scripted-expert episodes rendered by
# the trainer, a quarter of every label round's frames drawn from them (labels only, never SAC's replay). Read
# against results/phi-quality: the same task, seed and budget without them.
#   make experiment SPEC=configs/experiments/phi-quality-demos.yaml ARGS="--tasks door-open --seeds 0"
name: phi-quality-demos
profile: cpu
budget: 30000
tasks: [door-open, drawer-open, window-open, button-press]
methods: [vlm-pbrs]
seeds: [0, 1, 2]
overrides: {potential.demo_episodes: 8, potential.demo_share: 0.25}
labeler: {backend: oracle, accuracy: 1.0}
parallel: 1
