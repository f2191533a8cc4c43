name: phi-quality-demos-tol
scale: 1.0
executor: local
spec: configs/experiments/phi-quality-demos-tol.yaml
cells: 12
