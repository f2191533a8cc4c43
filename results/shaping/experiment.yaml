name: shaping
scale: 1.0
executor: local
spec: configs/experiments/shaping.yaml
cells: 18
