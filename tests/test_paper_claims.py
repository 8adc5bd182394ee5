"""The documented claims (slow: `make test-slow`): every chain of the claims study and the paper study, rerun, give the recorded verdicts and numbers.

Each test runs one chain (one seed of a pooled chain, or every seed with the pooled report) through
`midle pipeline` at the documented settings and asserts that `midle report` gives every hypothesis
the verdict recorded in claims/recorded/ (the one docs/reproduction.md's tables show): a claim that holds must
still hold, and one that fails must still fail, so a change in either direction is caught. The numbers behind
the verdicts must come back too, each within record.TOLERANCE (10 %) of its recording: every baseline's mean
theta-error AUC and task cost, the f_phi baseline's ratio to Oracle and the fit's theta error (record.numbers). One row
of a table can be rerun alone (`pytest -m slow tests/test_paper_claims.py -k teaching/robot-arm/0`).
The tests share one store: artifacts are content-addressed, so a seed that one test ran is up to
date for the pooled test, and chains with the same settings (an H1 fit and a teaching chain's fit)
share their steps, as in `make claims`. The paper study (data/examples/paper.toml) is checked row by row
against claims/recorded/paper.json. After a deliberate change to the science: `make claims`, `make paper`,
`make readme-tables`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from conftest import script

from midle_cli import pipeline
from midle_cli.artifacts import Store, paper_io

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]
record = script(ROOT / "claims" / "record.py")
STUDY = pipeline.load(record.STUDY)
PAPER_STUDY = ROOT / "data" / "examples" / "paper.toml"  # what `make paper` runs; claims/recorded/paper.json is its claims.json


ALONE = [c for c in STUDY.chains if c.pool is None]
SEEDS = [dataclasses.replace(c, pool=None) for c in STUDY.chains if c.pool is not None]  # a pooled chain's seed, run alone


@pytest.fixture(scope="module")
def claims_store(tmp_path_factory: pytest.TempPathFactory) -> Store:
    """The store every chain of this module runs in (its artifacts are found up to date by later chains with equal steps)."""
    return Store(tmp_path_factory.mktemp("claims") / "store")


def assert_recorded_verdicts(name: str, stats: dict) -> None:
    """The report's verdicts (and, pooled, each evaluation's) are the recorded ones, on the same inputs and criteria, and its numbers too."""
    path = record.recording(name)
    assert path.is_file(), f"{path.name} is not recorded; fix: python claims/record.py --chain {name}"
    recorded = json.loads(path.read_text())
    got = {h["id"]: (h["verdict"], [e["verdict"] for e in h.get("per_evaluation", [])]) for h in stats["hypotheses"]}
    want = {h["id"]: (h["verdict"], [e["verdict"] for e in h.get("per_evaluation", [])]) for h in recorded["hypotheses"]}
    assert got == want, (name, got, want)
    assert stats["inputs"].keys() == recorded["inputs"].keys() and stats["criteria"] == recorded["criteria"]
    moved = record.drift(name, recorded, stats)
    assert not moved, "numbers moved from claims/recorded/: " + "; ".join(moved)


@pytest.mark.parametrize("chain", ALONE + SEEDS, ids=[c.name for c in ALONE + SEEDS])
def test_the_report_gives_the_recorded_verdicts(chain: pipeline.Chain, claims_store: Store) -> None:
    result = pipeline.run(dataclasses.replace(STUDY, chains=(chain,)), claims_store)
    assert result.error is None, result.error
    assert_recorded_verdicts(chain.name, record.report_stats(result, chain.name))


@pytest.mark.parametrize("pool", list(STUDY.pools), ids=list(STUDY.pools))
def test_each_seed_and_the_pooled_report_give_the_recorded_verdicts(pool: str, claims_store: Store) -> None:
    result = pipeline.run(dataclasses.replace(STUDY, chains=STUDY.pools[pool]), claims_store)
    assert result.error is None, result.error
    for name in record.names(dataclasses.replace(STUDY, chains=STUDY.pools[pool])):
        assert_recorded_verdicts(name, record.report_stats(result, name))


def test_the_paper_study_gives_the_recorded_claims_table(claims_store: Store) -> None:
    """`make paper`'s study, rerun: each claim row (claim, chain) has the recorded verdict and agreement with the paper."""
    path = record.RECORDED / "paper.json"
    assert path.is_file(), f"{path.name} is not recorded; fix: make paper"
    result = pipeline.run(pipeline.load(PAPER_STUDY), claims_store)
    assert result.error is None and result.paper is not None, result.error
    rows = lambda claims: {(r["claim"], r["chain"]): (r["verdict"], r["agrees"]) for r in claims["claims"]}  # noqa: E731
    got, recorded = json.loads((Path(result.paper).parent / paper_io.CLAIMS).read_text()), json.loads(path.read_text())
    assert rows(got) == rows(recorded)
    moved = record.paper_drift(recorded["claims"], got["claims"])
    assert not moved, "numbers moved from claims/recorded/paper.json: " + "; ".join(moved)
