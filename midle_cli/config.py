"""Typed configuration: defaults < TOML file < MIDLE_* environment < flags and --set.

Every value has a dotted key ``section.field``: the stage's own section (``simulate.episodes``),
``task.<constant>`` for the chosen task, ``learner.<constant>`` for the chosen learner. The
same keys work in a TOML file (``[simulate]`` / ``[task]`` / ``[learner]`` tables), in the
environment (``MIDLE_SIMULATE__EPISODES=100``, value parsed as JSON) and on the command line
(``--set task.beta=30``). An unknown key is a usage error that lists the valid keys.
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
from typing import Any, NamedTuple

import tomllib

from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.errors import UsageError
from midle_cli.learners import LearnerConfig, learner_config
from midle_cli.physics import check_physics
from midle_cli.tasks import DEFAULT_TASK, Task, task_class

ENV_PREFIX = "MIDLE_"
MAX_SEED = 2**63 - 1
"""Largest seed: the random generators take 64-bit seeds and the demos store the seed as int64."""
RANDOM_STREAM_OFFSET = 1_000_003
"""Evaluate's Random baseline draws its perturbations from seed + this (a stream apart from the episodes')."""


def check_seed(key: str, seed: int, highest: int, why: str = "") -> None:
    """A usage error unless ``seed`` is in 0..highest (the range the stage's generators take); ``why`` explains the range."""
    if not 0 <= seed <= highest:
        raise UsageError(f"{key} must be in 0..{highest}{f' ({why})' if why else ''}, got {seed}; fix: --seed 0")


@dataclass(frozen=True)
class SimulateConfig:
    """Settings of `midle simulate`."""

    task: str = DEFAULT_TASK
    """Task to simulate (lunar-lander, robot-arm, goal-influence, preference-influence)."""
    episodes: int = 50
    """Number of demonstrations (the paper uses 50)."""
    seed: int = 0
    """Seed of every random draw."""
    alpha: float = 0.5
    """Shared-control weight of the robot, u = alpha uR + (1 - alpha) uH (paper: 0.5)."""
    physics: str = "linear"
    """True physics: linear (the task's own model) or mujoco (the 7-DOF arm; robot-arm only)."""

    def validate(self) -> None:
        """Raise a UsageError naming the first invalid value and its valid range."""
        if self.episodes < 1:
            raise UsageError(f"simulate.episodes must be >= 1, got {self.episodes}; fix: --episodes 50")
        check_seed("simulate.seed", self.seed, MAX_SEED, "the random generator's range; -1 marks ingested demos")
        if not 0.0 <= self.alpha <= 1.0:
            raise UsageError(f"simulate.alpha must be in [0, 1], got {self.alpha}; fix: --alpha 0.5")
        check_physics(self.task, self.physics)


INGEST_FORMATS = ("auto", "csv", "jsonl", "lerobot", "hdf5", "rosbag", "mcap")


@dataclass(frozen=True)
class IngestConfig:
    """Settings of `midle ingest` (the mapping file's content is recorded beside them)."""

    task: str = DEFAULT_TASK
    """Task the logs demonstrate (sets the state size n, command size m and the theta layout)."""
    format: str = "auto"
    """Input format: auto (from the paths), csv, jsonl, lerobot, hdf5, rosbag or mcap."""
    mapping: str | None = None
    """Mapping file (TOML) naming the source's fields; None: the format's defaults."""
    fps: float | None = None
    """Rate of the output grid (frames/s); None: 1/task.dt when task.dt is set, else the source's rate."""
    participant: str = ""
    """Participant id of episodes whose source names none."""
    condition: str = ""
    """Study condition of episodes whose source names none."""
    alpha: float = 0.5
    """Shared-control weight used to derive u = alpha uR + (1 - alpha) uH, or uR, when the source lacks it."""
    max_gap: float | None = None
    """Longest gap (s) between valid samples inside an episode; None: 5 grid steps."""
    on_gap: str = "split"
    """A longer gap splits the episode in two (split) or drops the whole episode (reject)."""
    time_order: str = "drop"
    """Rows whose time goes backwards are dropped (drop) or the rows are sorted by time (sort)."""
    out_of_range: str = "drop"
    """Values outside the mapping's [limits] are dropped and filled from neighbours (drop) or clipped (clip)."""
    min_frames: int = 2
    """Shortest episode kept, in frames; shorter pieces are quarantined."""
    assets: str | None = None
    """Folder of the mesh files named in an HDF5 demo's model_file; None: replay without mesh geometry."""

    def validate(self) -> None:
        """Raise a UsageError naming the first invalid value and its valid choices."""
        choices = {"format": INGEST_FORMATS, "on_gap": ("split", "reject"), "time_order": ("drop", "sort"),
                   "out_of_range": ("drop", "clip")}
        for key, valid in choices.items():
            if getattr(self, key) not in valid:
                raise UsageError(f"ingest.{key} must be one of {', '.join(valid)}, got '{getattr(self, key)}'")
        positive = {"fps": self.fps, "max_gap": self.max_gap}
        for key, value in positive.items():
            if value is not None and not value > 0:
                raise UsageError(f"ingest.{key} must be > 0, got {value}; fix: --set ingest.{key}=<positive number>")
        if not 0.0 <= self.alpha <= 1.0:
            raise UsageError(f"ingest.alpha must be in [0, 1], got {self.alpha}; fix: --set ingest.alpha=0.5")
        if self.min_frames < 1:
            raise UsageError(f"ingest.min_frames must be >= 1, got {self.min_frames}")


@dataclass(frozen=True)
class FitConfig:
    """Settings of `midle fit` (the task and its constants come from the demos)."""

    task: str | None = None
    """Expected task of the demos; None accepts the demos' own."""
    epochs: int = 50
    """Training epochs (the paper trains 50)."""
    seed: int = 0
    """Seed of the initial weights, the train/validation split and the shuffling."""
    lr: float = 3e-3
    """Adam step size."""
    batch_size: int = 16
    """Episodes per mini-batch."""
    patience: int = 15
    """Early stopping: epochs without a better validation log-likelihood."""
    val_fraction: float = 0.2
    """Share of episodes held out for validation (at least one)."""
    device: str = "cpu"
    """cpu or cuda."""
    d_model: int = 64
    """Transformer width."""
    n_heads: int = 4
    """Attention heads."""
    n_layers: int = 2
    """Transformer blocks."""
    d_ff: int = 128
    """Feed-forward width per block."""
    encoder_hidden: int = 64
    """Width of the per-step MLP encoder."""
    episodes_where: tuple[str, ...] = ()
    """Keep only episodes whose column equals a value, e.g. ["participant=p03"] (all must hold)."""
    ood_quantile: float = 0.05
    """Episodes scoring below this quantile of the validation episodes' log-likelihood are flagged."""

    def validate(self) -> None:
        """Raise a UsageError naming the first invalid value and its valid range."""
        if self.task is not None:
            task_class(self.task)  # an unknown name is a usage error listing the tasks
        check_seed("fit.seed", self.seed, MAX_SEED)
        positive = {"epochs": self.epochs, "batch_size": self.batch_size, "patience": self.patience, "d_model": self.d_model,
                    "n_heads": self.n_heads, "n_layers": self.n_layers, "d_ff": self.d_ff, "encoder_hidden": self.encoder_hidden}
        for key, value in positive.items():
            if value < 1:
                raise UsageError(f"fit.{key} must be >= 1, got {value}")
        if self.d_model % self.n_heads:
            raise UsageError(f"fit.d_model ({self.d_model}) must be a multiple of fit.n_heads ({self.n_heads})")
        if not self.lr > 0:
            raise UsageError(f"fit.lr must be > 0, got {self.lr}; fix: --set fit.lr=0.003")
        if not 0.0 < self.val_fraction < 1.0:
            raise UsageError(f"fit.val_fraction must be in (0, 1), got {self.val_fraction}")
        if not 0.0 < self.ood_quantile < 1.0:
            raise UsageError(f"fit.ood_quantile must be in (0, 1), got {self.ood_quantile}")
        if self.device not in ("cpu", "cuda"):
            raise UsageError(f"fit.device must be cpu or cuda, got '{self.device}'")
        for item in self.episodes_where:
            if "=" not in item:
                raise UsageError(f"fit.episodes_where items are COLUMN=VALUE (e.g. participant=p03), got '{item}'")


TEACHING_TASKS = ("lunar-lander", "robot-arm")
TRAINED_BASELINES = {"teaching": ("active-teach", "oracle"), "assistance": ("learning-assist", "oracle", "static-assist")}


def task_family(task: str) -> str:
    """'teaching' for the tasks where the robot teaches dynamics, else 'assistance'."""
    return "teaching" if task in TEACHING_TASKS else "assistance"


@dataclass(frozen=True)
class TeachConfig:
    """Settings of `midle teach` (the task comes from the model artifact)."""

    baseline: str = "active-teach"
    """active-teach / learning-assist (plan with f_phi), oracle (the true learner), static-assist (theta fixed)."""
    task: str | None = None
    """Expected task of the model; None accepts the model's own."""
    timesteps: int = 150_000
    """PPO environment steps (the authors' later code trains 150k)."""
    n_envs: int = 64
    """Environments stepped together."""
    seed: int = 0
    """Seed of the environments and of PPO."""
    alpha: float = 0.5
    """Shared-control weight of the robot (paper: 0.5)."""
    n_steps: int = 32
    """PPO rollout length per environment between updates."""
    batch_size: int = 512
    """PPO mini-batch size."""
    n_epochs: int = 10
    """PPO epochs per update."""
    learning_rate: float = 3e-4
    """PPO Adam step size."""
    gamma: float = 0.99
    """Discount factor."""
    ent_coef: float = 0.0
    """Entropy bonus."""
    net_arch: tuple[int, ...] = (64, 64)
    """Hidden layers of the policy and value networks."""

    def validate(self) -> None:
        """Raise a UsageError naming the first invalid value and its valid range."""
        if self.task is not None:
            task_class(self.task)  # an unknown name is a usage error listing the tasks
        known = sorted({b for names in TRAINED_BASELINES.values() for b in names})
        if self.baseline not in known:
            raise UsageError(f"teach.baseline must be one of {', '.join(known)}, got '{self.baseline}'")
        for key in ("timesteps", "n_envs", "n_steps", "batch_size", "n_epochs"):
            if getattr(self, key) < 1:
                raise UsageError(f"teach.{key} must be >= 1, got {getattr(self, key)}")
        check_seed("teach.seed", self.seed, 2**32 - self.n_envs)  # PPO seeds numpy (32-bit) with seed + env index
        if self.batch_size < 2:
            raise UsageError(f"teach.batch_size must be >= 2 (PPO normalises advantages over each mini-batch), got {self.batch_size}; "
                             "fix: --set teach.batch_size=512")
        if any(width < 1 for width in self.net_arch):
            raise UsageError(f"teach.net_arch widths must be >= 1, got {list(self.net_arch)}; fix: --set teach.net_arch=[64,64]")
        if not 0.0 <= self.alpha <= 1.0:
            raise UsageError(f"teach.alpha must be in [0, 1], got {self.alpha}")
        if not 0.0 < self.gamma <= 1.0 or not self.learning_rate > 0:
            raise UsageError(f"teach.gamma must be in (0, 1] and teach.learning_rate > 0, got {self.gamma}, {self.learning_rate}")


REPORT_FORMATS = ("md", "html", "json")


@dataclass(frozen=True)
class ReportConfig:
    """Settings of `midle report` (the tests' significance levels are fixed in the code and recorded in stats.json)."""

    formats: tuple[str, ...] = REPORT_FORMATS
    """Documents to write: md (report.md), html (report.html); stats.json is always written (json alone: no figures)."""
    episodes: int = 3
    """Demos episodes drawn in the true-vs-predicted theta figure."""
    trajectories: int = 3
    """Episodes per panel in the arm trajectory figures."""
    strip: bool = True
    """Embed a rendered frame strip of an arm episode (needs MUJOCO_GL=egl or osmesa; skipped with a note otherwise)."""
    dpi: int = 110
    """Resolution of the PNG figures."""

    def __post_init__(self) -> None:
        # one order and no repeats, so that md,html and html,md,md name the same report
        if isinstance(self.formats, (tuple, list)):  # any other type is coerce's error to report
            known = tuple(f for f in REPORT_FORMATS if f in self.formats)
            object.__setattr__(self, "formats", known + tuple(dict.fromkeys(f for f in self.formats if f not in REPORT_FORMATS)))

    def validate(self) -> None:
        """Raise a UsageError naming the first invalid value and its valid range."""
        unknown = [f for f in self.formats if f not in REPORT_FORMATS]
        if unknown or not self.formats:
            raise UsageError(f"report.formats must be a non-empty list of {', '.join(REPORT_FORMATS)}, got {list(self.formats)}; "
                             "fix: --format md,html,json")
        for key in ("episodes", "trajectories"):
            if getattr(self, key) < 1:
                raise UsageError(f"report.{key} must be >= 1, got {getattr(self, key)}")
        if not 30 <= self.dpi <= 600:
            raise UsageError(f"report.dpi must be in 30..600, got {self.dpi}")


@dataclass(frozen=True)
class EvaluateConfig:
    """Settings of `midle evaluate` (the task and the true learner come from the policies)."""

    task: str | None = None
    """Task whose policies to evaluate; None: the newest policy's task."""
    learner: str | None = None
    """Run against another learner family (with the task's defaults) to test robustness; None: the demos' learner."""
    seeds: int = 20
    """Evaluation seeds per baseline."""
    seed: int = 0
    """First seed; seed s runs with seed + s."""
    episodes: int = 10
    """Episodes per seed."""
    alpha: float = 0.5
    """Shared-control weight of the robot (paper: 0.5)."""
    physics: str = "linear"
    """True physics: linear or mujoco (robot-arm only)."""
    random_scale: float | None = None
    """Std of the Random baseline's perturbation of uH; None: the task's assist_scale."""
    backend: str = "local"
    """Where jobs run: local (process pool) or dask; results are identical."""
    scheduler: str | None = None
    """Dask scheduler address (tcp://host:port); None: a LocalCluster on 127.0.0.1."""
    workers: int = 2
    """Processes (local) or Dask workers to start."""

    def validate(self) -> None:
        """Raise a UsageError naming the first invalid value and its valid range."""
        if self.task is not None:
            task_class(self.task)  # an unknown name is a usage error listing the tasks
        for key in ("seeds", "episodes", "workers"):
            if getattr(self, key) < 1:
                raise UsageError(f"evaluate.{key} must be >= 1, got {getattr(self, key)}; fix: --{key} with a positive number")
        check_seed("evaluate.seed", self.seed, MAX_SEED - self.seeds - RANDOM_STREAM_OFFSET)  # seed + s, + the Random stream
        if not 0.0 <= self.alpha <= 1.0:
            raise UsageError(f"evaluate.alpha must be in [0, 1], got {self.alpha}")
        if self.backend not in ("local", "dask"):
            raise UsageError(f"evaluate.backend must be local or dask, got '{self.backend}'")
        if self.random_scale is not None and self.random_scale < 0:
            raise UsageError(f"evaluate.random_scale must be >= 0, got {self.random_scale}")
        if self.task is not None:
            check_physics(self.task, self.physics)


STAGE_CONFIGS: dict[str, type] = {"simulate": SimulateConfig, "ingest": IngestConfig, "fit": FitConfig, "teach": TeachConfig,
                                  "evaluate": EvaluateConfig, "report": ReportConfig}


class Resolved(NamedTuple):
    """A stage's fully resolved configuration."""

    stage: Any  # the stage's config dataclass
    task: Task
    learner: LearnerConfig | None

    def as_dict(self, stage_name: str) -> dict[str, Any]:
        """Plain, JSON-able form used for ids, manifests and `midle config show`."""
        out: dict[str, Any] = {stage_name: dataclasses.asdict(self.stage)}
        out["task"] = TaskRecord.of(self.task).settings()
        if self.learner is not None:
            out["learner"] = dataclasses.asdict(self.learner)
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


def load_toml(path: Path, what: str, missing_fix: str) -> dict[str, Any]:
    """Parse a TOML file; a missing, unreadable or malformed file is a UsageError naming it."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise UsageError(f"{what} {path} does not exist; fix: {missing_fix}") from None
    except IsADirectoryError:
        raise UsageError(f"{what} {path} is a directory; fix: give a TOML file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"{what} {path} is not valid TOML ({exc}); fix: check its syntax") from None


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


def read_env(env: Mapping[str, str]) -> dict[str, Any]:
    """MIDLE_SECTION__KEY variables -> {section.key: value}."""
    out: dict[str, Any] = {}
    for name, raw in env.items():
        if name.startswith(ENV_PREFIX) and "__" in name:
            section, _, key = name[len(ENV_PREFIX) :].partition("__")
            out[f"{section.lower()}.{key.lower()}"] = _parse_scalar(raw)
    return out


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
    """A copy of the dataclass ``obj`` with ``{field: value}`` applied; unknown fields are usage errors."""
    types_ = _field_types(type(obj))
    unknown = sorted(set(values) - set(types_))
    if unknown:
        raise UsageError(
            f"unknown setting '{section}.{unknown[0]}'; valid keys: "
            + ", ".join(f"{section}.{k}" for k in types_)
        )
    changes = {k: coerce(f"{section}.{k}", v, types_[k]) for k, v in values.items()}
    return dataclasses.replace(obj, **changes)


def _split(layer: Mapping[str, Any], stage: str) -> dict[str, dict[str, Any]]:
    """{section.key: v} -> {section: {key: v}}, rejecting sections that cannot apply."""
    known = {stage, "task", "learner"} | set(STAGE_CONFIGS)
    out: dict[str, dict[str, Any]] = {}
    for dotted, value in layer.items():
        section, sep, key = dotted.partition(".")
        if not sep or not key:
            raise UsageError(f"setting '{dotted}' must be SECTION.KEY (e.g. task.beta)")
        if section not in known:
            raise UsageError(f"unknown section '{section}' in '{dotted}'; valid sections: {', '.join(sorted(known))}")
        out.setdefault(section, {})[key] = value
    return out


def resolve(
    stage: str,
    *,
    flags: Mapping[str, Any] | None = None,
    sets: list[str] | None = None,
    config_file: Path | None = None,
    env: Mapping[str, str] | None = None,
    uses_learner: bool = True,
    task_base: TaskRecord | None = None,
) -> Resolved:
    """Resolve a stage's configuration from all layers (defaults < file < env < --set < flags).

    Args:
        stage: the stage name (a key of STAGE_CONFIGS).
        flags: ``{section.key: value}`` from named CLI flags; None values are ignored.
        sets: ``--set key=value`` items.
        config_file: an optional TOML file.
        env: the environment (defaults to os.environ).
        uses_learner: whether the stage has a learner section.
        task_base: the task (name and constants) to start from instead of the stage's
            ``task`` setting with its defaults, e.g. the task recorded in a demos artifact.
    """
    if stage not in STAGE_CONFIGS:
        raise UsageError(f"unknown stage '{stage}'; valid stages: {', '.join(STAGE_CONFIGS)}")
    env = os.environ if env is None else env
    if config_file is None and env.get("MIDLE_CONFIG"):
        config_file = Path(env["MIDLE_CONFIG"])
    layers = [read_toml(config_file) if config_file else {}, read_env(env), parse_set(sets or [])]
    named = {k: v for k, v in (flags or {}).items() if v is not None}
    merged: dict[str, dict[str, Any]] = {}
    origins = (f"config file {config_file}", "environment (MIDLE_* variables)", "--set", "options")
    for origin, layer in zip(origins, (*layers, named)):
        try:
            for section, values in _split(layer, stage).items():
                if section in STAGE_CONFIGS:  # a bad key or type is reported with the layer it came from
                    apply(section, STAGE_CONFIGS[section](), values)
                merged.setdefault(section, {}).update(values)
        except UsageError as exc:
            raise UsageError(f"{origin}: {exc}" if origin not in ("--set", "options") else str(exc)) from None
    stage_cfg = apply(stage, STAGE_CONFIGS[stage](), merged.get(stage, {}))
    stage_cfg.validate()
    if task_base is not None:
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


def build_task(name: str, values: Mapping[str, Any]) -> Task:
    """The task ``name`` with ``{constant: value}`` applied and validated."""
    if values.get("name", name) != name:
        raise UsageError(f"task.name '{values['name']}' conflicts with the chosen task '{name}'; give one of them")
    task = apply("task", task_class(name)(), {k: v for k, v in values.items() if k != "name"})
    task.validate()
    return task


def render_toml(values: dict[str, Any]) -> str:
    """Resolved settings as a TOML file that ``--config`` reads back (unset values commented)."""
    lines: list[str] = []
    for section, table in values.items():
        lines.append(f"[{section}]")
        for key, value in table.items():
            if key == "name" and section == "task":
                continue
            text = json.dumps(_plain(value))
            lines.append(f"# {key} = (unset: default)" if value is None else f"{key} = {text}")
        lines.append("")
    return "\n".join(lines)


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value
