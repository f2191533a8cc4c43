"""Experiment specs: tasks × methods × ablation axes × seeds, as data (configs/experiments/<name>.yaml).

    name: main-comparison            # the folder runs/<name>/ (default: the file's stem)
    profile: paper                   # the config profile every cell starts from
    budget: 1000000                  # run.steps of every cell (× --scale)
    tasks: [button-press, door-open]
    goals:                           # optional: env.goal per task — required for a task outside the paper's table
      metaworld-coffee-button-v3: "Press the button on the coffee machine."
    methods: [sparse, dense, rl-vlm-f, vlm-pbrs]
    seeds: 5                         # a count (0..n-1) or a list
    axes:                            # optional: any config field → values; cells are their product
      labeler.accuracy: [0.6, 0.8, 1.0]
    overrides:                       # optional: config fields set in every cell
      actors.count: 4
    labeler: {backend: oracle}       # the shared labeler's settings (every run that uses labels asks it)
    parallel: 2                      # local executor: runs at once (default: what fits this machine)
    slurm: {partition: gpu, time: "24:00:00", account: lab, cpus_per_task: 8, extra: ["--qos=normal"],
            labeler: {gres: "gpu:1", time: "48:00:00"}}
    notes: free text (e.g. where the paper does not state a grid)

One cell is one run, in its own folder ``runs/<name>/<task>/<method>[/<axis>=<value>,...]/seed-<n>/``
with its resolved config and ``cell.json`` — any curve can be regenerated from the folder alone.
"""

from __future__ import annotations

import hashlib
import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from common.algo.methods import METHODS
from common.config import Config, ConfigError, load_config, read_yaml_mapping

SPEC_KEYS = {"name", "profile", "budget", "tasks", "goals", "methods", "seeds", "axes", "overrides", "labeler",
             "parallel", "slurm", "notes"}


class SpecError(ValueError):
    """A spec that cannot run: the message names the field."""


@dataclass(frozen=True)
class Cell:
    task: str
    method: str
    seed: int
    axes: tuple[tuple[str, Any], ...] = ()      # (config field, value), in the spec's order

    @property
    def path(self) -> Path:
        """The cell's folder inside the experiment's."""
        parts = [self.task, self.method]
        if self.axes:
            parts.append(",".join(f"{k}={_fmt(v)}" for k, v in self.axes))
        return Path(*parts, f"seed-{self.seed}")

    def label(self) -> str:
        return str(self.path)


@dataclass
class Spec:
    name: str
    profile: str
    budget: int
    tasks: list[str]
    methods: list[str]
    seeds: list[int]
    axes: dict[str, list[Any]] = field(default_factory=dict)
    goals: dict[str, str] = field(default_factory=dict)   # task -> env.goal of its cells
    overrides: dict[str, Any] = field(default_factory=dict)
    labeler: dict[str, Any] = field(default_factory=lambda: {"backend": "oracle"})
    parallel: int | None = None
    slurm: dict[str, Any] = field(default_factory=dict)
    notes: str = ""
    source: str = ""                     # the file it came from
    only_methods: list[str] | None = None   # run only these methods' cells (the others stay as they are)
    only_tasks: list[str] | None = None     # … these tasks' cells
    only_seeds: list[int] | None = None     # … these seeds' cells

    def cells(self) -> list[Cell]:
        grid = list(itertools.product(*self.axes.values())) if self.axes else [()]
        return [Cell(t, m, s, tuple(zip(self.axes, values)))
                for t in self.tasks for m in self.methods for values in grid for s in self.seeds]

    def selected(self) -> list[Cell]:
        """The cells this invocation runs: all, or those of ``only_methods``, ``only_tasks`` and ``only_seeds``."""
        return [c for c in self.cells()
                if (self.only_methods is None or c.method in self.only_methods)
                and (self.only_tasks is None or c.task in self.only_tasks)
                and (self.only_seeds is None or c.seed in self.only_seeds)]

    def cell_overrides(self, cell: Cell, scale: float) -> list[str]:
        """The ``section.field=value`` overrides that make ``cell``'s config (from the profile)."""
        out = [f"{k}={_yaml(v)}" for k, v in self.overrides.items()]
        out += [f"labeler.{k}={_yaml(v)}" for k, v in self.labeler.items()]
        if cell.task in self.goals:
            out.append(f"env.goal={self.goals[cell.task]}")
        out += [f"env.task={cell.task}", f"run.method={cell.method}", f"run.seed={cell.seed}",
                f"run.steps={scaled(self.budget, scale)}"]
        out += [f"{k}={_yaml(v)}" for k, v in cell.axes]
        return out

    def config(self, cell: Cell, scale: float, extra: list[str] = ()) -> Config:
        return load_config(self.profile, [], [*self.cell_overrides(cell, scale), *extra])

    def credentials(self, exp_dir: Path) -> Path | None:
        """The folder the experiment's cells, its shared labeler and the links between their routers log in
        with: ``<experiment>/.credentials`` (made once by ``prepare``), or the spec's own
        ``zenoh.credentials``; None when the spec opts out (``zenoh.auth: none``)."""
        if str(self.overrides.get("zenoh.auth", "credentials")) == "none":
            return None
        given = self.overrides.get("zenoh.credentials")
        return Path(str(given)).expanduser().resolve() if given else (Path(exp_dir) / ".credentials").resolve()

    def shares_labeler(self, cell: Cell) -> bool:
        """Cells that use labels ask the experiment's shared labeler — unless an axis varies the
        labeler itself (e.g. labeler.accuracy), then the cell runs its own."""
        return METHODS[cell.method].uses_labels and not any(k.startswith("labeler.") for k, _ in cell.axes)


def scaled(budget: int, scale: float) -> int:
    return max(1, int(round(budget * scale)))


def _computed(d: dict) -> dict:
    """A resolved config's dump without where it runs (name, folder, endpoints): what the run computes."""
    d = {k: dict(v) if isinstance(v, dict) else v for k, v in d.items() if k != "zenoh"}
    for k in ("name", "runs_dir", "folder"):
        d.get("run", {}).pop(k, None)
    for k in ("name", "external"):
        d.get("labeler", {}).pop(k, None)
    return d


def config_hash(cfg: Config) -> str:
    """Of what the run computes: the resolved config without where it runs (name, folder, endpoints)."""
    return hashlib.sha256(yaml.safe_dump(_computed(cfg.model_dump(mode="json")), sort_keys=True).encode()
                          ).hexdigest()[:16]


MISSING = object()      # an option one of two configs lacks (config_changes)


def config_changes(old: dict, new: Config) -> list[tuple[str, object, object]]:
    """The settings that differ between a cell's earlier config (its cell.yaml, as dumped) and ``new``, where
    the run computes: (key, old value, new value), ``MISSING`` for an option one side does not have."""
    changes: list[tuple[str, object, object]] = []

    def walk(a: object, b: object, key: str) -> None:
        if isinstance(a, dict) and isinstance(b, dict):
            for k in sorted(set(a) | set(b), key=str):
                walk(a.get(k, MISSING), b.get(k, MISSING), f"{key}.{k}" if key else str(k))
        elif a != b:
            changes.append((key, a, b))

    walk(_computed(old), _computed(new.model_dump(mode="json")), "")
    return changes


def change_text(change: tuple[str, object, object]) -> str:
    key, a, b = change
    return f"{key}: {'(none)' if a is MISSING else a} → {'(none)' if b is MISSING else b}"


def load_spec(path: str | Path) -> Spec:
    path = Path(path)
    raw = read_yaml_mapping(path, SpecError, "spec",
                            "a spec is a mapping (name, profile, budget, tasks, methods, seeds, ...)")
    unknown = set(raw) - SPEC_KEYS
    if unknown:
        raise SpecError(f"{path}: unknown field(s) {', '.join(sorted(unknown))}; valid: {', '.join(sorted(SPEC_KEYS))}")
    for need in ("budget", "tasks", "methods", "seeds"):
        if need not in raw:
            raise SpecError(f"{path}: {need} is missing")
    seeds = raw["seeds"]
    seeds = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
    goals = raw.get("goals") or {}
    if not isinstance(goals, dict) or not all(isinstance(g, str) and g.strip() for g in goals.values()):
        raise SpecError(f"{path}: goals is a mapping task -> goal sentence (non-empty text)")
    spec = Spec(name=str(raw.get("name") or path.stem), profile=str(raw.get("profile", "paper")),
                budget=int(raw["budget"]), tasks=[_task_name(t) for t in _as_list(raw["tasks"])], methods=list(_as_list(raw["methods"])),
                seeds=[int(s) for s in seeds], axes={k: list(_as_list(v)) for k, v in (raw.get("axes") or {}).items()},
                goals={_task_name(t): g.strip() for t, g in goals.items()},
                overrides=dict(raw.get("overrides") or {}), labeler=dict(raw.get("labeler") or {"backend": "oracle"}),
                parallel=raw.get("parallel"), slurm=dict(raw.get("slurm") or {}), notes=str(raw.get("notes", "")),
                source=str(path))
    check(spec)
    return spec


def check(spec: Spec) -> None:
    """Every cell's config must load: a bad task, method, axis or value is found before anything runs."""
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", spec.name):
        raise SpecError(f"name {spec.name!r}: letters, digits, '.', '_', '-' only")
    if spec.budget < 1 or not spec.seeds or not spec.tasks or not spec.methods:
        raise SpecError("budget must be >= 1, and tasks, methods and seeds non-empty")
    if len(set(spec.seeds)) != len(spec.seeds):
        raise SpecError(f"seeds repeat: {spec.seeds}")
    for key, values in spec.axes.items():
        if not values:
            raise SpecError(f"axes.{key}: no values")
    stray = sorted(set(spec.goals) - set(spec.tasks))
    if stray:
        raise SpecError(f"goals: {', '.join(stray)} not among the spec's tasks ({', '.join(spec.tasks)})")
    if any(k.startswith("env.goal") for k in [*spec.axes, *spec.overrides]) and spec.goals:
        raise SpecError("env.goal is set both in goals and in axes/overrides: give it once")
    for cell in spec.cells():
        try:
            spec.config(cell, 1.0)
        except ConfigError as e:
            raise SpecError(f"cell {cell.label()}: {e}") from None


def _task_name(task: Any) -> Any:
    """A task as a run names it: metaworld/<name>-v3 is metaworld-<name>-v3 (a cell's folder is
    <task>/<method>/...). An unknown name is left for ``check`` to report."""
    from common.envs import UnknownTask, task_spec

    try:
        return task_spec(task).name
    except UnknownTask:
        return task


def _as_list(v: Any) -> list:
    return v if isinstance(v, list) else [v]


def _fmt(v: Any) -> str:
    text = _yaml(v)
    return re.sub(r"[^A-Za-z0-9._+-]", "_", text)


def _yaml(v: Any) -> str:
    """A value as an override's right-hand side (YAML flow style, one line)."""
    if isinstance(v, str):
        return v
    return yaml.safe_dump(v, default_flow_style=True).strip().removesuffix("...").strip()
