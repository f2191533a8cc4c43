"""Each label round in TensorBoard: its pairs as one image, and a table of labels, truth and answers.

Written by the potential trainer after every round (``runs/<run>/tensorboard/labels``, at the round's
env step) so a user can look at what the labeler saw and said while the run trains; ``make
show-labels`` draws the same from 𝓓 on disk, with the answer text beside each pair.

The image: one row per pair — image 1 | image 2 — and under each row a bar coloured by the label
against the oracle's rule on the privileged state: green right, red wrong, grey no preference or no
label, blue when the truth itself is "no preference". The truth is only shown here, never to a VLM.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common.labeling.oracle import NO_PREFERENCE, pair_truth

BAR = 4               # pixels of the verdict bar under each pair
COLOURS = {"right": (40, 180, 60), "wrong": (220, 40, 40), "none": (150, 150, 150), "tie": (60, 90, 220)}
NAMES = {0: "image 1", 1: "image 2", NO_PREFERENCE: "no preference"}


def verdict(label: int, parsed: bool, truth: int | None) -> str:
    if not parsed or label == NO_PREFERENCE:
        return "none"
    if truth is None:
        return "none"
    if truth == NO_PREFERENCE:
        return "tie"
    return "right" if label == truth else "wrong"


def round_grid(images0: np.ndarray, images1: np.ndarray, labels, parsed, truth, max_pairs: int = 20) -> np.ndarray:
    """(H, W, 3) uint8: the round's first ``max_pairs`` pairs, one per row, each with its verdict bar."""
    n = min(len(labels), max_pairs)
    h, w = images0.shape[1:3]
    out = np.full((n * (h + BAR + 2), 2 * w + 2, 3), 255, np.uint8)
    for k in range(n):
        y = k * (h + BAR + 2)
        out[y:y + h, :w] = images0[k]
        out[y:y + h, w + 2:] = images1[k]
        out[y + h:y + h + BAR] = COLOURS[verdict(int(labels[k]), bool(parsed[k]), truth[k])]
    return out


def round_table(labels, parsed, truth, answers, max_chars: int = 300) -> str:
    """Markdown: pair, label, truth, verdict, the start of the answer text."""
    rows = ["| pair | label | truth | | answer |", "|---|---|---|---|---|"]
    for k, y in enumerate(labels):
        text = (answers[k] if k < len(answers) else "").replace("|", "\\|").replace("\n", " ")[:max_chars]
        label = NAMES[int(y)] if parsed[k] else "no label"
        t = NAMES[truth[k]] if truth[k] is not None else "–"
        rows.append(f"| {k} | {label} | {t} | {verdict(int(y), bool(parsed[k]), truth[k])} | {text} |")
    return "\n".join(rows)


class RoundLog:
    """A TensorBoard writer for label rounds, opened at the first round (nothing written without one)."""

    def __init__(self, folder, same_state_tol: float | Sequence[float]):
        self.folder, self._writer, self.failed = folder, None, False
        self.same_state_tol = same_state_tol        # the run's labeler.same_state: the truth's verdicts

    def write(self, request, reply, env_step: int) -> None:
        if self.failed:
            return
        try:
            if self._writer is None:
                from torch.utils.tensorboard import SummaryWriter

                self._writer = SummaryWriter(str(self.folder))
            parsed = reply.parsed or [True] * len(reply.labels)
            truth = pair_truth(request.truth0, request.truth1, self.same_state_tol)
            grid = round_grid(request.images0, request.images1, reply.labels, parsed, truth)
            self._writer.add_image("labels/pairs", grid, env_step, dataformats="HWC")
            self._writer.add_text("labels/answers", round_table(reply.labels, parsed, truth, reply.answers), env_step)
            self._writer.flush()
        except Exception as e:           # a record of the labels must never stop the training
            import logging

            logging.getLogger("potential_trainer").warning("label rounds are not written to TensorBoard: %s", e)
            self.failed = True

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
