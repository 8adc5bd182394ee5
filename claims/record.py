"""Run the claims study (claims/study.toml) and record each chain's report stats.json under claims/recorded/.

`make claims` runs it (hours of PPO on 2 cores: every teaching and assistance chain trains its
policies with 150k steps); `--chain` picks chains by name prefix. The recordings are what
`make readme-tables` writes the README's tables from and what `make test-slow` checks a fresh run
against, so after a change to the science: `make claims`, `make readme-tables`, commit the three.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from midle_cli import pipeline
from midle_cli.artifacts import Store

ROOT = Path(__file__).resolve().parent
STUDY = ROOT / "study.toml"
RECORDED = ROOT / "recorded"


def recording(chain: str) -> Path:
    """The recorded stats.json of a chain: its name with '/' written as '--'."""
    return RECORDED / f"{chain.replace('/', '--')}.json"


def chains(prefixes: list[str]) -> pipeline.Study:
    """The claims study, cut to the chains whose names start with one of the prefixes (all without any)."""
    study = pipeline.load(STUDY)
    picked = tuple(c for c in study.chains if not prefixes or c.name.startswith(tuple(prefixes)))
    if not picked:
        names = ", ".join(c.name for c in study.chains)
        raise SystemExit(f"record.py: no chain of {STUDY} starts with {' or '.join(prefixes)}; chains: {names}")
    return dataclasses.replace(study, chains=picked)


def report_stats(result: pipeline.PipelineResult, chain: str) -> dict:
    """The stats.json of the report a chain made (or found up to date)."""
    main = Path(result.reports[chain])
    folder = main.parent if main.is_file() else main
    return json.loads((folder / "stats.json").read_text())


def main() -> None:
    """Run the chosen chains one at a time, writing each chain's recording as soon as its report exists."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chain", action="append", default=[], help="run the chains whose names start with this (repeatable)")
    parser.add_argument("--store", type=Path, default=Path("data/store"), help="store to run in [default: data/store]")
    args = parser.parse_args()
    study = chains(args.chain)
    RECORDED.mkdir(exist_ok=True)
    for chain in study.chains:
        print(f"running {chain.name} ...", file=sys.stderr, flush=True)
        result = pipeline.run(dataclasses.replace(study, chains=(chain,)), Store(args.store))
        if result.error is not None:
            raise SystemExit(f"record.py: chain {chain.name} failed: {result.error}")
        out = recording(chain.name)
        out.write_text(json.dumps(report_stats(result, chain.name), indent=1, sort_keys=True) + "\n")
        print(f"written {out.relative_to(ROOT.parent)}", file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
