"""Worked examples (docs/tasks.md, "Bring your own task")."""
