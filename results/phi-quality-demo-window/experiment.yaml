name: phi-quality-demo-window
scale: 1.0
executor: local
spec: configs/experiments/phi-quality-demo-window.yaml
cells: 12
