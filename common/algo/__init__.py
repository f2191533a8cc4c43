"""The learning algorithms: SAC (``sac``, its fast path ``sac_fast``), the preference model r_ψ and its
training (``preference``), potential-based shaping F = γΦ(s') − Φ(s) (``pbrs``), the label schedule
(``schedule``), the four methods (``methods``) and how well Φ orders progress (``phi_quality``).
No transport, no files: the cores call these."""
