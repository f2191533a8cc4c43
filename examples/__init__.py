"""Worked examples (README, "Bring your own task")."""
