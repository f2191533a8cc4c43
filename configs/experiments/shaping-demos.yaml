# The shaping experiment's VLM-PBRS arm with half of every label round's frames from 16 demo episodes
# (potential.demo_episodes, ours; docs/fidelity.md): the Φ that came nearest the Φ-quality target
# (results/phi-quality-demos-half) against the same sparse and pbrs-truth cells. The axis names the arm
# (vlm-pbrs potential.demo_episodes=16), so its group stays apart from shaping's own vlm-pbrs; read both
# with one report:
#   make experiment SPEC=configs/experiments/shaping-demos.yaml ARGS="--tasks button-press --seeds 0"
#   python -m experiments.report runs/shaping --also runs/shaping-demos
name: shaping-demos
profile: cpu
budget: 100000
tasks: [button-press, drawer-open]
methods: [vlm-pbrs]
seeds: [0, 1, 2]
axes: {potential.demo_episodes: [16]}
overrides: {potential.demo_share: 0.5}
labeler: {backend: oracle, accuracy: 1.0}
parallel: 1
