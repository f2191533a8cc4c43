name: shaping-30k
scale: 1.0
executor: local
spec: configs/experiments/shaping-30k.yaml
cells: 6
