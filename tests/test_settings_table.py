"""docs/configuration.md's settings tables: every key `midle config show` knows, its default and doc, read from the dataclasses."""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import script

from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.config import STAGE_CONFIGS, SimulateConfig
from midle_cli.tasks import TASKS

ROOT = Path(__file__).resolve().parents[1]


def load(name: str):
    """A script module of claims/ (not part of the package), importable beside its siblings."""
    sys.path.insert(0, str(ROOT / "claims"))
    return script(ROOT / "claims" / f"{name}.py")


@pytest.fixture(scope="module")
def table():
    return load("settings_table")


@dataclass(frozen=True)
class Inner:
    """A settings table inside a section."""

    depth: int = 3
    """How deep."""


@dataclass(frozen=True)
class Probe:
    """A stage's settings."""

    width: float = 0.5
    """How wide the probe is,
    in metres | feet."""
    name: str | None = None
    inner: Inner = Inner()
    """Nested settings."""


@dataclass(frozen=True)
class Narrow(Probe):
    """A subclass that restates a default without a docstring."""

    width: float = 0.25
    name: str | None = "n"
    """Its name."""


def test_a_fields_doc_is_its_docstring_on_one_line_or_its_bases(table) -> None:
    assert table.field_docs(Probe) == {"width": "How wide the probe is, in metres | feet.", "inner": "Nested settings."}
    assert table.field_docs(Narrow) == {"width": "How wide the probe is, in metres | feet.", "name": "Its name.", "inner": "Nested settings."}


def test_each_field_is_one_row_and_a_nested_table_adds_its_own(table) -> None:
    rows = table.section_rows("probe", Narrow(), lambda section, key: {"width": "paper"}.get(key))
    assert rows == [
        "| `probe.width` | `0.25` | `Narrow` | paper | How wide the probe is, in metres \\| feet. |",
        '| `probe.name` | `"n"` | `Narrow` | — | Its name. |',
        "| `probe.inner.depth` | `3` | `Inner` | — | How deep. |",
    ]
    assert table.section_rows("probe", Probe(), lambda s, k: None)[1] == "| `probe.name` | unset | `Probe` | — | — |"


def test_every_key_config_show_prints_is_in_the_tables(table) -> None:
    text = "\n".join(table.stage_table() + table.task_tables() + table.learner_table())
    for stage, cls in STAGE_CONFIGS.items():
        for f in dataclasses.fields(cls):
            nested = getattr(cls(), f.name)
            keys = [f"{stage}.{f.name}.{g.name}" for g in dataclasses.fields(nested)] if dataclasses.is_dataclass(nested) else [f"{stage}.{f.name}"]
            assert all(f"| `{key}` |" in text for key in keys), keys
    for cls in TASKS.values():
        assert {k for k in TaskRecord.of(cls()).settings() if k != "name"} == set(dataclasses.asdict(cls()))
    tasks = "\n".join(table.task_tables())
    for name, cls in TASKS.items():  # each task's own table holds each of its constants with that task's default
        part = tasks.split(f"**`{name}`**", 1)[1].split("\n\n**", 1)[0]
        for key, value in dataclasses.asdict(cls()).items():
            assert f"| `task.{key}` | {table.cell(table.shown(getattr(cls(), key)))} |" in part, (name, key, value)
    assert "| `learner.eta` |" in text and "| `robot-arm` | `prediction-error`, the default (authors' later code) | `0.1` |" in text


def test_a_setting_added_to_a_stage_appears_and_the_page_is_stale_until_regenerated(table, monkeypatch) -> None:
    @dataclass(frozen=True)
    class Wider(SimulateConfig):
        margin: int = 7
        """A setting added later."""

    monkeypatch.setattr(table, "STAGE_CONFIGS", {**STAGE_CONFIGS, "simulate": Wider})
    rows = table.stage_table()
    assert "| `simulate.margin` | `7` | `Wider` | — | A setting added later. |" in rows
    generator = load("readme_tables")
    made = {**generator.tables(), "settings-stages": "\n".join(rows) + "\n"}
    assert generator.stale(made=made) == ["docs/configuration.md"]
