"""Miniature study files for tests and benchmarks: chains stated as data, written out as TOML for `midle pipeline`.

A test names only what it tests; `tiny()` gives every other stage setting a miniature size::

    lander = Chain("lander", FULL, task={"name": "lunar-lander", "steps": 8}, seed=0, settings=tiny())
    path = write_study(tmp_path, [lander.set(fit={"epochs": 2})], name="small")

The keys and tables are those of midle_cli/pipeline/study.py's docstring. `render` is a small TOML
writer (strings, integers, floats, booleans, paths, arrays, inline tables, tables and arrays of
tables); tests/test_studies.py parses its output back with tomllib. The builder writes what it is
given: a test of the loader's messages may give one key of a valid chain a bad value (a field, or
``extra`` for a wrong type or an unknown key), while a study wrong as a whole, as a user would write
it (bad TOML, a wrong shape), stays raw text in its test. Benchmarks load this file by its path
(benchmarks/run.py), so it imports nothing from the tests or the package.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeAlias

Value: TypeAlias = str | int | float | bool | Path | Sequence["Value"] | Mapping[str, "Value"]
"""What a TOML key may hold here; a Path is written as its string, a tuple as an array."""

FULL = ("simulate", "fit", "teach", "evaluate", "report")
"""Every stage of a simulated chain, in order."""

TINY: Mapping[str, Mapping[str, Value]] = {
    "simulate": {"episodes": 8},
    "fit": {"epochs": 1},
    # 8 envs x 32 steps = 256 timesteps: one PPO update of four batches of 64
    "teach": {"timesteps": 256, "n_envs": 8, "n_steps": 32, "batch_size": 64},
    "evaluate": {"seeds": 2, "episodes": 2, "workers": 1},
    "report": {"formats": ["json"]},
}
"""Miniature settings of the stages that have sizes: 8 demos, 1 epoch, 1 PPO update, 2 x 2 evaluation episodes, JSON."""

NO_SIZES = ("ingest",)
"""Stages without miniature settings: ingest's mapping names real data."""


class Inline(dict[str, Value]):
    """A table written inline (``task = { name = "robot-arm", steps = 6 }``) where a dict would become a [table]."""


def tiny(*stages: str) -> dict[str, dict[str, Value]]:
    """The miniature settings (copies of TINY) of the stages named, in the order given; none named: all five.

    Args:
        *stages: stage names; ingest is accepted and has none.

    Raises:
        ValueError: a name that is no stage.
    """
    unknown = [s for s in stages if s not in TINY and s not in NO_SIZES]
    if unknown:
        raise ValueError(f"tiny() takes stage names ({', '.join([*TINY, *NO_SIZES])}), got {unknown[0]!r}")
    return {s: dict(TINY[s]) for s in (stages or TINY) if s in TINY}


@dataclass(frozen=True)
class Chain:
    """One [[chain]] table; a field left None (or empty) is left out of the file, so the loader's default holds."""

    name: str
    """Label of the chain."""
    stages: Sequence[str]
    """Stages in order, e.g. FULL or ("ingest", "fit")."""
    task: str | Sequence[str] | Mapping[str, Value] | None = None
    """A task name, a list (one chain each), or a table with a name and constants (written inline)."""
    learner: str | Sequence[str] | Mapping[str, Value] | None = None
    """Simulate's learner, like task."""
    seed: int | Sequence[int] | None = None
    """Seed of simulate, fit and teach; a list gives one chain per seed."""
    baselines: Sequence[str] | None = None
    """Policies teach trains (None: the task's)."""
    paths: Sequence[str | Path] | None = None
    """Logs an ingest chain reads."""
    watch_dir: str | Path | None = None
    """Folder an ingest chain watches for new logs."""
    init_from: str | None = None
    """Model fit starts from ("latest" or an id)."""
    pool: bool | None = None
    """One pooled report over the chain's seeds."""
    policies_from: Sequence[str] | None = None
    """Earlier chains whose Active Teach policy simulate runs."""
    rounds: int | None = None
    """Dyna rounds."""
    rollouts: int | None = None
    """Episodes of each later round's rollouts."""
    settings: Mapping[str, Mapping[str, Value]] = dataclasses.field(default_factory=dict)
    """Stage settings by section ({"fit": {"epochs": 2}}); a dict inside a section is a [chain.section.key] table."""
    extra: Mapping[str, Value] = dataclasses.field(default_factory=dict)
    """Chain keys written as given after the named ones, replacing a named key of the same name (e.g. a bad value)."""

    def __post_init__(self) -> None:
        lists = {k: getattr(self, k) for k in ("stages", "baselines", "paths", "policies_from")}
        strings = [k for k, v in lists.items() if isinstance(v, str)]
        if strings:  # a string is a sequence of characters to Python: ("simulate",) was meant
            raise TypeError(f"Chain {strings[0]} is a sequence of strings, got the string {lists[strings[0]]!r}; "
                            "a bad value for the loader goes in extra")

    def set(self, **sections: Mapping[str, Value]) -> Chain:
        """This chain with settings added or changed: ``chain.set(fit={"epochs": 2}, teach={"timesteps": 512})``."""
        merged = {s: dict(v) for s, v in self.settings.items()}
        for section, values in sections.items():
            merged[section] = {**merged.get(section, {}), **values}
        return dataclasses.replace(self, settings=merged)

    def unset(self, **sections: Sequence[str]) -> Chain:
        """This chain without some settings: ``chain.unset(fit=["ensemble"])``; a key it does not hold is a KeyError."""
        merged = {s: dict(v) for s, v in self.settings.items()}
        for section, keys in sections.items():
            for key in keys:
                del merged[section][key]
        return dataclasses.replace(self, settings=merged)

    def table(self) -> dict[str, Value]:
        """The chain as the table tomllib reads back from its [[chain]] (paths as strings, arrays as lists)."""
        named = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("settings", "extra")}
        keys = {k: _plain(v, inline=k in ("task", "learner")) for k, v in named.items() if v is not None}
        keys.update({k: _plain(v) for k, v in self.extra.items()})
        return {**keys, **{s: _plain(v) for s, v in self.settings.items()}}


def study_data(chains: Sequence[Chain], *, name: str | None = None, store: str | Path | None = None,
               paper: bool | None = None) -> dict[str, Value]:
    """A study as the dict tomllib reads back from its file; the [study] table only when a field of it is given."""
    head = {k: _plain(v) for k, v in (("name", name), ("store", store), ("paper", paper)) if v is not None}
    return {**({"study": head} if head else {}), "chain": [c.table() for c in chains]}


def study_text(chains: Sequence[Chain], *, name: str | None = None, store: str | Path | None = None,
               paper: bool | None = None) -> str:
    """A study file's TOML text: [study] (when given), then one [[chain]] per chain."""
    return render(study_data(chains, name=name, store=store, paper=paper))


def write_study(folder: Path, chains: Sequence[Chain], *, name: str | None = None, store: str | Path | None = None,
                paper: bool | None = None, file: str = "study.toml") -> Path:
    """Write a study file into ``folder`` (made if missing) and return its path.

    Args:
        folder: where the file goes; relative paths in the study are relative to it.
        chains: the [[chain]] tables in order.
        name: [study] name (None: the loader names the study after the file).
        store: [study] store (None: --store or MIDLE_STORE decide).
        paper: [study] paper (None: no paper artifact).
        file: the file's name.
    """
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / file
    path.write_text(study_text(chains, name=name, store=store, paper=paper), encoding="utf-8")
    return path


def render(data: Mapping[str, Value]) -> str:
    """A TOML document of ``data``: a dict is a [table], a non-empty list of dicts an [[array of tables]]."""
    return "".join(_table(data, ()))


def _plain(value: Value, inline: bool = False) -> Value:
    """A value as tomllib returns it: paths as strings, tuples as lists; with ``inline`` a dict is marked Inline."""
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, Mapping):
        items = {k: _plain(v) for k, v in value.items()}
        return Inline(items) if inline or isinstance(value, Inline) else items
    if isinstance(value, Sequence) and not isinstance(value, str):
        return [_plain(v, inline) for v in value]
    return value


def _is_table(value: Value) -> bool:
    return isinstance(value, Mapping) and not isinstance(value, Inline)


def _tables(value: Value) -> list[Mapping[str, Value]]:
    """The tables of an array of tables (a non-empty list of tables); [] for any other value."""
    if not isinstance(value, list | tuple) or not value or not all(_is_table(v) for v in value):
        return []
    return [v for v in value if isinstance(v, Mapping)]


def _table(data: Mapping[str, Value], path: tuple[str, ...]) -> list[str]:
    """Lines of one table: its own keys, then its sub-tables (a key after a [header] would belong to that table)."""
    lines = [f"{_key(k)} = {_value(v)}\n" for k, v in data.items() if not _is_table(v) and not _tables(v)]
    for k, v in data.items():
        header = ".".join(_key(p) for p in (*path, k))
        if isinstance(v, Mapping) and _is_table(v):
            lines += [f"\n[{header}]\n", *_table(v, (*path, k))]
        for item in _tables(v):
            lines += [f"\n[[{header}]]\n", *_table(item, (*path, k))]
    return lines


def _key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else _string(key)


_ESCAPES = {"\\": "\\\\", '"': '\\"', "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}


def _string(text: str) -> str:
    """A TOML basic string: backslash, quote and every control character escaped."""
    def escape(c: str) -> str:
        return _ESCAPES.get(c) or (f"\\u{ord(c):04x}" if ord(c) < 32 or ord(c) == 127 else c)
    return '"' + "".join(escape(c) for c in text) + '"'


def _value(value: Value) -> str:
    """One value written inline (arrays and tables included)."""
    if isinstance(value, bool):  # before int: a bool is an int to Python
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        # repr: the shortest text that reads back to the same float
        return repr(value) if math.isfinite(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, str | Path):
        return _string(str(value))
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{_key(k)} = {_value(v)}" for k, v in value.items()) + " }" if value else "{}"
    if isinstance(value, Sequence):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    raise TypeError(f"a study value is a string, number, boolean, path, list or table; got {value!r}")
