"""The paper's claims in one document: the reports of a study's chains combined into a ``paper`` artifact.

`midle pipeline` runs it after every chain of a study with ``[study] paper = true``. Its inputs are
the reports (each with its chain's name as the role); the id derives from them and the labels, so
a second run on the same reports is up to date.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

from midle_cli.artifacts import Store, paper_io, report_io
from midle_cli.artifacts.manifest import artifact_id
from midle_cli.stages.common import StageResult, existing, holds_inputs

STAGE = "paper"
KIND = "paper"


class Source(NamedTuple):
    """One report to combine and how to label it."""

    chain: str
    """The chain (or pooled chain) whose report it is."""
    setting: str
    """Task and learner with where the rule comes from."""
    report: str
    """The report artifact's id."""


def _config(study: str, sources: list[Source]) -> dict[str, object]:
    return {STAGE: {"study": study, "parts": [[s.chain, s.setting] for s in sources]}}


def paper_id(store: Store, study: str, sources: list[Source]) -> str:
    """The id the paper of these reports has, without building it."""
    inputs = [store.input_record("report", s.report, s.chain) for s in sources]
    return artifact_id(KIND, STAGE, _config(study, sources), inputs, [])


@holds_inputs
def run(study: str, store: Store, sources: list[Source], force: bool = False) -> StageResult:
    """Build and publish the paper artifact (or find it up to date)."""
    from midle_cli.reporting import paper  # document and figures import matplotlib: only a paper that is built pays

    arts = [store.load("report", s.report) for s in sources]
    inputs = [store.input_record("report", a.id, s.chain) for s, a in zip(sources, arts)]
    aid = paper_id(store, study, sources)
    found = existing(store, KIND, aid, force)
    if found is not None:
        return found
    parts = [paper.Part(s.chain, s.setting, a.id, report_io.read_stats(a.path)) for s, a in zip(sources, arts)]
    figures: list[tuple[Path, str]] = []
    shown: list[tuple[str, str, str]] = []
    for k, (part, art) in enumerate(zip(parts, arts)):
        for f in part.stats["figures"]:
            name = f"{k}-{Path(f['file']).name}"
            figures.append((art.path / f["file"], name))
            shown.append((part.chain, f"{paper_io.FIGURES}/{name}", f["title"]))
    rows = paper.claims(parts)
    claims = {"format_version": 1, "id": aid, "study": study, "claims": rows,
              "parts": [{"chain": p.chain, "setting": p.setting, "report": p.report} for p in parts]}
    summary = {"claims": len(rows), "agree": sum(r["agrees"] is True for r in rows), "disagree": sum(r["agrees"] is False for r in rows)}
    with store.writer(KIND, aid) as folder:
        paper_io.write(folder, claims, paper.markdown(study, rows, parts, shown), figures)
        art, _ = store.publish(folder, kind=KIND, id=aid, stage=STAGE, config=_config(study, sources), inputs=inputs, summary=summary,
                               force=force)
    return StageResult(art, False, summary)
