"""Prompt templates: the paper's appendix text word for word, goal insertion, custom templates."""

import re
from pathlib import Path

import pytest

from common.config import ConfigError, load_config
from common.envs import TASKS
from common.labeling.vlm.prompts import PROMPT_DIR, PromptLibrary, TemplateError, get_template, load_template

PAPER = Path(__file__).resolve().parents[2] / "shared" / "paper" / "vlm-pbrs.tex"


def _latex_box(tex: str, title: str) -> str:
    """The text of one prompttextbox, as the PDF shows it: ``\\\\`` is a line break, a blank line a
    paragraph, the red placeholders become the template's {image1}/{image2}/{goal}."""
    m = re.search(r"\\begin\{prompttextbox\}\[title=\\textbf\{" + re.escape(title) + r"\}\](.*?)\\end\{prompttextbox\}",
                  tex, re.S)
    assert m, title
    body = m.group(1)
    body = (body.replace(r"\textcolor{red}{[Image 1]}", "{image1}").replace(r"\textcolor{red}{[Image 2]}", "{image2}")
            .replace(r"\textcolor{red}{[task description]}", "{goal}"))
    paragraphs, cur = [], ""
    for raw in body.splitlines():
        line = raw.strip()
        if not line:
            if cur.strip():
                paragraphs.append(cur.strip())
            cur = ""
            continue
        broke = line.endswith("\\\\")
        line = line[:-2].rstrip() if broke else line
        cur += line + ("\n" if broke else " ")
    if cur.strip():
        paragraphs.append(cur.strip())
    return "\n\n".join(p.rstrip() for p in paragraphs)


@pytest.fixture(scope="module")
def paper_tex():
    if not PAPER.exists():
        pytest.skip(f"the paper source is not at {PAPER}")
    return PAPER.read_text()


def test_metaworld_template_is_the_papers_word_for_word(paper_tex):
    expected = _latex_box(paper_tex, "Meta-World Prompt Template")
    t = get_template("metaworld")
    assert t.system is None
    assert t.user == expected


def test_kitchen_template_is_the_papers_word_for_word(paper_tex):
    text = _latex_box(paper_tex, "Franka Kitchen Prompt Template")
    assert text.startswith("System:\n")
    system, user = text[len("System:\n"):].split("\n\nUser:\n")
    t = get_template("kitchen")
    assert t.system == system
    assert t.user == user


def test_templates_hold_the_key_sentences_even_without_the_paper():
    mw, kit = get_template("metaworld"), get_template("kitchen")
    assert mw.user.startswith("Consider the following two images:\nImage 1:\n{image1}\n\nImage 2:\n{image2}\n\n")
    assert "2. The goal is: {goal}. What is the difference" in mw.user
    assert mw.user.endswith("Conclude with 'the answer is' followed by the final solution.")
    assert kit.system.startswith("You are an intelligent vision-language assistant agent")
    assert kit.system.endswith("If the gripper is not visible in either image, label the pair as no difference.")
    assert kit.user.startswith("Goal description: {goal}\n\nConsider the following two images:")
    assert kit.user.endswith("Think step by step before answering.")
    assert kit.user.count("{goal}") == 2


def test_goal_is_inserted_and_images_sit_in_place():
    lib = PromptLibrary("auto")
    p = lib.render("drawer-open", "Open a drawer.")
    assert p.template == "metaworld" and p.system is None
    assert p.before == "Consider the following two images:\nImage 1:\n"
    assert p.between == "\n\nImage 2:\n"
    assert "2. The goal is: Open a drawer.. What is the difference" in p.after
    msgs = p.openai_messages("data:1", "data:2")
    assert [m["role"] for m in msgs] == ["user"]
    parts = msgs[0]["content"]
    assert [c["type"] for c in parts] == ["text", "image_url", "text", "image_url", "text"]
    assert parts[1]["image_url"]["url"] == "data:1" and parts[3]["image_url"]["url"] == "data:2"
    k = lib.render("microwave", "Open the microwave door.")
    assert k.template == "kitchen" and k.system.startswith("You are an intelligent")
    assert k.before.startswith("Goal description: Open the microwave door.\n\n")
    hf = k.hf_messages()
    assert [m["role"] for m in hf] == ["system", "user"]
    assert [c["type"] for c in hf[1]["content"]] == ["text", "image", "text", "image", "text"]
    flat = k.text_messages("<IMG>")
    assert flat[1]["content"].count("<IMG>") == 2 and "{goal}" not in flat[1]["content"]


def test_auto_picks_by_family_for_every_task():
    lib = PromptLibrary("auto")
    for name, spec in TASKS.items():
        assert lib.template_for(name).name == ("kitchen" if spec.family == "kitchen" else "metaworld")
    assert lib.template_for("some-other-task").name == "metaworld"     # generic fallback, logged
    assert PromptLibrary("kitchen").template_for("button-press").name == "kitchen"


def test_custom_template_by_path_keeps_other_braces(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text('system: "Goal: {goal}"\nuser: |-\n  A {image1} B {image2} answer as {"y": 0}\n')
    lib = PromptLibrary(str(f))
    p = lib.render("button-press", "Press a button.")
    assert p.system == "Goal: Press a button."
    assert (p.before, p.between, p.after) == ("A ", " B ", ' answer as {"y": 0}')
    assert p.digest != get_template("metaworld").digest
    cfg = load_config("paper", overrides=["labeler.backend=openai", "labeler.base_url=http://vlm:8000/v1", f"labeler.prompt_template={f}"])
    assert cfg.labeler.prompt_template == str(f)


@pytest.mark.parametrize("body,why", [
    ("user: 'only {image1} and {goal}'", "exactly once"),
    ("user: '{image2} then {image1} {goal}'", "before"),
    ("user: '{image1} {image1} {image2} {goal}'", "exactly once"),
    ("user: '{image1} {image2}'", "{goal}"),
    ("user: '{image1} {image2} {goal}'\nextra: 1", "unknown keys"),
    ("system: '{image1}'\nuser: '{image1} {image2} {goal}'", "not in 'system'"),
    ("- a list", "mapping"),
    ("user: [1, 2]", "non-empty text"),
    ("user: '{image1': broken", "cannot read"),
])
def test_bad_templates_are_refused_with_the_reason(tmp_path, body, why):
    f = tmp_path / "bad.yaml"
    f.write_text(body)
    with pytest.raises(TemplateError, match=re.escape(why)):
        load_template(f)


def test_config_names_the_field_for_a_missing_template():
    with pytest.raises(ConfigError, match="prompt_template"):
        load_config("paper", overrides=["labeler.backend=vllm", "labeler.prompt_template=/no/such/template.yaml"])
    with pytest.raises(ConfigError, match="shipped: kitchen, metaworld"):
        load_config("paper", overrides=["labeler.backend=openai", "labeler.base_url=http://vlm:8000/v1", "labeler.prompt_template=kichen"])
    # an oracle run (or one using an external labeler) does not read templates
    assert load_config("paper", overrides=["labeler.prompt_template=/elsewhere.yaml"]).labeler.backend == "oracle"


def test_shipped_templates_are_data_files():
    assert {p.stem for p in PROMPT_DIR.glob("*.yaml")} >= {"metaworld", "kitchen"}
