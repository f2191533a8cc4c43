"""Prompt templates: data files in ``configs/prompts/``, the goal text inserted, two image slots.

A template is a YAML file with ``system`` (text or null) and ``user`` (text). ``{goal}`` is
replaced by the goal description; ``{image1}`` and ``{image2}`` (each exactly once in ``user``,
Image 1 first) mark where the images go. Nothing else is interpreted: other braces are sent as
they are. The two shipped templates are the paper's appendix templates word for word:
``metaworld`` (single stage, no system prompt) and ``kitchen`` (with its system prompt).

``labeler.prompt_template`` picks one: ``auto`` (by the task's family: Meta-World tasks get
``metaworld``, Franka Kitchen tasks ``kitchen``), a shipped name, or a path to your own file.

A rendered ``Prompt`` carries only the goal text and the template — never any privileged state.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import yaml

from configs import CONFIG_DIR

PROMPT_DIR = CONFIG_DIR / "prompts"
GOAL, IMAGE1, IMAGE2 = "{goal}", "{image1}", "{image2}"
# Fetch and a user's env (not in the paper): the generic single-stage template
FAMILY_TEMPLATE = {"metaworld": "metaworld", "kitchen": "kitchen", "fetch": "metaworld", "user": "metaworld"}
FALLBACK_TEMPLATE = "metaworld"     # for a task this build does not know (the generic single-stage one)

log = logging.getLogger("labeler.prompts")


class TemplateError(ValueError):
    """A template file that cannot be used, with the reason."""


@dataclass(frozen=True)
class Template:
    name: str
    system: str | None
    user: str
    source: str

    @property
    def digest(self) -> str:
        """Content hash of the template text (system + user); part of every cache key."""
        return hashlib.sha256(json.dumps([self.system, self.user]).encode()).hexdigest()[:16]

    def render(self, goal: str) -> "Prompt":
        if not isinstance(goal, str) or not goal.strip():
            raise ValueError("the goal description is empty")
        user = self.user.replace(GOAL, goal)
        before, rest = user.split(IMAGE1)
        between, after = rest.split(IMAGE2)
        system = self.system.replace(GOAL, goal) if self.system is not None else None
        return Prompt(system=system, before=before, between=between, after=after,
                      template=self.name, digest=self.digest)


@dataclass(frozen=True)
class Prompt:
    """A filled template: ``before`` + Image 1 + ``between`` + Image 2 + ``after``."""

    system: str | None
    before: str
    between: str
    after: str
    template: str
    digest: str

    def user_text(self, image1: str = "[Image 1]", image2: str = "[Image 2]") -> str:
        """The user message as one string, each image replaced by a marker (a model's placeholder token)."""
        return f"{self.before}{image1}{self.between}{image2}{self.after}"

    def openai_messages(self, url1: str, url2: str) -> list[dict]:
        """OpenAI chat-completions messages; images as ``image_url`` parts (data URLs), in place."""
        content = [_text(self.before), {"type": "image_url", "image_url": {"url": url1}},
                   _text(self.between), {"type": "image_url", "image_url": {"url": url2}}, _text(self.after)]
        return self._with_system([{"role": "user", "content": [c for c in content if c is not None]}])

    def hf_messages(self) -> list[dict]:
        """Messages for a Hugging Face processor's chat template (``{"type": "image"}`` parts, in place)."""
        content = [_text(self.before), {"type": "image"}, _text(self.between), {"type": "image"}, _text(self.after)]
        system = None if self.system is None else [{"type": "text", "text": self.system}]
        msgs = [{"role": "user", "content": [c for c in content if c is not None]}]
        return msgs if system is None else [{"role": "system", "content": system}, *msgs]

    def text_messages(self, placeholder: str) -> list[dict]:
        """String-content messages with the model's image placeholder in place (vLLM prompt building)."""
        return self._with_system([{"role": "user", "content": self.user_text(placeholder, placeholder)}])

    def _with_system(self, msgs: list[dict]) -> list[dict]:
        return msgs if self.system is None else [{"role": "system", "content": self.system}, *msgs]


def _text(s: str) -> dict | None:
    return {"type": "text", "text": s} if s else None


def load_template(path: str | Path) -> Template:
    """Read and check a template file; raise TemplateError naming the file and the problem."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as e:
        raise TemplateError(f"cannot read prompt template {path}: {e}") from None
    if not isinstance(data, dict):
        raise TemplateError(f"prompt template {path}: top level must be a mapping with 'user' (and 'system')")
    unknown = set(data) - {"name", "system", "user"}
    if unknown:
        raise TemplateError(f"prompt template {path}: unknown keys {sorted(unknown)} (allowed: name, system, user)")
    user, system = data.get("user"), data.get("system")
    if not isinstance(user, str) or not user.strip():
        raise TemplateError(f"prompt template {path}: 'user' must be non-empty text")
    if system is not None and not isinstance(system, str):
        raise TemplateError(f"prompt template {path}: 'system' must be text or null")
    for slot in (IMAGE1, IMAGE2):
        n = user.count(slot)
        if n != 1:
            raise TemplateError(f"prompt template {path}: 'user' must contain {slot} exactly once (has {n})")
        if system is not None and slot in system:
            raise TemplateError(f"prompt template {path}: images go in 'user', not in 'system'")
    if user.index(IMAGE1) > user.index(IMAGE2):
        raise TemplateError(f"prompt template {path}: {IMAGE1} must come before {IMAGE2}")
    if GOAL not in user and GOAL not in (system or ""):
        raise TemplateError(f"prompt template {path}: neither 'user' nor 'system' contains {GOAL}")
    return Template(name=str(data.get("name") or path.stem), system=system, user=user, source=str(path))


@lru_cache(maxsize=64)
def _load_cached(path: str, mtime: float) -> Template:
    return load_template(path)


def template_path(choice: str) -> Path:
    """Where a ``labeler.prompt_template`` value (other than ``auto``) points."""
    shipped = PROMPT_DIR / f"{choice}.yaml"
    if "/" not in choice and not choice.endswith((".yaml", ".yml")) and shipped.exists():
        return shipped
    return Path(choice).expanduser()


def get_template(choice: str) -> Template:
    path = template_path(choice)
    try:
        mtime = path.stat().st_mtime
    except OSError as e:
        raise TemplateError(f"prompt template {choice!r}: {e}; shipped: "
                            f"{', '.join(sorted(p.stem for p in PROMPT_DIR.glob('*.yaml')))}") from None
    return _load_cached(str(path), mtime)


def check_choice(choice: str) -> None:
    """Config-time check of ``labeler.prompt_template`` (raises TemplateError)."""
    if choice == "auto":
        for name in set(FAMILY_TEMPLATE.values()):
            get_template(name)
    else:
        get_template(choice)


class PromptLibrary:
    """Template for (task, goal): ``auto`` by the task's family, else the one chosen."""

    def __init__(self, choice: str = "auto"):
        self.choice = choice
        check_choice(choice)
        self._warned: set[str] = set()

    def template_for(self, task: str) -> Template:
        if self.choice != "auto":
            return get_template(self.choice)
        from common.envs import UnknownTask, is_user_task, task_spec

        if is_user_task(task):              # a user's own env: its spec lives in its run's config
            return get_template(FAMILY_TEMPLATE["user"])
        try:
            spec = task_spec(task)          # the paper's seven, metaworld-<name>-v3, fetch-<name>-v4
        except UnknownTask:
            spec = None
        if spec is None:
            if task not in self._warned:
                self._warned.add(task)
                log.warning("task %r is not one of this build's tasks: using the %r template",
                            task, FALLBACK_TEMPLATE)
            return get_template(FALLBACK_TEMPLATE)
        return get_template(FAMILY_TEMPLATE.get(spec.family, FALLBACK_TEMPLATE))

    def render(self, task: str, goal: str) -> Prompt:
        return self.template_for(task).render(goal)
