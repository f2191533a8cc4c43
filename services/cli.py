"""``vlm-pbrs``: every command `make` offers, as one console entry point that works from any directory.

    vlm-pbrs up [--profile cpu] [section.field=value …]        a run (services.up)
    vlm-pbrs down [--run NAME]                                 stop a run (services.down)
    vlm-pbrs experiment configs/experiments/cpu.yaml [...]     a sweep (experiments.run)
    vlm-pbrs plot --run runs/NAME | --experiment runs/EXP      a run's page, an experiment's report
    vlm-pbrs eval runs/NAME [--episodes N] [--video]           a run's policy evaluated again
    vlm-pbrs tasks [--check]                                   every task and its oracle rule
    vlm-pbrs label-study …                                     a labeler measured against the truth
    vlm-pbrs keep runs/EXP                                     an experiment's finished cells, to commit
    vlm-pbrs credentials --out DIR                             per-role credentials (deploy/security.md)

Each is the module's own command line (``vlm-pbrs <command> --help``). Paths are the caller's: run
folders are under ``run.runs_dir`` (default ``runs/``) of the directory the command runs in; the
profiles and specs come with the package (``configs``).
"""

from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "up": ("services.up", "cli"),
    "down": ("services.down", "main"),
    "experiment": ("experiments.run", "main"),
    "plot": ("experiments.run_plot", "main"),
    "eval": ("experiments.evaluate", "main"),
    "tasks": ("common.envs.catalog", "main"),
    "label-study": ("experiments.label_study", "main"),
    "keep": ("experiments.keep", "main"),
    "credentials": ("services.credentials", "main"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(__doc__.strip())
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        import difflib

        close = difflib.get_close_matches(command, COMMANDS, n=1)
        print(f"error: unknown command {command!r}" + (f" — did you mean {close[0]!r}?" if close else "")
              + f"; commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module, function = COMMANDS[command]
    sys.argv = [f"vlm-pbrs {command}", *rest]            # the module's argparse reads them, and names itself so
    code = getattr(importlib.import_module(module), function)()
    return int(code or 0)


if __name__ == "__main__":
    raise SystemExit(main())
