"""Write README.md's reproduction and speed tables from the recorded artifacts, between their markers.

The tables come from the report stats.json of each chain of claims/study.toml, recorded under
claims/recorded/ by `make claims`, from benchmarks/results.json, written by `make bench`, and from
the paper artifact's claims.json that `make paper` records as claims/recorded/paper.json.
Each table sits in README.md between ``<!-- table NAME -->`` and ``<!-- /table NAME -->``; run
`make readme-tables` (this script) after re-recording, and `--check` to fail when the README
differs from what the recordings give (tests/test_readme_tables.py does the same).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from record import STUDY, recording  # noqa: E402

from midle_cli import pipeline  # noqa: E402
from midle_cli.config import SimulateConfig  # noqa: E402
from midle_cli.reporting.paper import table as claims_table  # noqa: E402
from midle_cli.tasks import task_class  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BENCH = ROOT / "benchmarks" / "results.json"
PAPER = ROOT / "claims" / "recorded" / "paper.json"
BLOCK = re.compile(r"(<!-- table (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /table (?P=name) -->)", re.S)
NOT_RECORDED = "not recorded: run `make claims`"
TEACHING = ("active-teach", "oracle", "passive-learn", "random")
ASSISTANCE = ("learning-assist", "oracle", "static-assist", "random")
BEFORE = "46c0a4a"  # the code the speed table's before column was measured on
SPEED = [  # (results.json key, what it measures, unit)
    ("dare_forward_us_per_system", "DARE forward, 2-state 1-input doubling kernel (20k random systems, 1 thread like a stage)", "µs per system"),
    ("dare_forward_speedup_vs_scipy", "DARE forward vs scipy's solve_discrete_are in a loop (same systems)", "× faster"),
    ("dare_lander_speedup_vs_scipy", "DARE forward vs scipy on the lander's models (B = [0, b], b in [0.05, 1.5]), 1 thread", "× faster"),
    ("dare_diagonal_systems_per_s", "DARE forward, closed form for diagonal 3x3 systems (200k), 2 threads", "systems/s"),
    ("dare_general_3x2_systems_per_s", "DARE forward, general doubling kernel (20k 3-state 2-input systems), 2 threads", "systems/s"),
    ("loglik_fwd_bwd_steps_per_s", "Boltzmann log-likelihood, forward and backward through the DARE", "steps/s"),
    ("simulate_steps_per_s", "simulate, batched learners (lunar lander)", "steps/s"),
    ("simulate_speedup_vs_loop", "simulate vs one episode at a time", "× faster"),
    ("mujoco_control_steps_per_s", "MuJoCo arm, batched velocity control (50 episodes)", "control steps/s"),
    ("mujoco_control_speedup_vs_one_at_a_time", "MuJoCo arm control vs one episode at a time", "× faster"),
    ("mujoco_physics_steps_per_s", "MuJoCo arm, raw physics", "physics steps/s"),
    ("fit_epoch_s", "fit, one epoch of the default model on 50 lander demos", "s"),
    ("fit_g1_epoch_s", "fit, one epoch of the default model on G1-sized demos (100 arm episodes x 360 frames)", "s"),
    ("fit_frames_per_s", "fit on G1-sized demos, training frames per second of an epoch", "frames/s"),
    ("teach_env_steps_per_s", "teaching env with f_phi in the loop (64 envs)", "env steps/s"),
    ("teach_env_speedup_vs_single", "teaching env vs one environment at a time", "× faster"),
    ("ppo_steps_per_s", "PPO training in the batched env (default teach settings)", "env steps/s"),
    ("mpc_plan_ms_per_episode_step", "MPC Oracle on the arm, one re-planning step of 64 episodes at once (default teach.mpc)", "ms per episode-step"),
    ("mpc_plan_speedup_vs_one_at_a_time", "MPC planning, 64 episodes at once vs one episode at a time", "× faster"),
    ("mpc_plan_dare_share", "MPC re-planning step's share spent in the DARE, forward and backward (its autograd function)", "of the step"),
]

STAGE_BEFORE = "3764dd6"  # the code the stage table's before column was measured on (the math-core issue's baseline)
STAGES = [  # (results.json key stem of `make bench`'s stages benchmark, what the command is)
    ("default_simulate", "`midle simulate --task lunar-lander --episodes 50`: the default study's demos"),
    ("default_fit", "`midle fit --epochs 50 --set fit.patience=50`: the default study's lander fit, every epoch run"),
    ("default_teach", "`midle teach --baseline active-teach`: the default study's Active Teach (150k PPO steps)"),
    ("g1_simulate", "`midle simulate --task robot-arm --episodes 100 --steps 360`: G1-sized demos"),
    ("g1_fit", "`midle fit --epochs 50 --set fit.patience=50` on the G1-sized demos"),
]

def num(value: float | None, digits: int = 3) -> str:
    """A number with ``digits`` significant digits, or 'n/a' for a missing one."""
    return "n/a" if value is None else f"{value:.{digits}g}"


def verdict(stats: dict[str, Any], hid: str) -> str:
    """A hypothesis's verdict with its p-value, or the criteria that failed, or why it was not testable."""
    h = next(h for h in stats["hypotheses"] if h["id"] == hid)
    p = f"p = {num(h['p_value'], 2)}" if h["p_value"] is not None else ""
    if h["verdict"] == "supported":
        return f"supported ({p})" if p else "supported"
    if h["verdict"] == "not testable":
        return "not testable"
    failed = [f"{c['name']} = {num(c['value'])}, needs {c['relation']} {c['threshold']:g}" for c in h["checks"] if c["passed"] is False]
    return "**not supported** (" + "; ".join(failed) + ")"


def label(chain: pipeline.Chain) -> str:
    """Task, learner, the constants given and a seed other than 0, as the table's first cell."""
    learner = chain.learner or task_class(chain.task).default_learner
    given = [f"task.{k}={v}" for k, v in chain.task_values.items() if k != "name"]
    given += [f"learner.{k}={v}" for k, v in chain.learner_values.items() if k != "name"]
    demos = chain.settings.get("simulate", {}).get("episodes", SimulateConfig.episodes)
    given += [f"{demos} demos"] if demos != SimulateConfig.episodes else []
    arch = chain.settings.get("fit", {}).get("arch")
    given += [f"fit.arch={arch}"] if arch else []
    start = chain.settings.get("fit", {}).get("start")
    given += [f"fit.start={start}"] if start else []
    planner = chain.settings.get("teach", {}).get("planner")
    given += [f"teach.planner={planner}"] if planner else []
    given += [f"teach.mpc.{k}={v}" for k, v in chain.settings.get("teach", {}).get("mpc", {}).items()]
    belief = chain.settings.get("teach", {}).get("belief")
    given += [f"teach.belief={belief}"] if belief else []
    given += [f"round {chain.rounds} of Dyna"] if chain.rounds > 1 else []
    given += [f"seed {chain.seed}"] if chain.seed else []
    return ", ".join([chain.task, learner, *given]).replace("|", "\\|")


def row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def h1_table(recorded: list[tuple[pipeline.Chain, dict | None]]) -> list[str]:
    """One row per chain that fits without teaching: the fit's log-likelihood and theta error, and H1."""
    out = [row(["task, learner, settings", "val log-lik per step, epoch 0 → best", "theta error, epoch 0 → best",
                "reference (theta^_0 held)", "H1"]), row(["---"] * 5)]
    for chain, stats in recorded:
        if "teach" in chain.stages or "fit" not in chain.stages:
            continue
        if stats is None:
            out.append(row([label(chain), NOT_RECORDED, "", "", ""]))
            continue
        f = stats["fit"]
        ratio = f["theta_error_best"] / f["theta_error_epoch0"]
        vs_ref = f["theta_error_best"] / f["theta_error_reference_best"]
        out.append(row([label(chain), f"{num(f['val_loglik_epoch0'])} → {num(f['val_loglik_best'])}",
                        f"{num(f['theta_error_epoch0'])} → {num(f['theta_error_best'])} ({num(ratio, 2)}×)",
                        f"{num(f['theta_error_reference_best'])} (model {num(vs_ref, 2)}×)", verdict(stats, "H1")]))
    return out


def metric(stats: dict, baseline: str, name: str) -> float | None:
    """The across-seed mean of a per-seed metric of one baseline in the report's evaluation summary."""
    for entry in stats["evaluation"]["summary"]:
        if entry["baseline"] == baseline:
            return entry["metrics"][name]["mean"]
    return None


def evaluation_table(recorded: list[tuple[pipeline.Chain, dict | None]], family: tuple[str, ...], cell: Callable[[dict, str], str],
                     hypotheses: tuple[str, str], pooled: dict[str, dict | None] | None = None) -> list[str]:
    """One row per chain that evaluates this family of baselines (each seed of a pooled chain), then the pooled row after its seeds."""
    names = {"active-teach": "Active Teach", "oracle": "Oracle", "passive-learn": "Passive Learn", "random": "Random",
             "learning-assist": "Learning Assist", "static-assist": "Static Assist"}
    out = [row(["task", *(names[b] for b in family), *hypotheses]), row(["---"] * (len(family) + 3))]
    last = {c.pool: c.name for c, _ in recorded if c.pool is not None}
    for chain, stats in recorded:
        if "evaluate" not in chain.stages or chain.task not in _tasks(family):
            continue
        seed = f", seed {chain.seed}" if chain.pool is not None and not chain.seed else ""
        out.append(_evaluation_row(label(chain) + seed, stats, family, cell, hypotheses))
        if chain.pool is not None and last[chain.pool] == chain.name:
            members = [c.seed for c, _ in recorded if c.pool == chain.pool]
            what = f"{label(dataclasses.replace(chain, seed=None))}, seeds {', '.join(map(str, members))} pooled"
            out.append(_evaluation_row(f"**{what}**", (pooled or {}).get(chain.pool), family, cell, hypotheses))
    return out


def _evaluation_row(first: str, stats: dict | None, family: tuple[str, ...], cell: Callable[[dict, str], str],
                    hypotheses: tuple[str, str]) -> str:
    if stats is None:
        return row([first, NOT_RECORDED, *[""] * (len(family) + 1)])
    return row([first, *(cell(stats, b) for b in family), *(pooled_verdict(stats, h) for h in hypotheses)])


def pooled_verdict(stats: dict[str, Any], hid: str) -> str:
    """The verdict, and for a pooled report how many of its evaluations support the hypothesis alone."""
    h = next(h for h in stats["hypotheses"] if h["id"] == hid)
    each = h.get("per_evaluation")
    alone = f"; alone: {sum(e['verdict'] == 'supported' for e in each)} of {len(each)} seeds" if each else ""
    return verdict(stats, hid) + alone


def _tasks(family: tuple[str, ...]) -> tuple[str, ...]:
    return ("lunar-lander", "robot-arm") if family == TEACHING else ("goal-influence", "preference-influence")


def teaching_cell(stats: dict, baseline: str) -> str:
    auc = metric(stats, baseline, "theta_error_auc")
    if baseline != "active-teach":
        return num(auc)
    last, first = metric(stats, baseline, "effort_last_quarter"), metric(stats, baseline, "effort_first_quarter")
    effort = None if last is None or not first else last / first
    return f"{num(auc)} (effort last / first quarter {num(effort, 2)})"


def assistance_cell(stats: dict, baseline: str) -> str:
    return f"{num(metric(stats, baseline, 'theta_error_auc'))} / {num(metric(stats, baseline, 'task_cost_total'))}"


def speed_table(results: dict[str, Any]) -> list[str]:
    """The benchmarks' numbers, each from results.json; a key it lacks is an error naming it."""
    missing = [key for key, _, _ in SPEED if key not in results]
    if missing:
        raise SystemExit(f"{BENCH}: no {', '.join(missing)}; fix: run `make bench`, or update SPEED in {Path(__file__).name}")
    out = [row(["what", "measured", f"before ({BEFORE})", "unit"]), row(["---"] * 4)]
    out += [row([what, num(results[key]), num(results[f"before_{key}"]) if f"before_{key}" in results else "", unit])
            for key, what, unit in SPEED]
    m = results.get("machine", {})
    return out + ["", f"Measured by `make bench` with Python {m.get('python')}, torch {m.get('torch')}, {m.get('threads')} threads "
                      f"({m.get('processor')}); the before column by the same benchmarks on the code of commit {BEFORE} "
                      f"(`PYTHONPATH=<its checkout> python benchmarks/run.py --prefix before_ NAMES`) in the same session."]


def stage_table(results: dict[str, Any]) -> list[str]:
    """Whole-command times of the stages the math core serves, now and at STAGE_BEFORE, the core's part, and what its speed-up predicts.

    predicted = before - before's math core + now's math core: the command's time had only the
    kernels changed since STAGE_BEFORE.
    """
    missing = [f"stage_{key}_s" for key, _ in STAGES if f"stage_{key}_s" not in results]
    if missing:
        raise SystemExit(f"{BENCH}: no {', '.join(missing)}; fix: run `make bench` (its stages benchmark)")

    def seconds(prefix: str, key: str, part: str = "") -> tuple[float, float] | None:
        cpu, wall = results.get(f"{prefix}stage_{key}{part}_cpu_s"), results.get(f"{prefix}stage_{key}{part}_s")
        return None if cpu is None or wall is None else (cpu, wall)

    def cell(value: tuple[float, float] | None) -> str:
        return "" if value is None else f"{num(value[0])} ({num(value[1])})"

    def predicted(key: str) -> tuple[float, float] | None:
        parts = [seconds("baseline_", key), seconds("baseline_", key, "_mathcore"), seconds("", key, "_mathcore")]
        if any(p is None for p in parts):
            return None
        (total_cpu, total_wall), (old_cpu, old_wall), (new_cpu, new_wall) = parts  # type: ignore[misc]
        return total_cpu - old_cpu + new_cpu, total_wall - old_wall + new_wall

    def load(prefix: str) -> str:
        start, end = results.get(f"{prefix}stages_load_avg_start"), results.get(f"{prefix}stages_load_avg_end")
        return "not measured" if start is None or end is None else f"{num(start, 2)} at the start, {num(end, 2)} at the end"

    def epochs(key: str) -> str:
        now, before = results.get(f"stage_{key}_epochs"), results.get(f"baseline_stage_{key}_epochs")
        return "" if now is None else f" ({now} epochs run" + ("" if before is None else f", before {before}") + ")"

    out = [row(["command", "CPU s (wall s)", "in the math core", f"before ({STAGE_BEFORE})", "in its math core",
                "predicted by the math core alone"]), row(["---"] * 6)]
    out += [row([what + epochs(key), cell(seconds("", key)), cell(seconds("", key, "_mathcore")), cell(seconds("baseline_", key)),
                 cell(seconds("baseline_", key, "_mathcore")), cell(predicted(key))]) for key, what in STAGES]
    return out + ["", f"Measured by `make bench` (benchmark `stages`; the before column by `PYTHONPATH=<a checkout of {STAGE_BEFORE}> "
                      "python benchmarks/run.py --prefix baseline_ stages`), each command a fresh process on an empty store; the "
                      "math core's seconds are its public functions' forward and backward (benchmarks/stage_probe.py). "
                      f"Load average of the machine: {load('')} (now); {load('baseline_')} (before). CPU seconds are the figure to "
                      "compare on a loaded machine; on idle cores they are the wall time of these one-threaded commands."]


def paper_table(path: Path) -> list[str]:
    """The claims table of `make paper`'s paper artifact (claims/recorded/paper.json), with the study's reports it read."""
    if not path.is_file():
        return ["not recorded: run `make paper`"]
    claims = json.loads(path.read_text())
    reports = ", ".join(f"{p['chain']} {p['report']}" for p in claims["parts"])
    return [*claims_table(claims["claims"]), "", f"Paper artifact {claims['id']} of study {claims['study']}; reports: {reports}."]


def tables(study_path: Path = STUDY, bench: Path = BENCH, record: Callable[[str], Path] = recording, paper: Path = PAPER) -> dict[str, str]:
    """Every table's text by marker name, from the recordings of the study's chains and the benchmark results."""
    study = pipeline.load(study_path)

    def read(name: str) -> dict | None:
        return json.loads(record(name).read_text()) if record(name).is_file() else None

    recorded = [(c, read(c.name)) for c in study.chains]
    pooled = {name: read(name) for name in study.pools}
    out = {
        "h1": h1_table(recorded),
        "teaching": evaluation_table(recorded, TEACHING, teaching_cell, ("H2", "H3"), pooled),
        "assistance": evaluation_table(recorded, ASSISTANCE, assistance_cell, ("H4", "H5"), pooled),
        "speed": speed_table(json.loads(bench.read_text())) if bench.is_file() else [f"not measured: run `make bench` ({bench.name})"],
        "stages": stage_table(json.loads(bench.read_text())) if bench.is_file() else [f"not measured: run `make bench` ({bench.name})"],
        "paper": paper_table(paper),
    }
    return {name: "\n".join(lines) + "\n" for name, lines in out.items()}


def fill(text: str, made: dict[str, str]) -> str:
    """The README text with each marked block replaced by its table; a marker without a table, or a table without one, is an error."""
    found = [m.group("name") for m in BLOCK.finditer(text)]
    unknown, unplaced = sorted(set(found) - set(made)), sorted(set(made) - set(found))
    if unknown or unplaced:
        raise SystemExit(f"README.md: markers for unknown tables {unknown}, tables without markers {unplaced}; "
                         f"fix: each of {sorted(made)} needs one '<!-- table NAME -->' ... '<!-- /table NAME -->' block")
    return BLOCK.sub(lambda m: m.group(1) + made[m.group("name")] + m.group(4), text)


def main() -> None:
    """Rewrite README.md's tables, or with --check exit 1 when they differ from the recordings."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 when README.md's tables are not the recordings'")
    args = parser.parse_args()
    text = README.read_text()
    new = fill(text, tables())
    if args.check:
        if new != text:
            raise SystemExit("README.md's tables differ from the recordings; fix: make readme-tables")
        return
    if new != text:
        README.write_text(new)
    print(f"{'updated' if new != text else 'unchanged'}: {README.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
