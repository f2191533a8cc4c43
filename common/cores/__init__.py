"""Service cores: each service's logic as a plain object that takes and returns values.

A core knows nothing of processes, Zenoh, loops, timers or signals: it is given messages
(``ingest(chunk)``), asked for what to send (``credit()``, ``policy()``), and returns rejections
and metrics as values. The shell in ``services/<name>.py`` owns the transport and the loop and
wires the two together. So the protocol logic — replay-ratio accounting, credit, re-sends, label
rounds — is tested in milliseconds (tests/test_cores.py). No module here imports ``zenoh`` or
``common.bus.transport``.

  learner.LearnerCore           replay 𝓑, SAC on R', Φ relabel, the sync gate, evaluation snapshots, credit,
                                policy cadence
  actor.ChunkWriter             chunks, the outbox of unacknowledged ones, bounded lag, re-sends
  potential.TrainerCore         reservoir 𝓘, label rounds (Algorithm 1's schedule), 𝓓, r_ψ training
  labeler.LabelerCore           admission of label queries, batched answers, per-run statistics
  evaluator.eval_steps          the evaluation env steps (multiples of eval.every_steps, and the budget);
                                ``EvalSchedule`` (each once), ``evaluate``
  launcher                      what the launcher decides: the services a config starts, preflight, the
                                metrics record and gate, the budget clock, the outcome check, the summary
  video                         an evaluation episode as a video, with Φ and the reward beside it
"""
