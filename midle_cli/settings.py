"""The layered settings engine: defaults < TOML file < MIDLE_* environment < --set < named options.

Every value has a dotted key ``section.field``: the stage's own section (``simulate.episodes``),
``task.<constant>`` for the chosen task, ``learner.<constant>`` for the chosen learner. The
same keys work in a TOML file (``[simulate]`` / ``[task]`` / ``[learner]`` tables), in the
environment (``MIDLE_SIMULATE__EPISODES=100``, value parsed as JSON) and on the command line
(``--set task.beta=30``). An unknown key is a usage error that lists the valid keys. A settings
table inside a section takes one more dot: ``teach.mpc.horizon``, ``[teach.mpc]``, ``MIDLE_TEACH__MPC__HORIZON``. The
engine knows no stage: the stages' config classes (config.py) are handed to ``resolve_layers``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, NamedTuple, TypeVar

from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.coercion import apply, build_task, show_value
from midle_cli.errors import UsageError, require
from midle_cli.identity import recorded
from midle_cli.learners import LearnerConfig, learner_config
from midle_cli.tasks import DEFAULT_TASK, Task
from midle_cli.toml_file import load_toml

ENV_PREFIX = "MIDLE_"

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

C = TypeVar("C", bound="DataclassInstance")


@dataclass(frozen=True)
class Resolved(Generic[C]):
    """A stage's fully resolved configuration: its own settings (of its config class C), the task and the learner."""

    stage: C
    """The stage's config dataclass."""
    task: Task
    """The task, with every constant resolved."""
    learner: LearnerConfig | None
    """The learner (simulate only; None for the other stages)."""

    def as_dict(self, stage_name: str, every_key: bool = False) -> dict[str, Any]:
        """Plain, JSON-able form recorded in manifests; ``every_key`` (`midle config show`) keeps empty learner keys."""
        out: dict[str, Any] = {stage_name: dataclasses.asdict(self.stage)}
        out["task"] = TaskRecord.of(self.task).settings()
        if self.learner is not None:
            out["learner"] = self.learner.every_key() if every_key else self.learner.to_json()
        return out

    def identity(self, stage_name: str) -> dict[str, Any]:
        """What an artifact id hashes: ``as_dict`` with the stage's settings as they count (identity.recorded)."""
        return {**self.as_dict(stage_name), stage_name: recorded(self.stage)}


# ---------------------------------------------------------------------------------------
# Layers of values


def parse_set(items: list[str]) -> dict[str, Any]:
    """``--set key=value`` items (value as JSON, else a plain string) -> {key: value}."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"--set expects KEY=VALUE (e.g. task.beta=30), got '{item}'")
        out[key.strip()] = _parse_scalar(raw.strip())
    return out


def _parse_scalar(raw: str) -> Any:
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw
    except (RecursionError, ValueError):  # JSON nested thousands deep, or an integer of over 4300 digits
        raise UsageError(f"the value {raw[:40]!r}... is nested too deep or holds an integer too long to read "
                         "(over 4300 digits); fix: give a plain number, string or short list") from None


def read_toml(path: Path) -> dict[str, Any]:
    """A TOML config file flattened to dotted keys."""
    data = load_toml(path, "config file", "give an existing --config FILE")
    flat: dict[str, Any] = {}
    for section, table in data.items():
        require(isinstance(table, dict), f"config file {path}: '{section}'", "a [table] of settings", "a value")
        for key, value in table.items():
            flat[f"{section}.{key}"] = value
    return flat


def read_env(env: Mapping[str, str], sections: frozenset[str] | set[str] = frozenset()) -> dict[str, Any]:
    """MIDLE_SECTION__KEY variables -> {section.key: value}.

    A variable that names one of ``sections`` with a single underscore (MIDLE_SIMULATE_EPISODES) is a UsageError, not
    silently ignored: it was meant as a setting.
    """
    out: dict[str, Any] = {}
    for name, raw in env.items():
        if name.startswith(ENV_PREFIX) and "__" in name:
            section, _, key = name[len(ENV_PREFIX) :].partition("__")
            out[f"{section.lower()}.{key.lower().replace('__', '.')}"] = _parse_scalar(raw)
        elif name.startswith(ENV_PREFIX) and (meant := _single_underscore(name, sections)):
            raise UsageError(f"environment variable {name} is not read: a setting's variable puts two underscores between section and "
                             f"key; fix: rename it {meant}")
    return out


def _single_underscore(name: str, sections: frozenset[str] | set[str]) -> str | None:
    """MIDLE_SECTION__KEY for a MIDLE_SECTION_KEY variable naming a known section, else None."""
    rest = name[len(ENV_PREFIX):].lower()
    section = next((s for s in sorted(sections, key=len, reverse=True) if rest.startswith(s + "_") and len(rest) > len(s) + 1), None)
    return f"{ENV_PREFIX}{section.upper()}__{name[len(ENV_PREFIX) + len(section) + 1:]}" if section else None


def _split(layer: Mapping[str, Any], stage: str, configs: Mapping[str, type]) -> dict[str, dict[str, Any]]:
    """{section.key: v} -> {section: {key: v}}, rejecting sections that cannot apply."""
    known = {stage, "task", "learner"} | set(configs)
    out: dict[str, dict[str, Any]] = {}
    for dotted, value in layer.items():
        section, sep, key = dotted.partition(".")
        if not sep or not key:
            raise UsageError(f"setting '{dotted}' must be SECTION.KEY (e.g. task.beta)")
        if section not in known:
            raise UsageError(f"unknown section '{section}' in '{dotted}'; valid sections: {', '.join(sorted(known))}")
        out.setdefault(section, {})[key] = value
    return out


def resolve_layers(
    stage: str,
    configs: Mapping[str, type],
    *,
    flags: Mapping[str, Any] | None = None,
    sets: list[str] | None = None,
    config_file: Path | None = None,
    env: Mapping[str, str] | None = None,
    uses_learner: bool = True,
    task_base: TaskRecord | None = None,
    task_file: Path | None = None,
) -> Resolved[Any]:
    """Resolve a stage's configuration from all layers (defaults < file < env < --set < flags).

    Args:
        stage: the stage name (a key of ``configs``).
        configs: every stage's config class by name (a setting of another stage is checked against its class).
        flags: ``{section.key: value}`` from named CLI flags; None values are ignored.
        sets: ``--set key=value`` items.
        config_file: an optional TOML file.
        env: the environment (defaults to os.environ).
        uses_learner: whether the stage has a learner section.
        task_base: the task (name and constants) to start from instead of the stage's
            ``task`` setting with its defaults, e.g. the task recorded in a demos artifact.
        task_file: a task file (TOML, the linear task's constants): the task, instead of ``--task`` or ``task_base``.
    """
    if stage not in configs:
        raise UsageError(f"unknown stage '{stage}'; valid stages: {', '.join(configs)}")
    env = os.environ if env is None else env
    if config_file is None and env.get("MIDLE_CONFIG"):
        config_file = Path(env["MIDLE_CONFIG"])
    layers = [read_toml(config_file) if config_file else {}, read_env(env, {stage, "task", "learner"} | set(configs)),
              parse_set(sets or [])]
    named = {k: v for k, v in (flags or {}).items() if v is not None}
    merged: dict[str, dict[str, Any]] = {}
    origins = (f"config file {config_file}", "environment (MIDLE_* variables)", "--set", "options")
    for origin, layer in zip(origins, (*layers, named)):
        try:
            for section, values in _split(layer, stage, configs).items():
                if section in configs:  # a bad key or type is reported with the layer it came from
                    apply(section, configs[section](), values)
                merged.setdefault(section, {}).update(values)
        except UsageError as exc:
            raise UsageError(f"{origin}: {exc}" if origin not in ("--set", "options") else str(exc)) from None
    stage_cfg = apply(stage, configs[stage](), merged.get(stage, {}))
    stage_cfg.validate()
    if task_file is not None:
        from midle_cli.taskfile import file_task

        stage_cfg, task = file_task(stage, stage_cfg, task_file, named, merged.get("task", {}))
    elif task_base is not None:
        task = task_base.build(merged.get("task", {}))
    else:
        # fit, teach and evaluate leave their task unset (their input artifact's); without one, the default task's constants
        task = build_task(getattr(stage_cfg, "task", None) or DEFAULT_TASK, merged.get("task", {}))
    learner = None
    if uses_learner:
        learner_values = dict(merged.get("learner", {}))
        name = learner_values.pop("name", None)
        if name is not None and not isinstance(name, str):
            raise UsageError(f"learner.name: expected a string, got {show_value(name)}")
        defaults = learner_config(task, name)
        unknown = sorted(set(learner_values) - set(defaults.every_key()))  # a family's config may hold keys it does not read
        if unknown:
            raise UsageError(f"unknown setting 'learner.{unknown[0]}' for learner '{defaults.name}'; valid keys: "
                             + ", ".join(f"learner.{k}" for k in defaults.every_key()))
        learner = apply("learner", defaults, learner_values)
        learner.validate(task)
    elif merged.get("learner"):
        raise UsageError(f"stage {stage} has no learner settings; remove the learner.* keys")
    return Resolved(stage_cfg, task, learner)


class Layers(NamedTuple):
    """Where a stage's settings come from besides its defaults and its input artifacts (see ``resolve_layers``)."""

    flags: Mapping[str, Any] = {}
    """``{section.key: value}`` from named options; None values are ignored."""
    sets: tuple[str, ...] = ()
    """``--set key=value`` items."""
    config_file: Path | None = None
    """A TOML file of settings; None: MIDLE_CONFIG, else none."""
    env: Mapping[str, str] | None = None
    """The environment; None: os.environ."""
    task_file: Path | None = None
    """A task file (the linear task's constants), the task instead of --task or the input artifact's."""
