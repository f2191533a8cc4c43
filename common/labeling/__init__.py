"""Labeling: a batch of image pairs in, labels y ∈ {0, 1, −1} out.

  backend     ``PairBatch``, ``Labels``, the ``LabelBackend`` interface and the paper's oracle backend
  oracle      the oracle's rule on the privileged truth (object-to-goal, then gripper-to-object) and its noise
  label_log   the trainer's record of every label it was given
  vlm/        the VLM backends (vLLM, OpenAI-compatible, transformers), prompts, parsing, the label cache

``make_backend(settings)`` picks the configured one.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from common.labeling.backend import LabelBackend, OracleBackend

if TYPE_CHECKING:
    from common.config import LabelerSettings


def make_backend(settings: LabelerSettings) -> LabelBackend:
    """The configured backend; VLM backends come behind the persistent label cache (common.labeling.vlm.cache)."""
    if settings.backend == "oracle":
        return OracleBackend(settings)
    from common.labeling.vlm import make_vlm_backend  # heavy imports only for VLM backends

    return make_vlm_backend(settings)
