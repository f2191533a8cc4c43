name: phi-quality-demos
scale: 1.0
executor: local
spec: configs/experiments/phi-quality-demos.yaml
cells: 12
