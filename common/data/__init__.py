"""What the run keeps in memory and on disk: the learner's replay buffer 𝓑 (``replay``: the ring, its
disk store and the full-buffer Φ relabel) and the potential trainer's image reservoir 𝓘 and preference
set 𝓓 (``preferences``)."""
