"""`midle pipeline --backend dask`: the steps of a study as Dask tasks, each started once its inputs are ready.

The pipeline process holds the store's pipeline lock and schedules; workers run steps. A chain is
a sequence of groups: every step alone, except its teach steps, one per baseline, which form one
group and run side by side. A group starts when the group before it in its chain is done, and
chains are independent, so a study's chains run at once. Evaluate's jobs (seeds x baselines) go
to the same cluster: the evaluate task leaves its worker slot (``secede``) while they run.

Every worker opens the store at the same path, so the store must be on a filesystem all of them
share with working advisory locks (``flock``): publication, input holds and build liveness are
locks on files in the store, never PIDs, so they hold across hosts. Ids do not depend on where a
step ran: the same study gives the same artifacts as ``--backend local``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, NamedTuple

from midle_cli.artifacts import Store
from midle_cli.errors import MidleError
from midle_cli.pipeline.steps import FAILED, KIND, Context, Outcome, StageFailed, StepError, side_by_side, units
from midle_cli.pipeline.study import Chain


class Carried(NamedTuple):
    """The ids a chain has made so far: what a step needs from the steps before it."""

    demos: str | None = None
    model: str | None = None
    policies: dict[str, str] = {}
    evaluation: str | None = None
    stop: bool = False
    demos_pool: tuple[str, ...] = ()
    rounds: tuple[dict[str, Any], ...] = ()


class StepResult(NamedTuple):
    """What a worker sends back: the step's outcome, the ids after it, and its error as (exit code, message)."""

    outcome: Outcome
    carried: Carried
    error: tuple[int, str] | None


def groups(chain: Chain) -> list[list[str]]:
    """The chain's step labels in the order they may run: consecutive teach steps form one group."""
    return [[label for label, _ in group] for group in side_by_side(units(Context(chain, Store("."), False, _no_bar)))]


def _no_bar(label: str) -> Any:
    import contextlib

    return contextlib.nullcontext(None)


def remote_step(chain: Chain, root: str, label: str, carried: Carried) -> StepResult:
    """Run one step of a chain in a worker: rebuild the chain's context from the ids, run, send back what changed."""
    from distributed import get_worker, rejoin, secede

    store = Store(Path(root))
    ctx = Context(chain, store, True, _no_bar, carried.demos, carried.model, dict(carried.policies), carried.evaluation,
                  demos_pool=list(carried.demos_pool), rounds=list(carried.rounds))
    step = dict(units(ctx))[label]
    evaluating = label.split()[0] == "evaluate"
    if evaluating:  # its jobs become tasks of this cluster; this task gives its slot to them while it waits
        ctx.extra = {"evaluate.backend": "dask", "evaluate.scheduler": get_worker().scheduler.address}
        secede()
    t0 = time.monotonic()
    try:
        outcome = step(ctx)._replace(seconds=time.monotonic() - t0)
        error = None
    except MidleError as exc:
        outcome = Outcome(chain.name, label, KIND[label.split()[0]], FAILED, seconds=time.monotonic() - t0, detail=str(exc))
        error = (exc.exit_code, str(exc))
    finally:
        if evaluating:
            rejoin()
    return StepResult(outcome, Carried(ctx.demos, ctx.model, dict(ctx.policies), ctx.evaluation, ctx.stop, tuple(ctx.demos_pool),
                                       tuple(ctx.rounds)), error)


class _Chain:
    """The driver's view of one chain: its groups, the next to start, the steps still running, the ids so far."""

    def __init__(self, index: int, chain: Chain):
        self.index, self.chain, self.groups = index, chain, groups(chain)
        self.next, self.running, self.carried = 0, 0, Carried()

    def merge(self, got: Carried) -> None:
        """Take a finished step's ids; teach steps of one group each add their own policy."""
        policies = {**self.carried.policies, **got.policies}
        self.carried = got._replace(policies=policies, stop=self.carried.stop or got.stop)


def walk(study: Any, store: Store, log: logging.Logger, workers: int, scheduler: str | None) -> tuple[list[Outcome], Any]:
    """Run every chain's steps on a Dask cluster; returns (outcomes in study order, the first failure or None)."""
    from midle_cli.executors import dask_client, require_dask

    require_dask()
    from distributed import as_completed

    linked = [c.name for c in study.chains if c.policies_from]
    if linked:
        from midle_cli.errors import UsageError

        raise UsageError(f"chain {linked[0]} simulates with the policies of other chains (policies_from), which --backend dask does not "
                         "order yet; fix: --backend local")
    chains = [_Chain(i, c) for i, c in enumerate(study.chains)]
    done: list[Outcome] = []
    failure: StageFailed | None = None
    with dask_client(workers, scheduler) as client:
        log.info(f"pipeline {study.name}: steps run on Dask scheduler {client.scheduler.address}")
        futures = as_completed()
        owner: dict[Any, _Chain] = {}

        def start(c: _Chain) -> None:
            if c.next >= len(c.groups) or c.carried.stop:
                return
            for label in c.groups[c.next]:
                log.info(f"chain {c.chain.name}: {label} starting")
                future = client.submit(remote_step, c.chain, str(store.root), label, c.carried, pure=False)
                owner[future] = c
                futures.add(future)
            c.running, c.next = len(c.groups[c.next]), c.next + 1

        for c in chains:
            start(c)
        for future in futures:
            c = owner.pop(future)
            got: StepResult = future.result()
            done.append(got.outcome)
            _log(log, got.outcome)
            if got.error is not None and failure is None:
                failure = StageFailed(c.chain.name, got.outcome.step, StepError(*got.error))
                log.error(str(failure))
                for pending in list(owner):
                    pending.cancel()
                break
            c.merge(got.carried)
            c.running -= 1
            if c.running == 0:
                start(c)
    order = {(c.chain.name, label): (c.index, n) for c in chains for n, label in enumerate(x for g in c.groups for x in g)}
    return sorted(done, key=lambda o: order[(o.chain, o.step)]), failure


def _log(log: logging.Logger, o: Outcome) -> None:
    where = f" at {o.path}" if o.path else ""
    log.info(f"chain {o.chain}: {o.step} {o.status}: {o.kind} {o.id or '-'}{where} ({o.seconds:.1f} s) {o.detail}".rstrip())
