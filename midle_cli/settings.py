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
import math
import os
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, NamedTuple, TypeVar

import tomllib

from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.errors import UsageError
from midle_cli.learners import LearnerConfig, learner_config
from midle_cli.setting_tables import split_tables
from midle_cli.tasks import DEFAULT_TASK, Task, task_class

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
        """Plain, JSON-able form used for ids and manifests; ``every_key`` (`midle config show`) keeps empty learner keys."""
        out: dict[str, Any] = {stage_name: dataclasses.asdict(self.stage)}
        out["task"] = TaskRecord.of(self.task).settings()
        if self.learner is not None:
            out["learner"] = dataclasses.asdict(self.learner) if every_key else self.learner.to_json()
        return out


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


def load_toml(path: Path, what: str, missing_fix: str) -> dict[str, Any]:
    """Parse a TOML file; a missing, unreadable or malformed file is a UsageError naming it."""
    if path.exists() and not path.is_file() and not path.is_dir():  # opening a FIFO would wait for a writer forever
        raise UsageError(f"{what} {path} is not a regular file (a FIFO, socket or device); fix: give a TOML file")
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise UsageError(f"{what} {path} does not exist; fix: {missing_fix}") from None
    except IsADirectoryError:
        raise UsageError(f"{what} {path} is a directory; fix: give a TOML file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"{what} {path} is not valid TOML ({exc}); fix: check its syntax") from None
    except (RecursionError, ValueError):  # tables or arrays nested thousands deep, an integer of over 4300 digits
        raise UsageError(f"{what} {path} nests too deep or holds an integer too long to read (over 4300 digits); "
                         "fix: check its values") from None
    except OSError as exc:
        raise UsageError(f"{what} {path} cannot be read ({exc.strerror or exc}); fix: make it readable") from None


def read_toml(path: Path) -> dict[str, Any]:
    """A TOML config file flattened to dotted keys."""
    data = load_toml(path, "config file", "give an existing --config FILE")
    flat: dict[str, Any] = {}
    for section, table in data.items():
        if not isinstance(table, dict):
            raise UsageError(f"config file {path}: '{section}' must be a [table] of settings, got a value")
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


# ---------------------------------------------------------------------------------------
# Coercion and application


def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def coerce(key: str, value: Any, typ: Any) -> Any:
    """Convert a JSON/TOML value to the annotated type of ``key``, or raise a UsageError."""
    origin = typing.get_origin(typ)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(typ)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return coerce(key, value, option)
            except UsageError as exc:
                errors.append(str(exc))
        raise UsageError(errors[0])
    if origin is tuple:
        args = typing.get_args(typ)
        if not isinstance(value, (list, tuple)):
            raise UsageError(f"{key}: expected a list, got {_show(value)}")
        inner = args[0]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(key, v, inner) for v in value)
        if len(args) != len(value):
            raise UsageError(f"{key}: expected a list of {len(args)} values, got {len(value)}")
        return tuple(coerce(key, v, t) for v, t in zip(value, args))
    if typ is bool:
        if isinstance(value, bool):
            return value
        raise UsageError(f"{key}: expected true or false, got {_show(value)}")
    if typ is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise UsageError(f"{key}: expected an integer, got {_show(value)}")
    if typ is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise UsageError(f"{key}: expected a finite number, got {_show(value)}")
            return float(value)
        raise UsageError(f"{key}: expected a number, got {_show(value)}")
    if typ is str:
        if isinstance(value, str):
            return value
        raise UsageError(f"{key}: expected a string, got {_show(value)}")
    raise TypeError(f"{key}: settings of type {typ} are not supported")


def _show(value: Any) -> str:
    """A setting's value as JSON for a message; values JSON has no form for (a TOML date) as their text."""
    return json.dumps(value, default=str)


def apply(section: str, obj: Any, values: Mapping[str, Any]) -> Any:
    """A copy of the dataclass ``obj`` with ``{field: value}`` applied (``field.key`` or a table for a settings field such as teach.mpc)."""
    types_ = _field_types(type(obj))
    flat, nested = split_tables(section, values, types_)
    unknown = sorted(set(flat) - set(types_))
    if unknown:
        raise UsageError(f"unknown setting '{section}.{unknown[0]}'; valid keys: " + ", ".join(f"{section}.{k}" for k in types_))
    changes = {k: coerce(f"{section}.{k}", v, types_[k]) for k, v in flat.items()}
    changes.update({name: apply(f"{section}.{name}", getattr(obj, name), table) for name, table in nested.items()})
    return dataclasses.replace(obj, **changes)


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
            raise UsageError(f"learner.name: expected a string, got {_show(name)}")
        learner = apply("learner", learner_config(task, name), learner_values)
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


def build_task(name: str, values: Mapping[str, Any]) -> Task:
    """The task ``name`` with ``{constant: value}`` applied and validated."""
    if values.get("name", name) != name:
        raise UsageError(f"task.name '{values['name']}' conflicts with the chosen task '{name}'; give one of them")
    task = apply("task", task_class(name)(), {k: v for k, v in values.items() if k != "name"})
    task.validate()
    return task
