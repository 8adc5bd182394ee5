"""Record how each learner family of the zoo learns without a trained robot, and write docs/learners.md's tables from it.

`python claims/zoo.py record` rolls out Passive Learn and Random against every learner family the
lunar lander and the robot arm list, at the task's default constants, over 20 evaluation seeds x
10 episodes: each seed's episodes are one job of `midle evaluate` (its own job spec through
midle_cli.stages.evaluate.run_job, so the numbers are what evaluate would record), and sweeps the
likelihood learner's eta under Passive Learn. It writes claims/recorded/zoo/untrained.json.
`make readme-tables` (claims/readme_tables.py) writes the tables into docs/learners.md between their markers,
with every other generated table.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.learners import learner_config
from midle_cli.stages.evaluate import run_job
from midle_cli.tasks import Task, task_class
from midle_cli.teaching.people import PRIOR, SHARED_STREAMS

ROOT = Path(__file__).resolve().parents[1]
RECORDED = ROOT / "claims" / "recorded" / "zoo" / "untrained.json"  # a folder of its own: recorded/*.json are the study's chains
TASKS = ("lunar-lander", "robot-arm")
BASELINES = ("passive-learn", "random")
SEEDS, EPISODES, ALPHA = 20, 10, 0.5
LIKELIHOOD_ETAS = (0.0002, 0.001, 0.005, 0.02, 0.1, 0.5)
"""The likelihood learner's eta under Passive Learn: the default 0.0002 up to steps that jump across the bounds."""


def job(task: Task, learner: dict[str, Any], baseline: str) -> dict[str, np.ndarray]:
    """One untrained baseline against one learner, every seed's episodes drawn as evaluate draws them."""
    spec = {"baseline": baseline, "seed": 0, "seeds": list(range(SEEDS)), "episodes": EPISODES, "task": TaskRecord.of(task).to_json(),
            "learner": learner, "alpha": ALPHA, "physics": "linear", "random_scale": None, "policy": None, "model": None,
            "people": PRIOR, "streams": SHARED_STREAMS}  # as untrained.json was recorded: every person at theta_0, seed s on Generator(s)
    return run_job(spec)


def measured(task: Task, rows: dict[str, np.ndarray]) -> dict[str, Any]:
    """theta-error AUC (mean over episodes, std of the per-seed means) and the mean theta error at the first and last step."""
    auc = rows["episode:theta_error_auc"].reshape(SEEDS, EPISODES)
    error = rows["theta_error"].reshape(SEEDS * EPISODES, task.steps)
    return {"auc_mean": round(float(auc.mean()), 4), "auc_seed_std": round(float(auc.mean(1).std(ddof=1)), 4),
            "theta_error_first": round(float(error[:, 0].mean()), 4), "theta_error_last": round(float(error[:, -1].mean()), 4)}


def record() -> dict[str, Any]:
    """Every family x task x untrained baseline, and the likelihood sweep."""
    out: dict[str, Any] = {"commit": _commit(), "seeds": SEEDS, "episodes": EPISODES, "alpha": ALPHA, "families": [], "likelihood_sweep": []}
    for name in TASKS:
        task = task_class(name)()
        for learner in task.learners:
            cfg = learner_config(task, learner).to_json()
            out["families"].append({"task": name, "learner": learner, "settings": cfg,
                                    **{b: measured(task, job(task, cfg, b)) for b in BASELINES}})
            print(f"zoo: {name} {learner}", file=sys.stderr, flush=True)
        for eta in LIKELIHOOD_ETAS:
            rows = job(task, learner_config(task, "likelihood", {"eta": eta}).to_json(), "passive-learn")
            theta = rows["theta"].reshape(SEEDS * EPISODES, task.steps, -1)[:, -1]
            out["likelihood_sweep"].append({"task": name, "eta": eta, **measured(task, rows),
                                            "theta_last_mean": [round(float(v), 4) for v in theta.mean(0)],
                                            "theta_last_std": [round(float(v), 4) for v in theta.std(0)]})
    return out


def _commit() -> str:
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "midle_cli"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    return head + (" (midle_cli modified)" if dirty else "")


def row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def tables(recorded: dict[str, Any]) -> dict[str, str]:
    """{table name: Markdown body} from a recording."""
    by = {(r["task"], r["learner"]): r for r in recorded["families"]}
    learners = list(dict.fromkeys(r["learner"] for r in recorded["families"]))
    head = [row(["learner", *(f"{t}: {b}" for t in TASKS for b in ("Passive AUC", "Random AUC", "Passive error first → last"))]),
            row(["---"] * (1 + 3 * len(TASKS)))]
    body = []
    for learner in learners:
        cells = [f"`{learner}`"]
        for t in TASKS:
            r = by.get((t, learner))
            if r is None:
                cells += ["", "", ""]
                continue
            p, q = r["passive-learn"], r["random"]
            cells += [f"{p['auc_mean']:.2f} ± {p['auc_seed_std']:.2f}", f"{q['auc_mean']:.2f} ± {q['auc_seed_std']:.2f}",
                      f"{p['theta_error_first']:.3f} → {p['theta_error_last']:.3f}"]
        body.append(row(cells))
    note = (f"\nMeasured at {recorded['commit']}, {recorded['seeds']} evaluation seeds x {recorded['episodes']} episodes, "
            f"alpha {recorded['alpha']}: mean theta-error AUC per episode ± the std of the {recorded['seeds']} per-seed means.\n")
    sweep = [row(["task", "eta", "Passive AUC", "error first → last", "theta at the last step, mean (std)"]), row(["---"] * 5)]
    for r in recorded["likelihood_sweep"]:
        theta = ", ".join(f"{m:.3f} ({s:.3f})" for m, s in zip(r["theta_last_mean"], r["theta_last_std"]))
        sweep.append(row([r["task"], f"{r['eta']:g}", f"{r['auc_mean']:.2f}", f"{r['theta_error_first']:.3f} → {r['theta_error_last']:.3f}",
                          theta]))
    return {"zoo": "\n".join(head + body) + "\n" + note, "likelihood-sweep": "\n".join(sweep) + "\n"}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=["record"], help="record: run the rollouts and write the recording")
    parser.parse_args()
    RECORDED.write_text(json.dumps(record(), indent=1) + "\n")
    print(f"written {RECORDED.relative_to(ROOT)}; now: make readme-tables", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
