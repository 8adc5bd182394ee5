"""`midle pipeline`: run (or plan) every chain of a study file, one step after another, in one process.

A run holds the store's pipeline lock from start to end, logs each step with its time, and stops
at the first step that fails: the result names that step and carries its exit code. A plan
(--dry-run) takes no lock, writes no log and publishes nothing.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

from midle_cli.artifacts import Store
from midle_cli.artifacts.pipeline_lock import pipeline_lock
from midle_cli.errors import MidleError, UsageError, require
from midle_cli.pipeline.log import LogFileError, ProgressLines, open_log
from midle_cli.pipeline.steps import (
    FAILED,
    KIND,
    NOTHING_NEW,
    POOLED,
    RAN,
    UP_TO_DATE,
    WOULD_RUN,
    Bar,
    Context,
    Outcome,
    StageFailed,
    StepError,
    TeachJob,
    paper_step,
    planned_teach,
    pooled_report,
    setting,
    side_by_side,
    teach_job,
    units,
)
from midle_cli.pipeline.study import Study
from midle_cli.stages import paper
from midle_cli.stages.common import Progress

DEFAULT_STUDY = Path("data/examples/study.toml")


class PipelineResult(NamedTuple):
    """Every step's outcome, the reports' main files, and the error that stopped the run (if one did)."""

    study: Study
    store: Path
    dry_run: bool
    outcomes: list[Outcome]
    seconds: float
    error: StageFailed | None = None

    @property
    def reports(self) -> dict[str, str]:
        """{chain: main file of its report}."""
        return {o.chain: o.path for o in self.outcomes if o.kind == "report" and o.path and o.status in (RAN, UP_TO_DATE)}

    @property
    def paper(self) -> str | None:
        """The paper.md of the study's paper artifact (``[study] paper = true``), when it was made or found."""
        return next((o.path for o in self.outcomes if o.kind == "paper" and o.path and o.status in (RAN, UP_TO_DATE)), None)

    @property
    def up_to_date(self) -> bool:
        """True when no step ran, would run or failed."""
        return all(o.status in (UP_TO_DATE, NOTHING_NEW) for o in self.outcomes) and self.error is None

    def as_json(self) -> dict[str, Any]:
        """The --json form: {study, store, dry_run, up_to_date, steps, reports, error}."""
        error = None if self.error is None else {"chain": self.error.chain, "stage": self.error.step, "exit_code": self.error.exit_code,
                                                  "message": str(self.error)}
        return {"study": str(self.study.path), "name": self.study.name, "store": str(self.store), "dry_run": self.dry_run,
                "up_to_date": self.up_to_date, "seconds": round(self.seconds, 3), "steps": [o.as_json() for o in self.outcomes],
                "reports": self.reports, "paper": self.paper, "error": error}

    def text(self) -> str:
        """The plan or the run as a table, then where the reports are, then one line of totals."""
        width = max([len(o.chain) for o in self.outcomes] + [5])
        lines = [f"study {self.study.name} ({self.study.path}), store {self.store}"]
        for o in self.outcomes:
            detail = f"  {o.detail}" if o.detail else ""
            lines.append(f"  {o.chain:<{width}}  {o.step:<20} {o.kind:<10} {o.id or '-':<16}  {o.status:<11} {o.seconds:7.1f} s{detail}")
        if self.reports:
            lines.append("reports:")
            lines += [f"  {chain:<{width}}  {path}" for chain, path in self.reports.items()]
        if self.paper:
            lines.append(f"the paper's claims: {self.paper}")
        lines.append(self._totals())
        return "\n".join(lines)

    def _totals(self) -> str:
        count = {s: sum(o.status == s for o in self.outcomes) for s in (RAN, UP_TO_DATE, WOULD_RUN, NOTHING_NEW)}
        if self.error is not None:
            written = "; nothing was written" if self.dry_run else ""
            return f"{'plan ' if self.dry_run else ''}stopped at {self.error.step} of chain '{self.error.chain}' after {self.seconds:.1f} s{written}"
        if self.dry_run:
            return f"plan: {count[WOULD_RUN]} step(s) would run, {count[UP_TO_DATE]} up to date; nothing was written"
        if self.up_to_date:
            new = " (nothing new to ingest)" if count[NOTHING_NEW] else ""
            return f"everything up to date{new}: {len(self.outcomes)} step(s) in {self.seconds:.1f} s"
        return f"ran {count[RAN]} of {len(self.outcomes)} step(s) in {self.seconds:.1f} s ({count[UP_TO_DATE]} up to date)"


def store_path(flag: Path | None, study: Study) -> Path | None:
    """The store: --store, else MIDLE_STORE, else the study's [study] store, else None (the default data/store)."""
    if flag is not None or os.environ.get("MIDLE_STORE"):
        return flag
    return study.store


@contextlib.contextmanager
def _no_bar(label: str) -> Iterator[Progress | None]:
    yield None


def _logged(bar: Bar, log: logging.Logger) -> Bar:
    """The bar, plus a line in the pipeline log per epoch / PPO update (cron reads the log, not a bar)."""
    @contextlib.contextmanager
    def wrapped(label: str) -> Iterator[Progress | None]:
        lines = ProgressLines(label, log.info)
        with bar(label) as inner:
            def update(done: int, total: int | None, info: str = "") -> None:
                if inner is not None:
                    inner(done, total, info)
                lines(done, total, info)

            yield update

    return wrapped


class Backend(NamedTuple):
    """Where the steps run: ``local`` (this process, one step after another) or ``dask`` (a cluster's workers)."""

    name: str = "local"
    scheduler: str | None = None
    """The Dask scheduler's address; None starts a LocalCluster of ``workers`` processes."""
    workers: int = 2
    """Locally: processes a chain's teach steps run side by side in (1: one after another, here); dask: LocalCluster workers."""


def check_backend(backend: Backend) -> None:
    """A usage error for an unknown backend, a scheduler without dask, or fewer than one worker."""
    require(backend.name in ("local", "dask"), "--backend", "local or dask", f"'{backend.name}'", "--backend local")
    if backend.scheduler is not None and backend.name != "dask":
        raise UsageError("--scheduler needs --backend dask; fix: add --backend dask, or drop --scheduler")
    require(backend.workers >= 1, "--workers", ">= 1", backend.workers, "--workers 2")
    if backend.scheduler is not None:
        from midle_cli.executors import check_address

        check_address(backend.scheduler)


def run(study: Study, store: Store, *, dry_run: bool = False, wait: float = 0.0, log_file: Path | None = None,
        bar: Bar = _no_bar, backend: Backend = Backend()) -> PipelineResult:
    """Run every chain of the study, here or on a Dask cluster (or, with ``dry_run``, plan it here without writing anything)."""
    check_backend(backend)
    if dry_run:
        quiet = logging.getLogger("midle.pipeline.plan")  # a plan logs nothing: its table is the output
        quiet.propagate = False
        if not quiet.handlers:
            quiet.addHandler(logging.NullHandler())
        return _walk(study, store, False, _no_bar, quiet)
    if backend.name == "dask":  # before the log and the lock: a missing extra is a usage error that touches nothing
        from midle_cli.executors import require_dask

        require_dask()
    result: PipelineResult | None = None
    try:
        with open_log(store.root, log_file) as log:
            log.info(f"pipeline {study.name} ({study.path}) starting on store {store.root}")
            try:
                with pipeline_lock(store.root, wait):
                    result = (_walk(study, store, True, _logged(bar, log), log, backend.workers, (log_file, sys.stderr.isatty()))
                              if backend.name == "local"
                              else _on_cluster(study, store, log, backend))
            except MidleError as exc:
                log.error(f"pipeline {study.name} did not start: {exc}")
                raise
            log.info(f"pipeline {study.name}: {result._totals()}")
    except LogFileError:
        if result is None or result.error is None:
            raise
        # a stage that failed (on the same full disk, say) is the news: its error, not the log's, ends the run
    assert result is not None
    return result


def _walk(study: Study, store: Store, execute: bool, bar: Bar, log: logging.Logger, workers: int = 1,
          log_to: tuple[Path | None, bool] = (None, False)) -> PipelineResult:
    """Every chain's steps in order (a chain's teach steps side by side in ``workers`` processes), then the pooled reports.

    ``log_to``: the run's --log-file and whether it logs to a terminal, for the processes that run teach steps.
    """
    start, outcomes = time.monotonic(), []
    earlier: dict[str, dict[str, str]] = {}
    for chain in study.chains:
        ctx = Context(chain, store, execute, bar, earlier=earlier)
        if any("active-teach" not in earlier.get(name, {}) for name in chain.policies_from):  # in a plan: its teachers would run
            ctx.blocked = True
        for group in side_by_side(units(ctx)):
            if execute and workers > 1 and len(group) > 1 and not ctx.stop and not ctx.blocked:
                done, error = _teach_group(ctx, [label for label, _ in group], log, workers, log_to)
                outcomes += done
                if error is not None:
                    return PipelineResult(study, store.root, False, outcomes, time.monotonic() - start, error)
                continue
            for label, step in group:
                if ctx.stop:
                    break
                if ctx.blocked:
                    outcomes.append(Outcome(chain.name, label, KIND[label.split()[0]], WOULD_RUN))
                    continue
                outcome, error = _one(ctx, label, step, log)
                outcomes.append(outcome)
                if error is not None:
                    return PipelineResult(study, store.root, not execute, outcomes, time.monotonic() - start, error)
        earlier[chain.name] = dict(ctx.policies)
    error = _pooled(study, store, execute, outcomes, log) or _paper(study, store, execute, outcomes, log)
    return PipelineResult(study, store.root, not execute, outcomes, time.monotonic() - start, error)


def _paper(study: Study, store: Store, execute: bool, outcomes: list[Outcome], log: logging.Logger) -> StageFailed | None:
    """With ``[study] paper = true``: the paper artifact of every report the study made (appended to ``outcomes``)."""
    if not study.paper:
        return None
    reports = {o.chain: o.id for o in outcomes if o.kind == "report" and o.status in (RAN, UP_TO_DATE) and o.id}
    chains = {c.name: c for c in study.chains}
    named = [(c.name, c) for c in study.chains if "report" in c.stages] + [(n, m[0]) for n, m in study.pools.items()]
    if not named or any(name not in reports for name, _ in named):  # in a plan, a report would run: the paper's id is unknown
        outcomes.append(Outcome(study.name, "paper", "paper", WOULD_RUN))
        return None
    sources = [paper.Source(name, setting(chains.get(name, chain)), str(reports[name])) for name, chain in named]
    ctx = Context(dataclasses.replace(study.chains[0], name=study.name), store, execute, _no_bar)
    outcome, error = _one(ctx, "paper", lambda c: paper_step(c, study.name, sources), log)
    outcomes.append(outcome)
    return error


def _teach_group(ctx: Context, labels: list[str], log: logging.Logger, workers: int,
                 log_to: tuple[Path | None, bool]) -> tuple[list[Outcome], StageFailed | None]:
    """A chain's teach steps: those up to date found here, the rest side by side in a process pool (the executor evaluate uses)."""
    from midle_cli.executors import run_jobs

    assert ctx.model is not None
    name = ctx.chain.name
    found = {label: planned_teach(ctx, label.split(" ", 1)[1]) for label in labels}
    todo = [label for label in labels if found[label].status != UP_TO_DATE]
    if len(todo) < 2:  # nothing to gain from other processes
        todo = []
    for label in todo:
        log.info(f"chain {name}: {label} starting (side by side in {min(workers, len(todo))} processes)")
    log_file, terminal = log_to
    jobs = [TeachJob(ctx.chain, str(ctx.store.root), ctx.model, label.split(" ", 1)[1], str(log_file) if log_file else None, terminal)
            for label in todo]
    ran = dict(zip(todo, run_jobs(teach_job, jobs, backend="local", workers=workers))) if jobs else {}
    done: list[Outcome] = []
    for label in labels:
        if label not in ran:
            outcome, failed = _one(ctx, label, dict(units(ctx))[label], log)
            done.append(outcome)
            if failed is not None:
                return done, failed
            continue
        outcome, error = ran[label]
        done.append(outcome)
        if error is not None:
            failed = StageFailed(name, label, StepError(*error))
            log.error(str(failed))
            return done, failed
        ctx.policies[label.split(" ", 1)[1]] = str(outcome.id)
        where = f" at {outcome.path}" if outcome.path else ""
        log.info(f"chain {name}: {label} {outcome.status}: {outcome.kind} {outcome.id or '-'}{where} ({outcome.seconds:.1f} s)")
    return done, None


def _pooled(study: Study, store: Store, execute: bool, outcomes: list[Outcome], log: logging.Logger) -> StageFailed | None:
    """After every chain: one report per pooled chain over its seeds' evaluations (appended to ``outcomes``); the first failure."""
    evaluations = {o.chain: o.id for o in outcomes if o.kind == "evaluation" and o.status in (RAN, UP_TO_DATE) and o.id}
    for name, members in study.pools.items():
        ids = [evaluations.get(c.name) for c in members]
        if any(i is None for i in ids):  # in a plan, a seed's evaluation would run: the pooled report's id is unknown
            outcomes.append(Outcome(name, POOLED, "report", WOULD_RUN))
            continue
        ctx = Context(dataclasses.replace(members[0], name=name), store, execute, _no_bar)
        outcome, error = _one(ctx, POOLED, lambda c, ids=ids: pooled_report(c, [str(i) for i in ids]), log)
        outcomes.append(outcome)
        if error is not None:
            return error
    return None


def _on_cluster(study: Study, store: Store, log: logging.Logger, backend: Backend) -> PipelineResult:
    from midle_cli.pipeline import cluster  # distributed loads only for --backend dask

    start = time.monotonic()
    outcomes, error = cluster.walk(study, store, log, backend.workers, backend.scheduler)
    if error is None:  # pooled reports and the paper are quick: the driver writes them once every chain is done
        error = _pooled(study, store, True, outcomes, log) or _paper(study, store, True, outcomes, log)
    return PipelineResult(study, store.root, False, outcomes, time.monotonic() - start, error)


def _one(ctx: Context, label: str, step: Any, log: logging.Logger) -> tuple[Outcome, StageFailed | None]:
    """Run or plan one step, timed and logged; a MidleError becomes a failed outcome and the StageFailed that stops the run."""
    name = ctx.chain.name
    log.info(f"chain {name}: {label} starting")
    t0 = time.monotonic()
    try:
        outcome: Outcome = step(ctx)
    except MidleError as exc:
        failed = StageFailed(name, label, exc)
        log.error(str(failed))
        return Outcome(name, label, KIND[label.split()[0]], FAILED, seconds=time.monotonic() - t0, detail=str(exc)), failed
    except KeyboardInterrupt:
        log.error(f"chain {name}: {label} interrupted; nothing of it was published")
        raise
    outcome = outcome._replace(seconds=time.monotonic() - t0)
    where = f" at {outcome.path}" if outcome.path else ""
    log.info(f"chain {name}: {label} {outcome.status}: {outcome.kind} {outcome.id or '-'}{where} ({outcome.seconds:.1f} s) {outcome.detail}".rstrip())
    return outcome, None
