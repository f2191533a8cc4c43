# Φ quality with half of every label round's frames from 16 demo episodes (as phi-quality-demos-half) and an
# oracle that calls two frames the same state within 2 cm instead of 1 mm (labeler.same_state_tol: the paper
# says "the same state" and gives no tolerance; ours, docs/fidelity.md). At 1 mm the rule decides gripper
# gaps far below a pixel of the 84-pixel image: r_ψ fitted 0.57–0.64 of the quarter of gripper-decided labels
# with the smallest gaps (0.002–0.03) and 0.97–1.00 of the largest (experiments.pair_fit, drawer-open). Such
# labels are noise to r_ψ, and they grow as the policy's frames gather at the handle — where door-open seed 0's
# approach order fell live (0.97 at v7 → 0.73). Within 2 cm the pair is no preference, which r_ψ never trains
# on. Read against phi-quality-demos-half (the same pool, 1 mm).
#   make experiment SPEC=configs/experiments/phi-quality-demos-tol.yaml ARGS="--tasks door-open --seeds 0"
name: phi-quality-demos-tol
profile: cpu
budget: 30000
tasks: [door-open, drawer-open, window-open, button-press]
methods: [vlm-pbrs]
seeds: [0, 1, 2]
overrides: {potential.demo_episodes: 16, potential.demo_share: 0.5}
labeler: {backend: oracle, accuracy: 1.0, same_state_tol: 0.02}
parallel: 1
