name: phi-quality
scale: 1.0
executor: local
spec: configs/experiments/phi-quality.yaml
cells: 12
