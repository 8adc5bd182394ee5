"""The study file: which chains of stages `midle pipeline` runs, on which tasks, learners and seeds, with which budgets.

A study file is TOML::

    [study]
    name = "default"                # a label for logs and --json
    store = "../store"              # optional; relative to this file; --store and MIDLE_STORE win
    paper = true                    # optional: after every chain, one `paper` artifact of the paper's claims and every report

    [[chain]]
    name = "lander"
    stages = ["simulate", "fit", "teach", "evaluate", "report"]
    task = "lunar-lander"           # or a list (one chain per task), or a table {name = ..., beta = 30}
    learner = "prediction-error"    # simulate only; a list or a table like task
    seed = 0                        # simulate.seed, fit.seed and teach.seed; a list gives one chain per seed
    baselines = ["active-teach", "oracle"]   # teach trains one policy per baseline [default: the task's]
    [chain.fit]                     # any setting of a stage, as in its --config file
    epochs = 50

Ingest chains name their logs with ``paths = [...]`` or ``watch_dir = "incoming"`` (only logs not
ingested before) and may fine-tune with ``init_from = "latest"``. Relative paths are relative to the
study file's folder. ``rounds = K`` (with simulate, fit, teach and evaluate, and a baseline that plans
with f_phi) adds K - 1 Dyna rounds before the report: rollouts of that baseline's last policy
(``rollouts`` episodes), f_phi fine-tuned on the demos and all rollouts so far, that baseline taught
and the chain evaluated again.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from midle_cli.coercion import apply, build_task
from midle_cli.config import STAGE_CONFIGS
from midle_cli.errors import UsageError, require
from midle_cli.learners import learner_config
from midle_cli.teaching.baselines import BASELINES, TRAINED_BASELINES, task_family
from midle_cli.toml_file import load_toml

SOURCES = ("simulate", "ingest")
AFTER = ("fit", "teach", "evaluate", "report")
NEEDS = {"teach": "fit", "evaluate": "teach"}
CHAIN_KEYS = ("name", "stages", "task", "learner", "seed", "baselines", "paths", "watch_dir", "init_from", "pool", "policies_from", "rounds",
              "rollouts", *STAGE_CONFIGS)
MODEL_BASELINES = tuple(b.name for b in BASELINES.values() if b.reads_f_phi)
"""The baselines that plan with f_phi: a Dyna round re-fits f_phi to their rollouts and trains them again."""
MAX_ROUNDS = 100
PATH_SETTINGS = (("ingest", "mapping"), ("ingest", "assets"))


@dataclass(frozen=True)
class Chain:
    """One chain of stages; each stage's artifact feeds the next by id."""

    name: str
    """Label of the chain in the plan, the logs and --json."""
    stages: tuple[str, ...]
    """The stages in order: simulate or ingest, then some of fit, teach, evaluate, report."""
    task: str
    """Task of the source stage (fit, teach and evaluate take it from their input artifact)."""
    task_values: dict[str, Any]
    """Task constants given for the source stage."""
    learner: str | None
    """Learner of simulate (None: the task's default)."""
    learner_values: dict[str, Any]
    """Learner constants of simulate."""
    seed: int | None
    """Seed of simulate, fit and teach (None: each stage's own setting)."""
    baselines: tuple[str, ...]
    """Policies teach trains, one per baseline."""
    paths: tuple[Path, ...] = ()
    """Logs that ingest reads."""
    watch_dir: Path | None = None
    """Folder whose logs not ingested before ingest reads (the cron path)."""
    init_from: str | None = None
    """Model fit starts from: None (afresh), 'latest' (the newest model of the task) or an id."""
    settings: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    """Stage settings by section: {"fit": {"epochs": 50}, ...}."""
    pool: str | None = None
    """Name of the pooled report over this chain's seeds (``pool = true`` with several seeds); None: no pooled report."""
    policies_from: tuple[str, ...] = ()
    """Earlier chains whose Active Teach policy simulate runs (a simulated user study's teachers); empty: the demo robot."""
    rounds: int = 1
    """Dyna rounds: each after the first rolls out the last f_phi baseline policy, re-fits f_phi and trains that policy again."""
    rollouts: int | None = None
    """Episodes of each later round's rollouts (None: simulate.episodes)."""


@dataclass(frozen=True)
class Study:
    """A parsed study file."""

    path: Path
    name: str
    store: Path | None
    chains: tuple[Chain, ...]
    paper: bool = False
    """Whether a `paper` artifact combines every report of the study after its chains ([study] paper = true)."""

    @property
    def pools(self) -> dict[str, tuple[Chain, ...]]:
        """{pooled report's name: the chains (one per seed) whose evaluations it pools}, in the study's order."""
        out: dict[str, tuple[Chain, ...]] = {}
        for chain in self.chains:
            if chain.pool is not None:
                out[chain.pool] = (*out.get(chain.pool, ()), chain)
        return out


def load(path: Path) -> Study:
    """Read and check a study file; every problem is a UsageError naming the file and the key."""
    data = load_toml(path, "study file", "give --config FILE (data/examples/study.toml is an example)")
    unknown = sorted(set(data) - {"study", "chain"})
    if unknown:
        raise UsageError(f"study file {path}: unknown table '{unknown[0]}'; valid: [study], [[chain]]")
    head = data.get("study", {})
    require(isinstance(head, dict), f"study file {path}: 'study'", "a [study] table with name and store", repr(head))
    extra = sorted(set(head) - {"name", "store", "paper"})
    if extra:
        raise UsageError(f"study file {path}: [study] takes name, store and paper, got {extra}")
    require(isinstance(head.get("paper", False), bool), f"study file {path}: [study] paper", "true or false",
            repr(head.get("paper")))
    require(isinstance(head.get("store", ""), str), f"study file {path}: [study] store", "a folder path (a string)",
            repr(head.get("store")))
    chains = data.get("chain")
    if not isinstance(chains, list) or not chains:
        raise UsageError(f"study file {path} has no [[chain]]; fix: add one (see docs/pipeline.md)")
    bad = [i + 1 for i, table in enumerate(chains) if not isinstance(table, dict)]
    if bad:
        raise UsageError(f"study file {path}: chain {bad[0]} must be a [[chain]] table, got {chains[bad[0] - 1]!r}")
    base = path.resolve().parent
    parsed = [c for i, table in enumerate(chains) for c in _chains(path, base, i, table)]
    names = [c.name for c in parsed] + sorted({c.pool for c in parsed if c.pool is not None})
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise UsageError(f"study file {path}: chain name '{twice[0]}' is used twice; fix: give each [[chain]] its own name")
    _check_policies_from(path, parsed)
    store = Path(head["store"]) if "store" in head else None
    for label in [str(head.get("name", "")), *names]:
        if any(ord(c) < 32 or ord(c) == 127 for c in label):
            raise UsageError(f"study file {path}: the name {label[:60]!r} holds a control character (a newline?), which would "
                             "break the lines of pipeline.log; fix: use letters, digits, spaces and punctuation")
    return Study(path, str(head.get("name", path.stem)), base / store if store else None, tuple(parsed), bool(head.get("paper", False)))


def _chains(path: Path, base: Path, index: int, table: dict[str, Any]) -> list[Chain]:
    """The chains one [[chain]] table expands to (one per task x learner x seed)."""
    where = f"study file {path}, chain {table.get('name', index + 1)}"
    try:
        unknown = sorted(set(table) - set(CHAIN_KEYS))
        if unknown:
            raise UsageError(f"unknown key '{unknown[0]}'; valid keys: {', '.join(CHAIN_KEYS)}")
        stages = _stages(table.get("stages"))
        tasks, learners, seeds = _values(table, "task", str), _values(table, "learner", str), _values(table, "seed", int)
        pool = _pool(table, stages, seeds)
        out = []
        for task, learner, seed in itertools.product(tasks, learners, seeds):
            label = [str(v) for v, n in ((task, tasks), (learner, learners)) if len(n) > 1]
            head = "/".join([str(table.get("name", f"chain-{index + 1}")), *label])
            name = f"{head}/{seed}" if len(seeds) > 1 else head
            out.append(dataclasses.replace(_chain(table, base, name, stages, task, learner, seed), pool=head if pool else None))
        return out
    except UsageError as exc:
        raise UsageError(f"{where}: {exc}") from None


def _check_policies_from(path: Path, chains: list[Chain]) -> None:
    """Each chain a policies_from names must come earlier in the study and train Active Teach."""
    before: dict[str, Chain] = {}
    for chain in chains:
        for name in chain.policies_from:
            source = before.get(name)
            if source is None or "teach" not in source.stages or "active-teach" not in source.baselines:
                raise UsageError(f"study file {path}, chain {chain.name}: policies_from names '{name}', which is not an earlier chain "
                                 f"that teaches active-teach (earlier chains: {', '.join(before) or 'none'}); fix: name one, or move "
                                 "this chain after it")
        before[chain.name] = chain


def _pool(table: dict[str, Any], stages: tuple[str, ...], seeds: list[Any]) -> bool:
    """Whether the chain asks for a pooled report over its seeds (``pool = true``), checked against its stages and seeds."""
    pool = table.get("pool", False)
    require(isinstance(pool, bool), "pool", "true or false", repr(pool))
    if pool and "evaluate" not in stages:
        raise UsageError("pool = true pools the chain's evaluations, but its stages have no evaluate; fix: add evaluate, or drop pool")
    if pool and len(seeds) < 2:
        raise UsageError(f"pool = true needs several seeds (e.g. seed = [0, 1, 2]), got seed = {seeds[0]!r}; fix: list the seeds, or drop pool")
    return pool


def _stages(value: Any) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(s, str) for s in value):
        raise UsageError("stages must be a list such as [\"simulate\", \"fit\", \"report\"]")
    source, rest = value[0], value[1:]
    if source not in SOURCES:
        raise UsageError(f"stages must start with simulate or ingest, got '{source}'")
    if [s for s in rest if s not in AFTER] or rest != sorted(set(rest), key=AFTER.index):
        raise UsageError(f"after {source}, stages are some of {', '.join(AFTER)} in that order, each once; got {rest}")
    missing = [f"{s} needs {NEEDS[s]}" for s in rest if s in NEEDS and NEEDS[s] not in rest]
    if missing:
        raise UsageError(f"{missing[0]}; fix: add it to stages")
    return tuple(value)


def _values(table: dict[str, Any], key: str, typ: type) -> list[Any]:
    """A scalar, a list of scalars (expanded), or for task/learner a table with a name (constants)."""
    value = table.get(key)
    if value is None:
        return [None]
    if isinstance(value, dict) and key != "seed":
        return [value]
    values = value if isinstance(value, list) else [value]
    ok = bool(values) and all(isinstance(v, typ) and not isinstance(v, bool) for v in values)
    require(ok, key, f"a {typ.__name__} or a list of them", repr(value))
    return values


def _strings(table: dict[str, Any], key: str, default: list[str], example: str) -> list[str]:
    """A chain key that holds a list of strings (a single string is a mistake, not a list of characters)."""
    value = table.get(key, default)
    ok = isinstance(value, list) and all(isinstance(v, str) for v in value)
    require(ok, key, f"a list of strings such as {key} = {example}", repr(value))
    return value


def _chain(table: dict[str, Any], base: Path, name: str, stages: tuple[str, ...], task: Any, learner: Any, seed: int | None) -> Chain:
    task_values = dict(task) if isinstance(task, dict) else {}
    task_name = task_values.pop("name", None) if isinstance(task, dict) else task
    if task_name is None:
        raise UsageError("task is required (e.g. task = \"lunar-lander\")")
    learner_values = dict(learner) if isinstance(learner, dict) else {}
    learner_name = learner_values.pop("name", None) if isinstance(learner, dict) else learner
    task_obj = build_task(task_name, task_values)  # an unknown task or constant fails here, before any stage runs
    if stages[0] == "simulate":
        apply("learner", learner_config(task_obj, learner_name), learner_values).validate(task_obj)
    for section in STAGE_CONFIGS:
        ok = section not in table or isinstance(table[section], dict)
        require(ok, f"'{section}'", f"a [chain.{section}] table of settings", repr(table.get(section)))
    settings = {s: dict(table[s]) for s in STAGE_CONFIGS if s in table}
    for section, values in settings.items():
        # unknown keys, wrong types and out-of-range values fail here, naming the key, before any stage runs
        apply(section, STAGE_CONFIGS[section](), values).validate()
    for section, key in PATH_SETTINGS:
        if section in settings and key in settings[section]:
            settings[section][key] = str(base / settings[section][key])
    valid = TRAINED_BASELINES[task_family(task_name)]
    baselines = tuple(_strings(table, "baselines", list(valid), '["oracle"]'))
    if not baselines or [b for b in baselines if b not in valid]:
        raise UsageError(f"baselines for task {task_name} are some of {', '.join(valid)}, got {list(baselines)}")
    paths, watch = tuple(base / p for p in _strings(table, "paths", [], '["logs/a.csv"]')), table.get("watch_dir")
    require(watch is None or isinstance(watch, str), "watch_dir", 'a folder path (a string) such as "incoming"',
            repr(watch))
    if stages[0] == "ingest" and bool(paths) == (watch is not None):
        raise UsageError("an ingest chain needs exactly one of paths = [...] or watch_dir = \"DIR\"")
    if stages[0] == "simulate" and (paths or watch is not None):
        raise UsageError("paths and watch_dir belong to ingest chains; fix: remove them or start stages with ingest")
    sources = tuple(_strings(table, "policies_from", [], '["figure-3/robot-arm"]'))
    if sources and stages[0] != "simulate":
        raise UsageError("policies_from gives simulate its robots; fix: start stages with simulate, or drop policies_from")
    init = table.get("init_from")
    if init is not None and (not isinstance(init, str) or "fit" not in stages):
        raise UsageError(f"init_from must be 'latest' or a model id, with fit in stages; got {init!r}")
    rounds, rollouts = _rounds(table, stages, baselines)
    return Chain(name, stages, task_name, task_values, learner_name, learner_values, seed, baselines, paths,
                 base / watch if watch is not None else None, init, settings, policies_from=sources, rounds=rounds,
                 rollouts=rollouts)


def _rounds(table: dict[str, Any], stages: tuple[str, ...], baselines: tuple[str, ...]) -> tuple[int, int | None]:
    """The chain's Dyna rounds and rollout episodes, checked: later rounds need simulate, fit, teach and evaluate, and a baseline using f_phi."""
    rounds, rollouts = table.get("rounds", 1), table.get("rollouts")
    ok = isinstance(rounds, int) and not isinstance(rounds, bool) and 1 <= rounds <= MAX_ROUNDS
    require(ok, "rounds", f"an integer in [1, {MAX_ROUNDS}]", repr(rounds), "rounds = 3")
    ok = rollouts is None or isinstance(rollouts, int) and not isinstance(rollouts, bool) and rollouts >= 1
    require(ok, "rollouts", "a positive integer (episodes per round)", repr(rollouts), "rollouts = 50")
    if rounds > 1:
        missing = [s for s in ("simulate", "fit", "teach", "evaluate") if s not in stages]
        if missing:
            raise UsageError(f"rounds = {rounds} needs stages simulate, fit, teach and evaluate, got {list(stages)}; fix: add {missing[0]}")
        if not any(b in MODEL_BASELINES for b in baselines):
            raise UsageError(f"rounds = {rounds} re-trains a baseline that plans with f_phi ({' or '.join(MODEL_BASELINES)}), "
                             f"baselines are {list(baselines)}; fix: add one")
    elif rollouts is not None:
        raise UsageError("rollouts belongs to chains with rounds > 1; fix: set rounds or remove rollouts")
    return rounds, rollouts
