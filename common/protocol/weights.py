"""Weights messages ↔ torch state dicts, and the checks a receiver makes before loading them.

A receiver (actor, evaluator, learner) keeps a template of its model — tensor names, shapes, dtypes —
and refuses any ``Weights`` message that does not match it or holds non-finite values. Pure logic:
no transport.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from common.protocol.messages import Weights

if TYPE_CHECKING:
    import torch
# torch is imported where a state dict is made, not here: the transport needs only the checks, and the
# launcher, router, labeler and ``down`` would otherwise each pay torch's import (~1.5 s of CPU) at start


WeightsTemplate = dict[str, tuple[tuple[int, ...], str]]   # tensor name -> (shape, dtype name)


def weights_template(state_dict: dict) -> WeightsTemplate:
    """What a receiver's model expects: names, shapes and dtypes of its state dict."""
    return {k: (tuple(v.shape), str(v.dtype).removeprefix("torch.")) for k, v in state_dict.items()}


def check_weights(msg: Weights, kind: str, template: WeightsTemplate | None) -> str | None:
    """Why ``msg`` cannot be loaded into the receiver's model, or None if it can."""
    if msg.kind != kind:
        return f"weights of kind {msg.kind!r} on the {kind} key"
    if template is None:
        return None
    if set(msg.tensors) != set(template):
        missing, extra = sorted(set(template) - set(msg.tensors)), sorted(set(msg.tensors) - set(template))
        return f"{kind} weights: tensor names differ (missing {missing[:3]}, unexpected {extra[:3]})"
    for name, (shape, dtype) in template.items():
        a = msg.tensors[name]
        if tuple(a.shape) != shape or a.dtype.name != dtype:
            return f"{kind} weights: {name} is {a.dtype.name}{list(a.shape)}, the model needs {dtype}{list(shape)}"
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            return f"{kind} weights: {name} has non-finite values"
    return None


def state_dict_of(msg: Weights) -> dict[str, torch.Tensor]:
    """The message's tensors as a state dict a model loads (copies: the message stays intact)."""
    import torch

    return {k: torch.from_numpy(np.array(v)) for k, v in msg.tensors.items()}


def tensors_of(state_dict: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    """A model's state dict as the arrays a ``Weights`` message carries (on the CPU)."""
    return {k: v.detach().cpu().numpy() for k, v in state_dict.items()}
