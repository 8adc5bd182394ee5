"""Record how the default pipeline teaches every learner family of the zoo, and how well `fit.arch = auto` chooses.

`python claims/zoo_teach.py record [--task T] [--seed S] [--learner L]` runs, per task x learner x pipeline seed,
the default study's chain (simulate 50 demos -> fit with `fit.arch = auto` -> teach Active Teach and Oracle with
the planner -> evaluate every baseline, 20 seeds x 10 episodes) and then the same chain with the candidate form
auto did not choose, so that each cell has Active Teach's AUC through every candidate. Each cell is written to
claims/recorded/zoo/teach.json as soon as it exists (a re-run skips the cells already there). `make readme-tables`
writes docs/learners.md's teaching table and docs/forms.md's selection table from it.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

ROOT = Path(__file__).resolve().parents[1]
RECORDED = ROOT / "claims" / "recorded" / "zoo" / "teach.json"
TASKS = ("lunar-lander", "robot-arm")
LEARNERS: dict[str, dict[str, Any]] = {
    "prediction-error": {}, "likelihood": {}, "decaying": {}, "forgetting": {}, "huber": {}, "sign": {},
    "kalman": {}, "attention": {}, "threshold-10x": {"name": "threshold", "times": {"epsilon": 10.0}},
}
"""The families of the zoo at their task's constants; threshold at 10x its task's epsilon, as issue 30 asks (``times``)."""
CANDIDATES = ("transformer", "gradient-step")
BASELINES = ("active-teach", "oracle", "passive-learn", "random")
RATIO_MAX, CUT_MIN, NEAR = 1.3, 0.3, 1.1
"""Issue 30's bars: Active Teach within 1.3x the Oracle and 30 % below Passive Learn; auto within 1.1x of the best form."""


def learner_spec(task: str, learner: str) -> dict[str, Any]:
    """A chain's learner table: the family at its task's constants, each setting in ``times`` scaled from the task's own."""
    from midle_cli.learners import learner_config
    from midle_cli.tasks import TASKS

    spec = dict(LEARNERS[learner] or {"name": learner})
    own = learner_config(TASKS[task](), spec["name"])
    spec |= {key: factor * getattr(own, key) for key, factor in spec.pop("times", {}).items()}
    return spec


def chain_toml(task: str, learner: str, seed: int, arch: str) -> str:
    """The default study's teaching chain for one cell and one form of f_phi."""
    spec = learner_spec(task, learner)
    table = "{ " + ", ".join(f"{k} = {json.dumps(v)}" for k, v in spec.items()) + " }"
    return f"""[study]
name = "zoo"

[[chain]]
name = "zoo/{task}/{learner}/{seed}/{arch}"
stages = ["simulate", "fit", "teach", "evaluate", "report"]
task = "{task}"
learner = {table}
seed = {seed}
baselines = ["active-teach", "oracle"]

[chain.simulate]
episodes = 50

[chain.fit]
epochs = 50
arch = "{arch}"

[chain.teach]
planner = "mpc"

[chain.evaluate]
seeds = 20
episodes = 10
"""


def run_chain(task: str, learner: str, seed: int, arch: str, store: Path) -> dict[str, Any]:
    """Run one chain in its own process (as `midle pipeline` would) and return its report's stats.json."""
    with tempfile.TemporaryDirectory() as tmp:
        study = Path(tmp) / "zoo.toml"
        study.write_text(chain_toml(task, learner, seed, arch))
        out = subprocess.run([sys.executable, "-m", "midle_cli", "pipeline", "--config", str(study), "--store", str(store),
                              "--json"], capture_output=True, text=True, cwd=ROOT)
    if out.returncode != 0:
        raise SystemExit(f"zoo_teach.py: {task} {learner} seed {seed} {arch}: exit {out.returncode}: {out.stderr.strip()[-400:]}")
    reports = json.loads(out.stdout)["reports"]
    main = Path(next(iter(reports.values())))
    return json.loads(((main.parent if main.is_file() else main) / "stats.json").read_text())


def aucs(stats: dict[str, Any]) -> dict[str, float]:
    """Mean theta-error AUC per baseline of a report."""
    return {row["baseline"]: row["metrics"]["theta_error_auc"]["mean"] for row in stats["evaluation"]["summary"]}


def cell(task: str, learner: str, seed: int, store: Path) -> dict[str, Any]:
    """One task x learner x seed: the auto chain, then the candidate auto did not choose."""
    auto = run_chain(task, learner, seed, "auto", store)
    selection = auto["fit"]["selection"]
    chosen = selection["chosen"]
    by_form = {chosen: aucs(auto)["active-teach"]}
    for form in CANDIDATES:
        if form not in by_form:
            by_form[form] = aucs(run_chain(task, learner, seed, form, store))["active-teach"]
    return {"task": task, "learner": learner, "seed": seed, "chosen": chosen, "aucs": aucs(auto),
            "active_teach_by_form": by_form,
            "heldout": {r["form"]: r["heldout_loglik"] for r in selection["candidates"]},
            "verdicts": {h["id"]: h["verdict"] for h in auto["hypotheses"]}}


def record(tasks: list[str], learners: list[str], seeds: list[int], store: Path) -> None:
    """Every requested cell not yet recorded, each written out as soon as it is done."""
    done = json.loads(RECORDED.read_text()) if RECORDED.is_file() else {"cells": []}
    have = {(c["task"], c["learner"], c["seed"]) for c in done["cells"]}
    for seed in seeds:
        for task in tasks:
            for learner in learners:
                if (task, learner, seed) in have:
                    continue
                print(f"zoo_teach: {task} {learner} seed {seed}", file=sys.stderr, flush=True)
                commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
                done["cells"].append({**cell(task, learner, seed, store), "commit": commit})
                RECORDED.parent.mkdir(parents=True, exist_ok=True)
                RECORDED.write_text(json.dumps(done, indent=1, sort_keys=True) + "\n")


def row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _ratio_cells(cells: list[dict[str, Any]]) -> list[str]:
    """Mean AUCs over a group's seeds, Active Teach / Oracle, and each robot's cut below Passive Learn."""
    mean = {b: float(np.mean([c["aucs"][b] for c in cells])) for b in BASELINES}
    at, oracle, passive = mean["active-teach"], mean["oracle"], mean["passive-learn"]
    cut = 1 - at / passive
    ok = at / oracle <= RATIO_MAX and cut >= CUT_MIN
    oracle_note = "" if 1 - oracle / passive >= CUT_MIN else " (Oracle itself not 30 % below)"
    return [f"{at:.2f}", f"{oracle:.2f}", f"{at / oracle:.2f}x", f"{passive:.2f}", f"{100 * cut:.0f} %",
            ("yes" if ok else "no") + oracle_note]


def _holds(task: str, learner: str, form: str) -> str:
    """Form.holds for the cell's family; a family that gates another rule (threshold) also names its ungated rule's answer."""
    from midle_cli.learners import family, learner_config
    from midle_cli.model.forms import FORMS
    from midle_cli.tasks import TASKS as BUILT

    spec = learner_spec(task, learner)
    config = learner_config(BUILT[task](), spec["name"], {k: v for k, v in spec.items() if k != "name"})
    answer = FORMS[form].holds(config.name)
    ungated = FORMS[form].holds(config.rule) if family(config.name).wraps_rule else answer
    return answer if ungated == answer else f"{answer}, ungated {ungated}"


def tables(recorded: dict[str, Any]) -> dict[str, str]:
    """{table name: Markdown body}: teaching per task x learner, and how auto chose."""
    cells = recorded["cells"]
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for c in cells:
        groups.setdefault((c["task"], c["learner"]), []).append(c)
    head = [row(["task", "learner", "seeds", "auto chose", "the form holds the rule", "Active Teach", "Oracle", "AT / Oracle",
                 "Passive", "AT below Passive", "<= 1.3x Oracle and >= 30 % below Passive"]), row(["---"] * 11)]
    body = []
    for (task, learner), group in sorted(groups.items(), key=lambda kv: (TASKS.index(kv[0][0]), list(LEARNERS).index(kv[0][1]))):
        counts = sorted(Counter(c["chosen"] for c in group).items())
        chose = ", ".join(f"{f} x{n}" for f, n in counts)
        held = ", ".join(_holds(task, learner, f) + (f" ({f})" if len(counts) > 1 else "") for f, _ in counts)
        body.append(row([task, f"`{learner}`", ",".join(str(c["seed"]) for c in sorted(group, key=lambda c: c["seed"])), chose,
                         held, *_ratio_cells(group)]))
    near = [c for c in cells if c["active_teach_by_form"][c["chosen"]] <= NEAR * min(c["active_teach_by_form"].values())]
    pairs = [(c["heldout"][f], auc) for c in cells for f, auc in c["active_teach_by_form"].items()]
    rho = stats.spearmanr([h for h, _ in pairs], [-a for _, a in pairs]).statistic if len(pairs) > 2 else float("nan")
    commits = sorted({c.get("commit", recorded.get("commit", "?")) for c in cells})
    note = (f"\nMeasured at {', '.join(commits)} (claims/zoo_teach.py): each cell is the default study's chain at its pipeline "
            f"seed, 20 evaluation seeds x 10 episodes; mean theta-error AUC over the seeds listed. auto's choice is within "
            f"{NEAR}x of the better candidate's Active Teach AUC in {len(near)} of {len(cells)} cells "
            f"({100 * len(near) / max(len(cells), 1):.0f} %); Spearman rank correlation between a candidate's held-out "
            f"log-likelihood and minus its Active Teach AUC, over every candidate x cell: {rho:.2f} (n = {len(pairs)}).\n")
    return {"zoo-teach": "\n".join(head + body) + "\n" + note}


def main() -> None:
    """`record`: run the cells asked for (every task, learner and seed 0-2 by default)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=["record"])
    parser.add_argument("--task", action="append", choices=TASKS)
    parser.add_argument("--learner", action="append", choices=list(LEARNERS))
    parser.add_argument("--seed", action="append", type=int)
    parser.add_argument("--store", type=Path, default=Path(tempfile.gettempdir()) / "midle-zoo-store")
    args = parser.parse_args()
    record(args.task or list(TASKS), args.learner or list(LEARNERS), args.seed or [0, 1, 2], args.store)


if __name__ == "__main__":
    main()
