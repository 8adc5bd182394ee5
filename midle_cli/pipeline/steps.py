"""The steps of a chain: each resolves its stage's settings from the study and either plans (id, up to date?) or runs.

Every step hands the next the id of the artifact it made or found, never 'latest', so a chain
reads exactly its own lineage even while other chains publish into the same store. In a plan
(--dry-run) a step only computes the id its stage would give and looks it up; once one step
would run, the ids below it cannot be known and the steps there are "would run".
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from midle_cli.artifacts import Store, report_io
from midle_cli.coercion import build_task
from midle_cli.config import EvaluateConfig, FitConfig, TeachConfig
from midle_cli.errors import MidleError
from midle_cli.learners import describe, learner_config
from midle_cli.pipeline import watch
from midle_cli.pipeline.study import MODEL_BASELINES, SOURCES, Chain
from midle_cli.planning import PlannerSettings
from midle_cli.settings import Layers, Resolved
from midle_cli.stages import evaluate, fit, ingest, paper, report, simulate, teach
from midle_cli.stages.common import Progress, StageResult
from midle_cli.teaching.robot_kinds import planner_kind

UP_TO_DATE, RAN, WOULD_RUN, NOTHING_NEW, FAILED = "up to date", "ran", "would run", "nothing new", "failed"
KIND = {"simulate": "demos", "ingest": "demos", "fit": "model", "teach": "policy", "evaluate": "evaluation", "report": "report",
        "paper": "paper"}
SEEDED = ("simulate", "fit", "teach")
POOLED = "report (pooled)"
"""Label of the step that reports a pooled chain's evaluations together (after all of its seeds' chains)."""
Bar = Callable[[str], AbstractContextManager[Progress | None]]


class StageFailed(MidleError):
    """A stage of the pipeline failed; the exit code is the stage's own."""

    def __init__(self, chain: str, step: str, cause: MidleError):
        super().__init__(f"pipeline stopped at stage {step} of chain '{chain}' (exit {cause.exit_code}): {cause}")
        self.exit_code = cause.exit_code
        self.chain, self.step = chain, step


class Outcome(NamedTuple):
    """What one step did or would do."""

    chain: str
    step: str
    kind: str
    status: str
    id: str | None = None
    path: str | None = None
    seconds: float = 0.0
    summary: dict[str, Any] = {}
    detail: str = ""

    def as_json(self) -> dict[str, Any]:
        """The --json form of a step."""
        return {**self._asdict(), "seconds": round(self.seconds, 3)}


@dataclass
class Context:
    """What a chain carries from step to step: the ids made so far."""

    chain: Chain
    store: Store
    execute: bool
    bar: Bar
    demos: str | None = None
    model: str | None = None
    policies: dict[str, str] = field(default_factory=dict)
    evaluation: str | None = None
    blocked: bool = False
    """In a plan: a step above would run, so the ids from here on are unknown."""
    stop: bool = False
    """A watched folder had nothing new and nothing was ever ingested from it: the chain ends."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Settings ({section.key: value}) laid over the study's for every stage, e.g. how evaluate's jobs run (never in an id)."""
    demos_pool: list[str] = field(default_factory=list)
    """Dyna rounds: the demos f_phi is fitted to, the first demos then each later round's rollouts."""
    rounds: list[dict[str, Any]] = field(default_factory=list)
    """Dyna rounds done: {round, model, evaluation} each, for the report."""
    earlier: dict[str, dict[str, str]] = field(default_factory=dict)
    """The policies ({baseline: id}) of the chains run before this one, by chain name (for policies_from)."""


def environment() -> dict[str, str]:
    """MIDLE_* settings of the environment, without MIDLE_CONFIG (a stage config file has no place in a study)."""
    return {k: v for k, v in os.environ.items() if k != "MIDLE_CONFIG"}


def flags(chain: Chain, stage: str) -> dict[str, Any]:
    """The study's settings of one stage as {section.key: value}: chain seed, task and learner, then the stage's table."""
    out: dict[str, Any] = {}
    if stage in SEEDED and chain.seed is not None:
        out[f"{stage}.seed"] = chain.seed
    if stage in SOURCES:
        out[f"{stage}.task"] = chain.task
        out.update({f"task.{k}": v for k, v in chain.task_values.items()})
    if stage == "evaluate" and chain.seed is not None:  # chains of different seeds evaluate disjoint seeds, so pooling is sound
        out["evaluate.seed"] = chain.seed * int(chain.settings.get("evaluate", {}).get("seeds", EvaluateConfig.seeds))
    if stage == "simulate":
        out["learner.name"] = chain.learner
        out.update({f"learner.{k}": v for k, v in chain.learner_values.items()})
    out.update({f"{stage}.{k}": v for k, v in chain.settings.get(stage, {}).items()})
    return out


def _layers(ctx: Context, stage: str, extra: dict[str, Any] | None = None) -> Layers:
    """The study's settings of one stage (and what the run lays over every stage, ``ctx.extra``), over the MIDLE_* environment."""
    laid = {k: v for k, v in ctx.extra.items() if k.startswith(f"{stage}.")}
    return Layers({**flags(ctx.chain, stage), **laid, **(extra or {})}, env=environment())


def _planned(ctx: Context, step: str, kind: str, aid: str) -> Outcome:
    found = ctx.store.find(kind, aid)
    if found is None:
        ctx.blocked = True
        return Outcome(ctx.chain.name, step, kind, WOULD_RUN, aid)
    return Outcome(ctx.chain.name, step, kind, UP_TO_DATE, aid, str(found.path), summary=found.record.summary)


def _ran(ctx: Context, step: str, result: StageResult) -> Outcome:
    art = result.artifact
    return Outcome(ctx.chain.name, step, art.kind, UP_TO_DATE if result.up_to_date else RAN, art.id, str(art.path), summary=result.summary)


def _step(ctx: Context, step: str, aid: Callable[[], str], run: Callable[[Progress | None], StageResult]) -> Outcome:
    """Plan a step (look up the id ``aid()`` its stage would give) or run it under its progress bar."""
    if not ctx.execute:
        return _planned(ctx, step, KIND[step.split()[0]], aid())
    with ctx.bar(step) as bar:
        return _ran(ctx, step, run(bar))


def _simulate(ctx: Context) -> Outcome:
    policy = [ctx.earlier[name]["active-teach"] for name in ctx.chain.policies_from] or None
    resolved = simulate.resolve_settings(_layers(ctx, "simulate"), ctx.store, policy)
    out = _step(ctx, "simulate", lambda: simulate.demos_id(resolved, ctx.store, policy),
                lambda bar: simulate.run(resolved, ctx.store, policy=policy, progress=bar))
    ctx.demos = out.id if out.status != WOULD_RUN else None
    ctx.demos_pool = [ctx.demos] if ctx.demos else []
    return out


def _ingest(ctx: Context) -> Outcome:
    resolved = ingest.resolve_settings(_layers(ctx, "ingest"))
    paths = list(ctx.chain.paths)
    if ctx.chain.watch_dir is not None:
        found = watch.scan(ctx.store, ctx.chain.watch_dir, resolved)
        if not found.new:
            return _nothing_new(ctx, found)
        paths = found.new
    out = _step(ctx, "ingest", lambda: ingest.plan(resolved, paths).id,
                lambda bar: ingest.run(resolved, ctx.store, paths=paths, progress=bar))
    ctx.demos = out.id if out.status != WOULD_RUN else None
    return out._replace(detail=f"{len(paths)} log(s)" if ctx.chain.watch_dir is not None else "")


def _nothing_new(ctx: Context, found: watch.Scan) -> Outcome:
    """No new log: the chain goes on from the demos last ingested from the folder (finishing it if a run was cut short)."""
    last = watch.newest_from(ctx.store, found.folder)
    counts = {"watch_dir": str(found.folder), "new_logs": 0, "already_ingested": found.seen}
    text = f"nothing new in {found.folder} ({found.seen} log(s) already ingested)"
    if last is None:
        ctx.stop = True
        return Outcome(ctx.chain.name, "ingest", "demos", NOTHING_NEW, summary=counts, detail=text)
    ctx.demos = last.id
    return Outcome(ctx.chain.name, "ingest", "demos", NOTHING_NEW, last.id, str(last.path), summary=counts, detail=text)


def _init_model(ctx: Context, resolved: Resolved[FitConfig], demos: str) -> str | None:
    """The model fit starts from: none, an id, or for 'latest' this chain's own fit of these demos, else the task's newest model."""
    ref = ctx.chain.init_from
    if ref is None:
        return None
    if ref != "latest":
        return ctx.store.resolve("model", ref).id
    for m in ctx.store.made_from("model", demos, role="demos"):
        init = next(iter(m.record.input_ids(role="init")), None)
        if fit.model_id(resolved, ctx.store, demos, init) == m.id:
            return init
    same_task = ctx.store.newest("model", where=lambda m: m.record.summary.get("task") == resolved.task.name)
    return same_task.id if same_task else None


def _fit(ctx: Context) -> Outcome:
    demos_id = ctx.demos
    assert demos_id is not None
    resolved, demos = fit.resolve_settings(ctx.store, _layers(ctx, "fit"), demos_id)
    init = _init_model(ctx, resolved, demos_id)
    out = _step(ctx, "fit", lambda: fit.model_id(resolved, ctx.store, demos_id, init),
                lambda bar: fit.run(resolved, ctx.store, demos=demos, init_from=init, progress=bar))
    ctx.model = out.id if out.status != WOULD_RUN else None
    return out._replace(detail=f"from model {init}" if init else "")


def _teach(ctx: Context, baseline: str, step: str = "") -> Outcome:
    model_id = ctx.model
    assert model_id is not None
    resolved, model = teach.resolve_settings(ctx.store, _layers(ctx, "teach", {"teach.baseline": baseline}), model_id)
    step = step or f"teach {baseline}"
    out = _step(ctx, step, lambda: teach.policy_id(resolved, ctx.store, model_id),
                lambda bar: teach.run(resolved, ctx.store, model=model, progress=bar))
    if out.id is not None and out.status != WOULD_RUN:
        ctx.policies[baseline] = out.id
    return out


def planned_teach(ctx: Context, baseline: str) -> Outcome:
    """What a teach step would do (its id; up to date or would run), computed without running it or changing ``ctx``."""
    return _teach(Context(ctx.chain, ctx.store, False, ctx.bar, ctx.demos, ctx.model), baseline)


class StepError(MidleError):
    """A stage's error as it came back from another process: its message and exit code."""

    def __init__(self, exit_code: int, message: str):
        super().__init__(message)
        self.exit_code = exit_code


class TeachJob(NamedTuple):
    """One teach step to run in another process: the chain, the store's path, the model it reads, the baseline, where to log."""

    chain: Chain
    root: str
    model: str
    baseline: str
    log_file: str | None = None
    """The run's --log-file (None: the store's pipeline.log when off a terminal)."""
    terminal: bool = False
    """Whether the run logs to a terminal (stderr, which the worker process shares)."""


def teach_job(job: TeachJob) -> tuple[Outcome, tuple[int, str] | None]:
    """Run one teach step (in a worker process), its PPO lines in the run's log: the outcome, and its error as (exit code, message)."""
    import contextlib

    from midle_cli.pipeline.log import ProgressLines, open_log

    step = f"teach {job.baseline}"
    with open_log(Path(job.root), Path(job.log_file) if job.log_file else None, job.terminal) as log:
        ctx = Context(job.chain, Store(job.root), True, lambda label: contextlib.nullcontext(ProgressLines(label, log.info)),
                      model=job.model)
        t0 = time.monotonic()
        try:
            return _teach(ctx, job.baseline)._replace(seconds=time.monotonic() - t0), None
        except MidleError as exc:
            return Outcome(job.chain.name, step, "policy", FAILED, seconds=time.monotonic() - t0, detail=str(exc)), (exc.exit_code, str(exc))


def _evaluate(ctx: Context, step: str = "evaluate") -> Outcome:
    ids = [ctx.policies[b] for b in ctx.chain.baselines]
    resolved, policies = evaluate.resolve_settings(ctx.store, _layers(ctx, "evaluate"), ids, None)
    out = _step(ctx, step, lambda: evaluate.evaluation_id(resolved, ctx.store, dict(ctx.policies)),
                lambda bar: evaluate.run(resolved, ctx.store, policies=policies, progress=bar))
    ctx.evaluation = out.id if out.status != WOULD_RUN else None
    if ctx.chain.rounds > 1 and ctx.evaluation and ctx.model:
        ctx.rounds.append({"round": len(ctx.rounds) + 1, "model": ctx.model, "evaluation": ctx.evaluation})
    return out


def _rollouts(ctx: Context, r: int) -> Outcome:
    """Round r's demos: the last round's f_phi baseline policy run against the chain's learner (simulate --policy)."""
    policy = next(ctx.policies[b] for b in ctx.chain.baselines if b in MODEL_BASELINES)
    first = simulate.resolve_settings(_layers(ctx, "simulate")).stage
    extra = {"simulate.seed": first.seed + r - 1, "simulate.episodes": ctx.chain.rollouts or first.episodes}
    resolved = simulate.resolve_settings(_layers(ctx, "simulate", extra), ctx.store, policy)
    step = f"simulate round {r}"
    out = _step(ctx, step, lambda: simulate.demos_id(resolved, ctx.store, policy),
                lambda bar: simulate.run(resolved, ctx.store, policy=policy, progress=bar))
    if out.id is not None and out.status != WOULD_RUN:
        ctx.demos_pool.append(out.id)
    return out._replace(detail=f"rollouts of policy {policy}")


def _refit(ctx: Context, r: int) -> Outcome:
    """Round r's f_phi: the last round's model fine-tuned on the first demos and every round's rollouts so far."""
    assert ctx.model is not None and ctx.demos_pool
    resolved, _ = fit.resolve_settings(ctx.store, _layers(ctx, "fit"), ctx.demos_pool[0])
    step, init = f"fit round {r}", ctx.model
    out = _step(ctx, step, lambda: fit.model_id(resolved, ctx.store, list(ctx.demos_pool), init),
                lambda bar: fit.run(resolved, ctx.store, demos=list(ctx.demos_pool), init_from=init, progress=bar))
    ctx.model = out.id if out.status != WOULD_RUN else None
    return out._replace(detail=f"from model {init} on {len(ctx.demos_pool)} demos")


def _report(ctx: Context) -> Outcome:
    inputs = {k: v for k, v in (("evaluation", ctx.evaluation), ("model", ctx.model), ("demos", ctx.demos)) if v is not None}
    return _reported(ctx, "report", inputs)


def pooled_report(ctx: Context, evaluations: list[str]) -> Outcome:
    """The report of a pooled chain: every seed's evaluation together (H2-H5 per evaluation and pooled), with its settings."""
    return _reported(ctx, POOLED, {"evaluation": evaluations})


def _reported(ctx: Context, step: str, inputs: dict[str, Any]) -> Outcome:
    cfg = report.resolve_settings(_layers(ctx, "report")).stage
    if not ctx.execute:
        out = _planned(ctx, step, "report", report.report_id(cfg, ctx.store, inputs, ctx.rounds or None))
        found = ctx.store.find("report", out.id) if out.status == UP_TO_DATE and out.id else None
        return out._replace(path=str(report_io.main_file(found.path))) if found else out
    result = report.run(cfg, ctx.store, evaluation=inputs.get("evaluation"), model=inputs.get("model"), demos=inputs.get("demos"),
                        rounds=ctx.rounds or None)
    return _ran(ctx, step, result)._replace(path=str(report_io.main_file(result.artifact.path)))


def setting(chain: Chain) -> str:
    """A chain's task and learner, with where the learning rule comes from (the label of its rows in the paper's claims)."""
    given = [f"task.{k}={v}" for k, v in chain.task_values.items()] + [f"learner.{k}={v}" for k, v in chain.learner_values.items()]
    extra = f", {', '.join(given)}" if given else ""
    if chain.stages[0] != "simulate":
        return f"{chain.task}, logs{extra}"
    cfg = learner_config(build_task(chain.task, chain.task_values), chain.learner, chain.learner_values)
    source = describe(cfg)
    fit = chain.settings.get("fit", {})
    form = [f"f_phi {fit['arch']}"] if "arch" in fit else []
    form += ["a start per episode"] if fit.get("start") == "episode" else []
    teach = chain.settings.get("teach", {})
    if not planner_kind(teach.get("planner", TeachConfig.planner)).network:
        form += [f"model-predictive robots, {teach.get('mpc', {}).get('horizon', PlannerSettings.horizon)}-step plans"]
    return f"{chain.task}, {cfg.name}: {source}{extra}" + (f"; {', '.join(form)}" if form else "")


def paper_step(ctx: Context, study: str, sources: list[paper.Source]) -> Outcome:
    """The study's `paper` artifact: its reports combined under the paper's claims (planned, found or built)."""
    if not ctx.execute:
        out = _planned(ctx, "paper", "paper", paper.paper_id(ctx.store, study, sources))
        found = ctx.store.find("paper", out.id) if out.status == UP_TO_DATE and out.id else None
        return out._replace(path=str(found.path / "paper.md")) if found else out
    result = paper.run(study, ctx.store, sources)
    return _ran(ctx, "paper", result)._replace(path=str(result.artifact.path / "paper.md"))


def units(ctx: Context) -> list[tuple[str, Callable[[Context], Outcome]]]:
    """The chain's steps in order, as (label, function); teach gives one step per baseline, and each Dyna round after the first
    four steps (rollouts, re-fit, teach of the f_phi baselines, evaluate) before the report."""
    table: dict[str, Callable[[Context], Outcome]] = {"simulate": _simulate, "ingest": _ingest, "fit": _fit, "evaluate": _evaluate,
                                                      "report": _report}
    out: list[tuple[str, Callable[[Context], Outcome]]] = []
    for stage in ctx.chain.stages:
        if stage == "report":
            out += _round_units(ctx.chain.rounds, [b for b in ctx.chain.baselines if b in MODEL_BASELINES])
        if stage == "teach":
            out += [(f"teach {b}", lambda c, b=b: _teach(c, b)) for b in ctx.chain.baselines]  # type: ignore[misc]
        else:
            out.append((stage, table[stage]))
    if "report" not in ctx.chain.stages:
        out += _round_units(ctx.chain.rounds, [b for b in ctx.chain.baselines if b in MODEL_BASELINES])
    return out


def side_by_side(steps: list[tuple[str, Any]]) -> list[list[tuple[str, Any]]]:
    """The chain's steps as groups that may run at once: its teach steps (one per baseline) together, every other step alone."""
    out: list[list[tuple[str, Any]]] = []
    for label, step in steps:
        if label.startswith("teach ") and out and out[-1][0][0].startswith("teach "):
            out[-1].append((label, step))
        else:
            out.append([(label, step)])
    return out


def _round_units(rounds: int, learning: list[str]) -> list[tuple[str, Callable[[Context], Outcome]]]:
    """The steps of Dyna rounds 2..rounds."""
    out: list[tuple[str, Callable[[Context], Outcome]]] = []
    for r in range(2, rounds + 1):
        out += [(f"simulate round {r}", lambda c, r=r: _rollouts(c, r)), (f"fit round {r}", lambda c, r=r: _refit(c, r))]  # type: ignore[misc]
        out += [(f"teach {b} round {r}", lambda c, b=b, r=r: _teach(c, b, f"teach {b} round {r}")) for b in learning]  # type: ignore[misc]
        out.append((f"evaluate round {r}", lambda c, r=r: _evaluate(c, f"evaluate round {r}")))  # type: ignore[misc]
    return out
