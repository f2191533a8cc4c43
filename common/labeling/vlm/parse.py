"""The label from a VLM's single answer: "... the answer is y", y ∈ {0, 1, -1}.

Rules (the paper extracts y from one call, without a second LLM):
  * the phrase is "the answer is" (case-insensitive; "the final answer is" too), markdown emphasis
    (``*``, ``_``, ``` ` ```, ``~``), LaTeX wrappers (``$``, ``\\boxed{}``, ``\\text{}``), quotes,
    brackets, a colon and line breaks around the value are ignored; a trailing period is fine;
    unicode minus signs and dashes count as "-";
  * every occurrence followed by a number (signed, or negated: "not 0") is a conclusion;
    the LAST conclusion counts (occurrences followed by ordinary words — "the answer is clear" —
    are not conclusions and are skipped);
  * that conclusion must be exactly 0, 1 or -1, not part of a larger number ("10", "1.5", "01"),
    not negated ("the answer is not 0") and not a choice ("0 or 1", "1/2"); otherwise the answer
    holds NO LABEL — which is reported apart from -1 (no difference), never raised.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

_PHRASE = re.compile(r"\bthe\s+(?:final\s+)?answer\s+is\b", re.IGNORECASE)
# between the phrase and the value: spaces, a colon/equals, opening quotes or brackets
_LEAD = re.compile(r"""[\s:=："'“”‘’«»(\[{<]*""")
_DASHES = str.maketrans({"−": "-", "–": "-", "—": "-", "‐": "-", "‑": "-", "‒": "-", "﹣": "-", "－": "-"})
_STRIP = re.compile(r"[*_`~$]|\\(?:boxed|text|textbf|mathbf|mathrm)\b|\\[()\[\]]")
_VALUE = re.compile(r"(?P<neg>not\b)?\s*(?P<num>[+-]?\s?\d+(?:[.,]\d+)?)?", re.IGNORECASE)
_CHOICE = re.compile(r"\s*(?:or|and|/|,\s*or|-|to)\s*[+-]?\s?\d", re.IGNORECASE)

VALID = {"0": 0, "1": 1, "-1": -1}


@dataclass(frozen=True)
class ParseResult:
    label: int | None        # 0, 1, -1; None: the answer holds no label
    reason: str              # "ok", or why there is no label

    @property
    def parsed(self) -> bool:
        return self.label is not None


def _normalise(text: str) -> str:
    text = text.translate(_DASHES)
    return _STRIP.sub("", text)


def parse_label(answer: object) -> ParseResult:
    """The label in a VLM answer, or ``label=None`` with the reason. Never raises."""
    if not isinstance(answer, str):
        return ParseResult(None, f"answer is {type(answer).__name__}, not text")
    if not answer.strip():
        return ParseResult(None, "empty answer")
    text = _normalise(answer)
    conclusion: tuple[str, bool] | None = None     # (value text, negated)
    for m in _PHRASE.finditer(text):
        rest = text[m.end():]
        rest = rest[_LEAD.match(rest).end():]
        v = _VALUE.match(rest)
        if not v.group("num"):
            continue          # "the answer is clear", "the answer is not obvious": not a conclusion
        num = re.sub(r"\s", "", v.group("num") or "")
        after = rest[v.end():]
        if num and _CHOICE.match(after):
            num = f"{num}{_CHOICE.match(after).group(0).strip()}…"   # a choice, not one value
        conclusion = (num, bool(v.group("neg")))
    if conclusion is None:
        return ParseResult(None, "no 'the answer is' followed by a value")
    num, negated = conclusion
    if negated:
        return ParseResult(None, f"negated conclusion ('not {num}')" if num else "negated conclusion")
    if num not in VALID:
        return ParseResult(None, f"last conclusion is {num!r}, not 0, 1 or -1")
    return ParseResult(VALID[num], "ok")
