name: phi-quality-demos-epochs
scale: 1.0
executor: local
spec: configs/experiments/phi-quality-demos-epochs.yaml
cells: 12
