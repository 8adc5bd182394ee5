"""Write the generated tables of README.md and docs/ from the recorded artifacts, between their markers.

The tables come from the report stats.json of each chain of claims/study.toml, recorded under
claims/recorded/ by `make claims`, from benchmarks/results.json, written by `make bench`, from
the paper artifact's claims.json that `make paper` records as claims/recorded/paper.json, and,
for docs/configuration.md, from the settings dataclasses themselves (settings_table.py). Each
table sits in one file, README.md or a page under docs/, between ``<!-- table NAME -->`` and
``<!-- /table NAME -->``; run `make readme-tables` (this script) after re-recording or adding a
setting, and `--check` to fail, naming each stale file, when a file differs from what the
recordings give (tests/test_readme_tables.py does the same).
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

import settings_table  # noqa: E402
import zoo  # noqa: E402
import zoo_teach  # noqa: E402
from record import STUDY, recording  # noqa: E402

from midle_cli import pipeline  # noqa: E402
from midle_cli.coercion import build_task  # noqa: E402
from midle_cli.config import FitConfig, SimulateConfig  # noqa: E402
from midle_cli.learners import family as learner_family  # noqa: E402
from midle_cli.learners import learner_config  # noqa: E402
from midle_cli.model import FORMS  # noqa: E402
from midle_cli.model.forms import AUTO  # noqa: E402
from midle_cli.reporting.paper import table as claims_table  # noqa: E402
from midle_cli.tasks import task_class  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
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
    ("fit_auto_lander_vs_transformer", "fit.arch=auto (every default candidate and its held-out score) vs the default fit, lander demos",
     "× the time"),
    ("fit_auto_g1_vs_transformer", "fit.arch=auto vs the default fit, G1-sized demos", "× the time"),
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


HOLDS = "f_phi's form holds the learner's rule"
HOLDS_ANSWERS = ("yes", "in a limit", "general", "no", "no f_phi", "not recorded")
"""Form.holds's answers (and a chain without a fit, or an auto fit whose choice is not recorded), in the summary's order."""


def holds(chain: pipeline.Chain, stats: dict | None, bare: bool = False) -> str:
    """Whether the chain's fitted form holds its simulated learner's rule (Form.holds: yes, in a limit, general, no), and the form.

    A family that gates another rule (threshold) is in no form's family; where its ungated rule
    gets another answer, the cell says so. Under fit.arch=auto the form is the one the fit chose.
    ``bare``: the answers alone, as the summary groups chains.
    """
    if "fit" not in chain.stages:
        return "no f_phi"
    form = shown = chain.settings.get("fit", {}).get("arch", FitConfig.arch)
    if form == AUTO:
        form = (((stats or {}).get("fit") or {}).get("selection") or {}).get("chosen")
        if form is None:
            return "not recorded" if bare else "auto, its choice not recorded"
        shown = f"auto: {form}"
    config = learner_config(build_task(chain.task, chain.task_values), chain.learner, chain.learner_values)
    answer = FORMS[form].holds(config.name)
    ungated = FORMS[form].holds(config.rule) if learner_family(config.name).wraps_rule else answer
    if bare:
        return answer if ungated == answer else f"{answer}, ungated {ungated}"
    return f"{answer} ({shown}" + ("" if ungated == answer else f"; its ungated {config.rule} rule: {ungated}") + ")"


def _holds_order(answer: str) -> tuple[int, str]:
    return HOLDS_ANSWERS.index(answer.split(",")[0]), answer


def h1_table(recorded: list[tuple[pipeline.Chain, dict | None]]) -> list[str]:
    """One row per chain that fits without teaching: the fit's log-likelihood and theta error, and H1."""
    out = [row(["task, learner, settings", "val log-lik per step, epoch 0 → best", "theta error, epoch 0 → best",
                "reference (theta^_0 held)", HOLDS, "H1"]), row(["---"] * 6)]
    for chain, stats in recorded:
        if "teach" in chain.stages or "fit" not in chain.stages:
            continue
        if stats is None:
            out.append(row([label(chain), NOT_RECORDED, "", "", holds(chain, None), ""]))
            continue
        f = stats["fit"]
        ratio = f["theta_error_best"] / f["theta_error_epoch0"]
        vs_ref = f["theta_error_best"] / f["theta_error_reference_best"]
        out.append(row([label(chain), f"{num(f['val_loglik_epoch0'])} → {num(f['val_loglik_best'])}",
                        f"{num(f['theta_error_epoch0'])} → {num(f['theta_error_best'])} ({num(ratio, 2)}×)",
                        f"{num(f['theta_error_reference_best'])} (model {num(vs_ref, 2)}×)", holds(chain, stats),
                        verdict(stats, "H1")]))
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
    out = [row(["task", *(names[b] for b in family), HOLDS, *hypotheses]), row(["---"] * (len(family) + 4))]
    last = {c.pool: c.name for c, _ in recorded if c.pool is not None}
    for chain, stats in recorded:
        if "evaluate" not in chain.stages or chain.task not in _tasks(family):
            continue
        seed = f", seed {chain.seed}" if chain.pool is not None and not chain.seed else ""
        out.append(_evaluation_row(label(chain) + seed, stats, family, cell, hypotheses, holds(chain, stats)))
        if chain.pool is not None and last[chain.pool] == chain.name:
            members = [c.seed for c, _ in recorded if c.pool == chain.pool]
            what = f"{label(dataclasses.replace(chain, seed=None))}, seeds {', '.join(map(str, members))} pooled"
            held = "; ".join(dict.fromkeys(holds(c, s) for c, s in recorded if c.pool == chain.pool))  # auto may choose per seed
            out.append(_evaluation_row(f"**{what}**", (pooled or {}).get(chain.pool), family, cell, hypotheses, held))
    return out


def _evaluation_row(first: str, stats: dict | None, family: tuple[str, ...], cell: Callable[[dict, str], str],
                    hypotheses: tuple[str, str], held: str) -> str:
    if stats is None:
        return row([first, NOT_RECORDED, *[""] * (len(family) - 1), held, "", ""])
    return row([first, *(cell(stats, b) for b in family), held, *(pooled_verdict(stats, h) for h in hypotheses)])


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


CLAIMS = {  # claim: what it says, in a few words (midle_cli/reporting/hypotheses.py states each in full)
    "H1": "f_phi, fitted by likelihood, predicts theta_t",
    "H2": "Active Teach aligns theta near Oracle, ahead of Passive, Random",
    "H3": "the robot stops intervening once theta is aligned",
    "H4": "Learning Assist aligns theta faster than Static Assist",
    "H5": "Learning Assist has a lower task cost than Static Assist",
    "H6": "people taught actively become optimal faster (user study)",
    "H7": "people taught actively feel they learned faster (survey)",
}


def _tested(reports: list[dict], hid: str) -> tuple[int, int]:
    """(supported, tested) over reports, each model (H1), evaluation (H2-H5) or demos (H6) counted once."""
    what = {"H1": "fit", "H6": "demos"}.get(hid, "evaluation")
    verdicts: dict[str, str] = {}
    for stats in reports:
        h = next(h for h in stats["hypotheses"] if h["id"] == hid)
        if h["verdict"] != "not testable":
            verdicts.setdefault((stats.get(what) or {}).get("id") or stats["id"], h["verdict"])
    return sum(v == "supported" for v in verdicts.values()), len(verdicts)


def summary_table(recorded: list[tuple[pipeline.Chain, dict | None]], pooled: dict[str, dict | None], paper: Path) -> list[str]:
    """One row per claim: how often it holds in `make paper`'s study and in `make claims`' chains, each seed alone and pooled; then holds_table."""
    rows = json.loads(paper.read_text())["claims"] if paper.is_file() else None
    chains = [s for _, s in recorded if s is not None]
    pools = [s for s in pooled.values() if s is not None]

    def count(reports: list[dict], hid: str) -> str:
        held, tested = _tested(reports, hid)
        return f"{held} of {tested}" if tested else "—"

    out = [row(["claim", "in short", "`make paper`: supported (agree with the paper)", "`make claims`: supported", "pooled"]),
           row(["---"] * 5)]
    for hid, what in CLAIMS.items():
        mine = [r for r in rows or [] if r["claim"] == hid and r["verdict"] != "not testable"]
        held = sum(r["verdict"].startswith("supported") for r in mine)
        agree = sum(r["agrees"] is True for r in mine)
        made = "not recorded" if rows is None else f"{held} of {len(mine)} ({agree} agree)" if mine else "—"
        out.append(row([hid, what, made, count(chains, hid), count(pools, hid)]))
    return out + ["", *holds_table(recorded, count)]


def holds_table(recorded: list[tuple[pipeline.Chain, dict | None]], count: Callable[[list[dict], str], str]) -> list[str]:
    """`make claims`' count of each claim split by whether f_phi's form holds the chain's learner's rule, a column per answer."""
    groups: dict[str, list[dict]] = {}
    for chain, stats in recorded:
        if stats is not None and chain is not None:
            groups.setdefault(holds(chain, stats, bare=True), []).append(stats)
    answers = sorted(groups, key=_holds_order)
    header = [answer.replace(", ungated ", " (its ungated rule: ") + (")" if ", ungated " in answer else "") for answer in answers]
    return [row(["claim: `make claims` supported, where f_phi's form holds the rule", *header]), row(["---"] * (len(answers) + 1)),
            *(row([hid, *(count(groups[a], hid) for a in answers)]) for hid in CLAIMS)]


def fit_label(chain: pipeline.Chain) -> str:
    """What made a chain's model: task, learner, their constants, the demos, the form, the start and Dyna rounds."""
    learner = chain.learner or task_class(chain.task).default_learner
    given = [f"task.{k}={v}" for k, v in chain.task_values.items() if k != "name"]
    given += [f"learner.{k}={v}" for k, v in chain.learner_values.items() if k != "name"]
    demos = chain.settings.get("simulate", {}).get("episodes", SimulateConfig.episodes)
    given += [f"{demos} demos"] if demos != SimulateConfig.episodes else []
    given += [f"fit.{k}={chain.settings['fit'][k]}" for k in ("arch", "start", "confidence", "ensemble") if k in chain.settings.get("fit", {})]
    given += [f"round {chain.rounds} of Dyna"] if chain.rounds > 1 else []
    return ", ".join([chain.task, learner, *given]).replace("|", "\\|")


def response_table(recorded: list[tuple[pipeline.Chain, dict | None]]) -> list[str]:
    """One row per model the chains fitted (a model two chains share, once): its theta error and its response to the held-out robot."""
    out = [row(["f_phi: task, learner, settings", "seed", "theta error (theta^_0 held)", "response slope / correlation per entry"]),
           row(["---"] * 4)]
    for chain, stats in recorded:
        fit = (stats or {}).get("fit")
        if fit is None:
            continue
        response = fit.get("response") or {}
        each = ", ".join(f"{k} {num(v, 2)} / {num(response['correlation'][k], 2)}" for k, v in response.get("slope", {}).items())
        line = row([fit_label(chain), str(chain.seed), f"{num(fit['theta_error_best'])} ({num(fit['theta_error_reference_best'])})",
                    each or "not scored"])
        if line not in out:  # chains that share a fit (or refit the same model) show it once
            out.append(line)
    return out


def dyna_table(recorded: list[tuple[pipeline.Chain, dict | None]], study: pipeline.Study) -> list[str]:
    """Per chain of Dyna rounds: the f_phi baseline's theta-error AUC each round at each seed, its ratio to Oracle's, f_phi's response."""
    out: list[str] = []
    stats = {c.name: s for c, s in recorded}
    for pool, members in study.pools.items():
        if members[0].rounds < 2:
            continue
        runs = [stats.get(c.name) for c in members]
        out += [f"**{label(dataclasses.replace(members[0], seed=None))}** (chain `{pool}`)", ""]
        out += [row(["round", *(f"seed {c.seed}" for c in members)]), row(["---"] * (len(members) + 1))]
        for r in range(members[0].rounds):
            out.append(row([str(r + 1), *(_dyna_cell(s["rounds"][r]) if s and len(s.get("rounds", [])) > r else NOT_RECORDED for s in runs)]))
        first = [s["rounds"][0]["theta_error_auc"] if s and s.get("rounds") else {} for s in runs]
        others = [b for b in ("passive-learn", "random", "static-assist", "oracle") if any(b in f for f in first)]
        out.append(row([" / ".join(others), *(" / ".join(num(f.get(b)) for b in others) for f in first)]))
        out.append("")
    entries = "per theta entry in the task's order" if out else ""
    return out + [f"Each cell: the f_phi baseline's theta-error AUC (its ratio to Oracle's; the correlation of f_phi's predicted "
                  f"change of theta with the true change on the held-out robot, {entries}). The last row: the other baselines, "
                  "which f_phi does not enter, in round 1."] if out else ["no chain of Dyna rounds in the study"]


def _dyna_cell(r: dict[str, Any]) -> str:
    planned = next(b for b in ("active-teach", "learning-assist") if b in r["theta_error_auc"])
    corr = " / ".join(num(v, 2) for v in (r.get("response") or {}).get("correlation", {}).values())
    return f"{num(r['theta_error_auc'][planned])} ({num(r['oracle_ratio'], 3)}×; {corr or 'not scored'})"


STARTUP = [  # (results.json key stem of `make bench`'s startup benchmark, the process)
    ("python_start", "a bare `python -c pass`, the yardstick"),
    ("cli_noop_start", "`midle ls` on an empty store"),
    ("cli_help_start", "`midle --help`"),
    ("pipeline_up_to_date", "`midle pipeline`, every step up to date (a small study of the default study's shape)"),
]


def startup_table(results: dict[str, Any]) -> list[str]:
    """Whole-process times of commands with nothing to do, and the small study run here and on a 2-worker LocalCluster."""
    missing = [f"{key}_s" for key, _ in STARTUP if f"{key}_s" not in results]
    if missing:
        raise SystemExit(f"{BENCH}: no {', '.join(missing)}; fix: run `make bench` (its startup benchmark)")
    out = [row(["process", "wall s", "CPU s", "× Python"]), row(["---"] * 4)]
    out += [row([what, num(results[f"{key}_s"]), num(results.get(f"{key}_cpu_s")),
                 num(results[f"{key}_s"] / results["python_start_s"])]) for key, what in STARTUP]
    local, dask = results.get("pipeline_local_first_run_s"), results.get("pipeline_dask_first_run_s")
    out += ["", row(["the small study from an empty store", "wall s"]), row(["---"] * 2),
            row(["`midle pipeline` (local: steps one after another, teach steps side by side)", num(local)]),
            row(["`midle pipeline --backend dask` (a 2-worker LocalCluster)", num(dask) if dask else "not measured (no dask extra)"])]
    m = results.get("machine", {})
    return out + ["", f"Measured by `make bench` (benchmarks `startup`, each time the median of several runs, and "
                      f"`pipeline_backends`, one run each) with Python {m.get('python')}, torch {m.get('torch')}, "
                      f"{m.get('threads')} threads ({m.get('processor')})."]


LIVE = [  # (results.json key stem of `make bench`'s live benchmark, what is served, target of server compute p99 in ms)
    ("live_ppo_filter", "one person, PPO robot tracking theta with the command filter", 5.0),
    ("live_eight_ppo", "eight people at once at 5 Hz, PPO + filter", 50.0),
    ("live_planner", "one person, planner through f_phi as served (every step of a session)", 50.0),
    ("live_planner_warm", "the same session's warm-started steps (all but the first)", 50.0),
    ("live_planner_full", "one person, planner with the policy's teach.mpc on every step (--warm-iterations 0)", 50.0),
]


def live_table(results: dict[str, Any]) -> list[str]:
    """`midle serve`'s compute per step (wall and the server thread's CPU), against issue 33's targets, and the planners' AUC."""
    if "live_ppo_filter_compute_ms_p99" not in results:
        return [f"not measured: run `make bench` ({BENCH.name}, its live benchmark)"]

    def ms(stem: str, part: str) -> str:
        return num(results.get(f"{stem}_{part}"))

    out = [row(["served", "compute p50 ms", "compute p99 ms", "CPU mean ms", "target p99 ms", "held"]), row(["---"] * 6)]
    for stem, what, target in LIVE:
        p99 = results.get(f"{stem}_compute_ms_p99")
        out.append(row([what, ms(stem, "compute_ms_p50"), ms(stem, "compute_ms_p99"), ms(stem, "cpu_ms_mean"), num(target),
                        "n/a" if p99 is None else ("yes" if p99 <= target else "no")]))
    part = {name: num(results.get(f"live_ppo_filter_{name}_cpu_ms_mean")) for name in ("observe", "act", "heed")}
    out += ["", f"The PPO step's parts in CPU time (mean): before the reply, the command filter's move through f_phi "
            f"{part['observe']} ms and the network {part['act']} ms; after it, between steps, the filter's update on the "
            f"person's command {part['heed']} ms. CPU times are counted in scheduler ticks (`cpu_ms` in the protocol): only "
            "means are costs."]
    if "live_planner_ready_ms" in results:
        out += [f"A planner session's hello took {num(results['live_planner_ready_ms'])} ms to its ready: the session's first plan is "
                "searched there, from the x_0 that `midle drive` sends."]
    if "live_planner_auc_ratio" in results:
        r = results
        out += [f"Active Teach's theta-error AUC in `midle evaluate` ({r['live_planner_auc_seeds']} seeds of 10 episodes, same model): "
                f"today's planner {num(r['live_planner_auc_full'])}, the served one ({r['live_planner_auc_warm_iterations']} iteration(s) "
                f"per warm-started step, searched between steps) {num(r['live_planner_auc_served'])}, "
                f"{num(r['live_planner_auc_ratio'])}x (target <= 1.05x; per seed {num(r.get('live_planner_auc_ratio_seed_min'))} to "
                f"{num(r.get('live_planner_auc_ratio_seed_max'))}, standard error {num(r.get('live_planner_auc_ratio_seed_se'))}); "
                f"Passive Learn {num(r['live_planner_auc_passive'])}."]
    return out + [f"Load average {num(results.get('live_load_avg_start'), 2)} to {num(results.get('live_load_avg_end'), 2)} on "
                  f"{results.get('live_cores')} cores: on shared cores wall times are only comparable with figures measured beside them."]


def tables(study_path: Path = STUDY, bench: Path = BENCH, record: Callable[[str], Path] = recording, paper: Path = PAPER) -> dict[str, str]:
    """Every table's text by marker name, from the recordings of the study's chains, the benchmark results and the settings."""
    study = pipeline.load(study_path)

    def read(name: str) -> dict | None:
        return json.loads(record(name).read_text()) if record(name).is_file() else None

    recorded = [(c, read(c.name)) for c in study.chains]
    pooled = {name: read(name) for name in study.pools}
    results = json.loads(bench.read_text()) if bench.is_file() else None
    unmeasured = [f"not measured: run `make bench` ({bench.name})"]
    out = {
        "summary": summary_table(recorded, pooled, paper),
        "h1": h1_table(recorded),
        "response": response_table(recorded),
        "teaching": evaluation_table(recorded, TEACHING, teaching_cell, ("H2", "H3"), pooled),
        "dyna": dyna_table(recorded, study),
        "assistance": evaluation_table(recorded, ASSISTANCE, assistance_cell, ("H4", "H5"), pooled),
        "speed": speed_table(results) if results else unmeasured,
        "stages": stage_table(results) if results else unmeasured,
        "startup": startup_table(results) if results else unmeasured,
        "live": live_table(results) if results else unmeasured,
        "paper": paper_table(paper),
        **settings_table.tables(),
    }
    made = {name: "\n".join(lines) + "\n" for name, lines in out.items()}
    made |= zoo.tables(json.loads(zoo.RECORDED.read_text())) if zoo.RECORDED.is_file() else {}
    return made | (zoo_teach.tables(json.loads(zoo_teach.RECORDED.read_text())) if zoo_teach.RECORDED.is_file() else {})


def fill(text: str, made: dict[str, str], where: str = "README.md") -> str:
    """One file's text with each marked block replaced by its table; a marker of a table that does not exist is an error."""
    unknown = sorted({m.group("name") for m in BLOCK.finditer(text)} - set(made))
    if unknown:
        raise SystemExit(f"{where}: markers for unknown tables {unknown}; fix: remove them, or add the table to tables() "
                         f"(known: {', '.join(sorted(made))})")
    return BLOCK.sub(lambda m: m.group(1) + made[m.group("name")] + m.group(4), text)


def documents(root: Path = ROOT) -> list[Path]:
    """The files that may hold generated tables: README.md and every Markdown page under docs/."""
    return [root / "README.md", *sorted((root / "docs").rglob("*.md"))]


def render(root: Path = ROOT, made: dict[str, str] | None = None) -> dict[Path, tuple[str, str]]:
    """{file: (its text, its text with fresh tables)} for every document; each table must sit in exactly one place."""
    made = tables() if made is None else made
    out: dict[Path, tuple[str, str]] = {}
    places: dict[str, list[str]] = {}
    for path in documents(root):
        text = path.read_text()
        where = str(path.relative_to(root))
        out[path] = (text, fill(text, made, where))
        for m in BLOCK.finditer(text):
            places.setdefault(m.group("name"), []).append(where)
    unplaced = sorted(set(made) - set(places))
    twice = {name: files for name, files in places.items() if len(files) > 1}
    if unplaced or twice:
        raise SystemExit(f"tables without markers {unplaced}, tables placed more than once {twice}; fix: each of {sorted(made)} "
                         "needs one '<!-- table NAME -->' ... '<!-- /table NAME -->' block in README.md or a page of docs/")
    return out


def stale(root: Path = ROOT, made: dict[str, str] | None = None) -> list[str]:
    """The documents (relative paths) whose tables differ from what the recordings, benchmarks and settings give."""
    return [str(path.relative_to(root)) for path, (old, new) in render(root, made).items() if old != new]


def write_all(root: Path = ROOT) -> list[str]:
    """Rewrite every document whose tables are stale; the relative paths of those rewritten."""
    changed = []
    for path, (old, new) in render(root).items():
        if new != old:
            path.write_text(new)
            changed.append(str(path.relative_to(root)))
    return changed


def main() -> None:
    """Rewrite the documents' tables, or with --check exit 1 naming each document whose tables differ from the recordings."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 naming each file whose tables are stale")
    args = parser.parse_args()
    if args.check:
        bad = stale()
        if bad:
            raise SystemExit(f"{', '.join(bad)}: tables differ from the recordings, benchmarks or settings; fix: make readme-tables")
        return
    changed = write_all()
    print(f"updated: {', '.join(changed)}" if changed else f"unchanged: {len(documents())} files")


if __name__ == "__main__":
    main()
