name: phi-quality-demos-half
scale: 1.0
executor: local
spec: configs/experiments/phi-quality-demos-half.yaml
cells: 12
