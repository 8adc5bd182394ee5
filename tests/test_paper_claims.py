"""The README's reproduction claims (slow: `make test-slow`): each chain of claims/study.toml, rerun, gets its recorded verdicts.

Each test runs one chain through `midle pipeline` at the documented settings in a fresh store and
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


@pytest.mark.parametrize("chain", STUDY.chains, ids=[c.name for c in STUDY.chains])
def test_the_report_gives_the_recorded_verdicts(chain: pipeline.Chain, tmp_path: Path) -> None:
    path = record.recording(chain.name)
    assert path.is_file(), f"{path.name} is not recorded; fix: python claims/record.py --chain {chain.name}"
    recorded = json.loads(path.read_text())
    result = pipeline.run(dataclasses.replace(STUDY, chains=(chain,)), Store(tmp_path / "store"))
    assert result.error is None, result.error
    stats = record.report_stats(result, chain.name)
    got = {h["id"]: (h["verdict"], h["reason"]) for h in stats["hypotheses"]}
    want = {h["id"]: (h["verdict"], h["reason"]) for h in recorded["hypotheses"]}
    assert {k: v[0] for k, v in got.items()} == {k: v[0] for k, v in want.items()}, (got, want)
    assert stats["inputs"].keys() == recorded["inputs"].keys() and stats["criteria"] == recorded["criteria"]
