"""The README's reproduction claims (slow: `make test-slow`): each chain of claims/study.toml, rerun, gets its recorded verdicts.

Each test runs one chain (or every seed of a pooled chain, with its pooled report) through
`midle pipeline` at the documented settings in a fresh store and
asserts that `midle report` gives every hypothesis the verdict recorded in claims/recorded/ (the
one the README's tables show): a claim that holds must still hold, and one that fails must still
fail, so a change in either direction is caught. After a deliberate change to the science:
`make claims`, `make readme-tables`.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import pytest

from midle_cli import pipeline
from midle_cli.artifacts import Store

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("record", ROOT / "claims" / "record.py")
record = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(record)
STUDY = pipeline.load(record.STUDY)


ALONE = [c for c in STUDY.chains if c.pool is None]


def assert_recorded_verdicts(name: str, stats: dict) -> None:
    """The report's verdicts (and, pooled, each evaluation's) are the recorded ones, on the same inputs and criteria."""
    path = record.recording(name)
    assert path.is_file(), f"{path.name} is not recorded; fix: python claims/record.py --chain {name}"
    recorded = json.loads(path.read_text())
    got = {h["id"]: (h["verdict"], [e["verdict"] for e in h.get("per_evaluation", [])]) for h in stats["hypotheses"]}
    want = {h["id"]: (h["verdict"], [e["verdict"] for e in h.get("per_evaluation", [])]) for h in recorded["hypotheses"]}
    assert got == want, (name, got, want)
    assert stats["inputs"].keys() == recorded["inputs"].keys() and stats["criteria"] == recorded["criteria"]


@pytest.mark.parametrize("chain", ALONE, ids=[c.name for c in ALONE])
def test_the_report_gives_the_recorded_verdicts(chain: pipeline.Chain, tmp_path: Path) -> None:
    result = pipeline.run(dataclasses.replace(STUDY, chains=(chain,)), Store(tmp_path / "store"))
    assert result.error is None, result.error
    assert_recorded_verdicts(chain.name, record.report_stats(result, chain.name))


@pytest.mark.parametrize("pool", list(STUDY.pools), ids=list(STUDY.pools))
def test_each_seed_and_the_pooled_report_give_the_recorded_verdicts(pool: str, tmp_path: Path) -> None:
    result = pipeline.run(dataclasses.replace(STUDY, chains=STUDY.pools[pool]), Store(tmp_path / "store"))
    assert result.error is None, result.error
    for name in record.names(dataclasses.replace(STUDY, chains=STUDY.pools[pool])):
        assert_recorded_verdicts(name, record.report_stats(result, name))
