# Φ quality with half of every label round's frames from 16 demo episodes, and a quarter of its pairs whole
# from one demo episode, the second frame within 8 steps of the first (potential.demo_pair_window, ours;
# docs/fidelity.md). Drawer-open's object phase stayed ranked backwards with half the frames from demos
# (results/phi-quality-demos-half): of a run's ~560 labelled pairs only ~1 % had both frames after the drawer
# started to move, so almost no label said which of two pulling frames is further along. Read against
# phi-quality-demos-half (the same pool, no whole pairs).
#   make experiment SPEC=configs/experiments/phi-quality-demo-window.yaml ARGS="--tasks drawer-open --seeds 1"
name: phi-quality-demo-window
profile: cpu
budget: 30000
tasks: [drawer-open, door-open, window-open, button-press]
methods: [vlm-pbrs]
seeds: [0, 1, 2]
overrides: {potential.demo_episodes: 16, potential.demo_share: 0.5, potential.demo_pair_share: 0.25,
            potential.demo_pair_window: 8}
labeler: {backend: oracle, accuracy: 1.0}
parallel: 1
