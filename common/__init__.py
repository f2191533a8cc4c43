"""The library the services are built from, by domain (lower packages never import higher ones; nothing
here imports ``services/`` or ``experiments/``; tests/test_import_graph.py checks both):

  envs/       every task behind ``TaskEnv``: the task table, one backend per family, rendering, experts
  labeling/   a batch of image pairs in, labels out: the oracle and the VLM backends
  algo/       SAC, the preference model r_ψ, shaping (Φ, F), the label schedule, the methods
  protocol/   the messages, the key expressions and who may publish what
  config.py   the run's settings (profiles, validation)
  runtime.py  what every service process shares: signals, exit codes, the run folder
  durable.py  writes that survive a crash or a full disk
  bus/        the Zenoh session and its credentials
  data/       the replay buffer 𝓑, the reservoir 𝓘 and the preference set 𝓓
  cores/      each service's logic as a plain object (no transport), and the launcher's decisions
"""
