"""Run the claims study (claims/study.toml) and record each chain's report stats.json under claims/recorded/.

`make claims` runs it (hours of PPO on 2 cores: every teaching and assistance chain trains its
policies with 150k steps, for each of 3 whole-pipeline seeds); `--chain` picks chains by name prefix. The recordings are what
`make readme-tables` writes the generated tables of docs/reproduction.md and README.md from and what `make test-slow` checks
a fresh run against, so after a change to the science: `make claims`, `make readme-tables`, commit the three.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
from pathlib import Path

from midle_cli import pipeline
from midle_cli.artifacts import Store

ROOT = Path(__file__).resolve().parent
STUDY = ROOT / "study.toml"
RECORDED = ROOT / "recorded"
TOLERANCE = 0.10
"""How far a rerun's number may move from its recording, relative to it, before `make test-slow` fails: PPO's and the
evaluation's random streams are seeded, so a rerun on other hardware or library builds moves numbers by float rounding
through training; 10 % is the issue's bound and well inside the criteria's margins (Active Teach / Oracle <= 1.5)."""
NUMBER = re.compile(r"(?<![\w^.])-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")
"""A number in a paper claim's numbers text (not the 0 of theta^_0)."""
P_VALUE = re.compile(r"p = [^;,)]+")
MEASURED = ("H1", "H2", "H4", "H5")
"""The paper claims whose numbers text holds fit errors, log-likelihoods, AUCs and task costs (H3's are effort ratios near 0)."""
PLANNED = ("active-teach", "learning-assist")
"""The baselines that plan through f_phi, whose ratio to Oracle the criteria read."""


def recording(chain: str) -> Path:
    """The recorded stats.json of a chain: its name with '/' written as '--'."""
    return RECORDED / f"{chain.replace('/', '--')}.json"


def chains(prefixes: list[str]) -> pipeline.Study:
    """The claims study, cut to the chains whose names start with one of the prefixes (all without any).

    A pooled report needs every seed of its chain: where only some are picked, they run without it.
    """
    study = pipeline.load(STUDY)
    picked = tuple(c for c in study.chains if not prefixes or c.name.startswith(tuple(prefixes)))
    if not picked:
        names = ", ".join(c.name for c in study.chains)
        raise SystemExit(f"record.py: no chain of {STUDY} starts with {' or '.join(prefixes)}; chains: {names}")
    whole = {name for name, members in study.pools.items() if all(m in picked for m in members)}
    return dataclasses.replace(study, chains=tuple(c if c.pool in whole else dataclasses.replace(c, pool=None) for c in picked))


def groups(study: pipeline.Study) -> list[pipeline.Study]:
    """The study as the runs record.py makes one after another: each pooled chain's seeds together, every other chain alone."""
    out, done = [], set()
    for chain in study.chains:
        if chain.pool is None:
            out.append(dataclasses.replace(study, chains=(chain,)))
        elif chain.pool not in done:
            done.add(chain.pool)
            out.append(dataclasses.replace(study, chains=study.pools[chain.pool]))
    return out


def names(study: pipeline.Study) -> list[str]:
    """Every recording a run of the study makes: its chains', then its pooled reports'."""
    return [c.name for c in study.chains] + list(study.pools)


def report_stats(result: pipeline.PipelineResult, chain: str) -> dict:
    """The stats.json of the report a chain (or a pooled chain) made (or found up to date)."""
    main = Path(result.reports[chain])
    folder = main.parent if main.is_file() else main
    return json.loads((folder / "stats.json").read_text())


def numbers(stats: dict) -> dict[str, float]:
    """The numbers of a report that a rerun must reproduce, by name.

    Each baseline's mean theta-error AUC (and task cost), the f_phi baseline's AUC over Oracle's,
    and the fit's theta error at its best epoch.
    """
    out: dict[str, float] = {}
    summary = (stats.get("evaluation") or {}).get("summary", [])
    for entry in summary:
        for metric in ("theta_error_auc", "task_cost_total"):
            if (entry["metrics"].get(metric) or {}).get("mean") is not None:
                out[f"{entry['baseline']} {metric}"] = float(entry["metrics"][metric]["mean"])
    auc = {e["baseline"]: out.get(f"{e['baseline']} theta_error_auc") for e in summary}
    planned = next((b for b in PLANNED if auc.get(b) is not None), None)
    if planned is not None and auc.get("oracle"):
        out[f"{planned} / oracle theta_error_auc"] = auc[planned] / auc["oracle"]  # type: ignore[operator]
    if (stats.get("fit") or {}).get("theta_error_best") is not None:
        out["fit theta_error_best"] = float(stats["fit"]["theta_error_best"])
    return out


def drift(name: str, recorded: dict, got: dict, tolerance: float = TOLERANCE) -> list[str]:
    """One line per recorded number that a rerun lost or moved by more than ``tolerance`` of it: chain, number, recorded, got."""
    want, have = numbers(recorded), numbers(got)
    out = []
    for key, value in want.items():
        if key not in have:
            out.append(f"{name}: {key} recorded {value:.6g}, got none")
        elif abs(have[key] - value) > tolerance * abs(value):
            out.append(f"{name}: {key} recorded {value:.6g}, got {have[key]:.6g} ({have[key] / value - 1:+.1%}, tolerance "
                       f"{tolerance:.0%})" if value else f"{name}: {key} recorded 0, got {have[key]:.6g}")
    return out


def paper_drift(recorded: list[dict], got: list[dict], tolerance: float = TOLERANCE) -> list[str]:
    """One line per number of a paper claim row (its p-values aside) that a rerun moved by more than ``tolerance``, or a row it lost."""
    rows = {(r["claim"], r["chain"]): r["numbers"] for r in got}
    out = []
    for r in recorded:
        if r["claim"] not in MEASURED:
            continue
        where = f"{r['claim']} of {r['chain']}"
        if (r["claim"], r["chain"]) not in rows:
            out.append(f"{where}: recorded '{r['numbers']}', got no row")
            continue
        want, have = (NUMBER.findall(P_VALUE.sub("", text)) for text in (r["numbers"], rows[(r["claim"], r["chain"])]))
        if len(want) != len(have) or any(abs(float(h) - float(w)) > tolerance * abs(float(w)) for w, h in zip(want, have)):
            out.append(f"{where}: recorded '{r['numbers']}', got '{rows[(r['claim'], r['chain'])]}' (tolerance {tolerance:.0%})")
    return out


def main() -> None:
    """Run the chosen chains (a pooled chain's seeds together), writing each recording as soon as its reports exist."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chain", action="append", default=[], help="run the chains whose names start with this (repeatable)")
    parser.add_argument("--store", type=Path, default=Path("data/store"), help="store to run in [default: data/store]")
    args = parser.parse_args()
    RECORDED.mkdir(exist_ok=True)
    for part in groups(chains(args.chain)):
        print(f"running {', '.join(c.name for c in part.chains)} ...", file=sys.stderr, flush=True)
        result = pipeline.run(part, Store(args.store))
        if result.error is not None:
            raise SystemExit(f"record.py: {result.error}")
        for name in names(part):
            out = recording(name)
            out.write_text(json.dumps(report_stats(result, name), indent=1, sort_keys=True) + "\n")
            print(f"written {out.relative_to(ROOT.parent)}", file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
