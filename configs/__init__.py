"""The project's configuration data, as a package so an installed copy finds it: the profiles (``cpu.yaml``,
``smoke.yaml``), the VLM families' sampling tables (``vlm/``), the prompt templates (``prompts/``) and the
experiment specs (``experiments/``). No code: ``common/config.py`` reads them from ``CONFIG_DIR``."""

from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent
