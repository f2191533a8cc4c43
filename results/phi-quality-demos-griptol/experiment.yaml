name: phi-quality-demos-griptol
scale: 1.0
executor: local
spec: configs/experiments/phi-quality-demos-griptol.yaml
cells: 12
