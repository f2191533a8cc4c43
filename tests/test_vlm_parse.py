"""Label extraction from a single VLM answer: a corpus of realistic and adversarial answers."""

import pytest

from common.labeling.vlm.parse import parse_label

NONE = None   # "no label"

LONG_MW = """1. Common elements: both images show a Sawyer robot arm over a wooden table with a red button box.
2. The goal is: Press a button.. In Image 1 the gripper is far above the button; in Image 2 the
gripper touches the red button and it appears pressed in.
3. The goal is better achieved in Image 2. Therefore, the answer is 1."""

LONG_KITCHEN = """Let me think step by step.

**Common elements:** a kitchen with a microwave on the left, a kettle and the stove with four knobs.

**Differences:** In Image 1 the microwave door is closed and the gripper is near the kettle. In
Image 2 the door is still closed but the gripper is on the microwave handle.

The target object is in the same state in both images, so the label depends on the gripper:
the gripper is closer to the microwave in Image 2.

**The answer is 1.**"""

CORPUS = [
    # --- plain conclusions
    (LONG_MW, 1),
    (LONG_KITCHEN, 1),
    ("The goal is better achieved in Image 1, so the answer is 0.", 0),
    ("Both images look identical with respect to the drawer. The answer is -1.", -1),
    ("the answer is 1", 1),
    ("THE ANSWER IS 0!", 0),
    ("The answer is: 1", 1),
    ("The answer is:\n\n1", 1),
    ("Final answer: the answer is -1", -1),
    ("The final answer is 0.", 0),
    # --- markdown, LaTeX, quotes, brackets
    ("**The answer is 1**", 1),
    ("The answer is **-1**.", -1),
    ("the **answer** is _0_", 0),
    ("The answer is `1`.", 1),
    ("The answer is $1$.", 1),
    ("The answer is $\\boxed{-1}$", -1),
    ("Thus the answer is \\(0\\).", 0),
    ("The answer is '0'.", 0),
    ('The answer is "1".', 1),
    ("The answer is (1).", 1),
    ("The answer is [0]", 0),
    ("The answer is:\n```\n1\n```", 1),
    ("The answer is **1.**", 1),
    # --- signs and dashes
    ("The answer is −1.", -1),           # unicode minus
    ("The answer is –1", -1),            # en dash
    ("The answer is - 1.", -1),
    # --- several occurrences: the last conclusion counts
    ("If Image 1 were closer the answer is 0, but the gripper is nearer in Image 2, so the answer is 1.", 1),
    ("<think>maybe the answer is 1 ... no.</think> The answer is 0.", 0),
    ("The answer is 1. I hope the answer is clear.", 1),          # a non-conclusion after it is skipped
    ("At first glance the answer is 0; looking again, the answer is not 0. The answer is 1.", 1),
    ("The answer is 0 ... wait, actually the answer is 2.", NONE),   # last conclusion invalid
    # --- trailing text after the value
    ("The answer is 1 (Image 2 is better).", 1),
    ("The answer is 0, because the drawer is open in Image 1.", 0),
    ("The answer is -1 (no difference).", -1),
    ("the answer is 1</s>", 1),
    ("The answer is\u00a01", 1),          # non-breaking space
    # --- adversarial: no label
    ("", NONE),
    ("   \n ", NONE),
    ("Image 2 is better.", NONE),
    ("Answer: 1", NONE),
    ("The answer is Image 2.", NONE),              # not 0/1/-1 — and must NOT read as 2 → 1
    ("The answer is image 1", NONE),               # must NOT read as label 1
    ("The answer is 2.", NONE),
    ("The answer is 10.", NONE),                   # must not read as 1
    ("The answer is 01", NONE),
    ("The answer is 1.5", NONE),
    ("The answer is 0.5.", NONE),
    ("The answer is +1", NONE),
    ("The answer is 0 or 1.", NONE),               # a choice, not a conclusion
    ("The answer is 1/2", NONE),
    ("The answer is not 0.", NONE),                # negated
    ("The answer is one.", NONE),
    ("Conclude with 'the answer is' followed by the final solution.", NONE),   # echoing the prompt
    ("the answer is", NONE),
    ("th answer is 1", NONE),
    ("!!@@##$$%%^^&&**(())", NONE),
    ("ĠĠ\x0bQ\x05�S\x1fE�E�\x7f� the answr iz 1", NONE),   # random-model noise
]


@pytest.mark.parametrize("answer,expected", CORPUS, ids=[f"{i:02d}" for i in range(len(CORPUS))])
def test_parser_corpus(answer, expected):
    r = parse_label(answer)
    assert r.label == expected, (answer, r)
    assert r.parsed == (expected is not None)
    if expected is None:
        assert r.reason != "ok"


def test_corpus_is_big_enough_and_mixed():
    assert len(CORPUS) >= 30
    labels = [y for _, y in CORPUS]
    assert {0, 1, -1, None} <= set(labels)
    assert labels.count(None) >= 15


@pytest.mark.parametrize("value", [None, 1, 1.0, b"the answer is 1", ["the answer is 1"], {"a": 1}])
def test_non_text_is_no_label_never_a_crash(value):
    r = parse_label(value)
    assert r.label is None and "not text" in r.reason


def test_very_long_answer_with_the_label_at_the_end():
    text = "The gripper moves. " * 20_000 + "So the answer is -1."
    assert parse_label(text).label == -1
