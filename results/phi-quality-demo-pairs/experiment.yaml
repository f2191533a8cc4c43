name: phi-quality-demo-pairs
scale: 1.0
executor: local
spec: configs/experiments/phi-quality-demo-pairs.yaml
cells: 12
