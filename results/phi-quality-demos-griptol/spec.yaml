# Φ quality with half of every label round's frames from 16 demo episodes (as phi-quality-demos-half) and an
# oracle whose gripper alone has a 2 cm tolerance (labeler.grip_tol; the object keeps labeler.same_state_tol's
# 1 mm; ours, docs/fidelity.md). phi-quality-demos-tol's one 2 cm for both keys ordered door-open's approach
# better on every seed and its object's phase worse on two of three (+0.50 → +0.31, +0.66 → −0.26): small
# moves of the door became the gripper's to decide. Here only the gripper's sub-pixel gaps (1 pixel of the
# 84-pixel image is 1.7 cm at the gripper) become no preference, which r_ψ never trains on; every pair whose
# object moved by more than 1 mm is still the object's. Read against phi-quality-demos-half (1 mm) and
# phi-quality-demos-tol (2 cm for both).
#   make experiment SPEC=configs/experiments/phi-quality-demos-griptol.yaml ARGS="--tasks door-open --seeds 0"
name: phi-quality-demos-griptol
profile: cpu
budget: 30000
tasks: [door-open, drawer-open, window-open, button-press]
methods: [vlm-pbrs]
seeds: [0, 1, 2]
overrides: {potential.demo_episodes: 16, potential.demo_share: 0.5}
labeler: {backend: oracle, accuracy: 1.0, grip_tol: 0.02}
parallel: 1
