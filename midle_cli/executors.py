"""Run independent jobs (seeds x baselines) locally or on a Dask cluster, results in job order.

Every job is a pure function of its spec (it seeds its own random streams and runs torch on
one thread), so the results are the same whichever backend ran them.
"""

from __future__ import annotations

import contextlib
import functools
import multiprocessing
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any, TypeVar

import torch

from midle_cli.errors import UsageError, install_extra, one_of

BACKENDS = ("local", "dask")
T = TypeVar("T")
S = TypeVar("S")


def _one_thread() -> None:
    torch.set_num_threads(1)


def run_jobs(fn: Callable[[S], T], jobs: Sequence[S], *, backend: str = "local", workers: int = 2, scheduler: str | None = None,
             on_done: Callable[[int], None] | None = None, connect_timeout: float = 10.0) -> list[T]:
    """Apply ``fn`` to every job; ``on_done(count)`` is called as jobs finish.

    ``connect_timeout`` is how many seconds a Dask ``scheduler`` has to answer.
    """
    one_of("backend", backend, BACKENDS)
    if backend == "dask":
        with dask_client(workers, scheduler, connect_timeout) as client:
            return _collect([future.result for future in client.map(fn, list(jobs), pure=False)], on_done)
    if scheduler is not None:
        raise UsageError("--scheduler needs --backend dask")
    if workers <= 1 or len(jobs) <= 1:
        return _collect((functools.partial(fn, job) for job in jobs), on_done)
    context = multiprocessing.get_context("spawn")  # torch's thread pools do not survive fork
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context, initializer=_one_thread) as pool:
        return _collect([pool.submit(fn, job).result for job in jobs], on_done)


def _collect(results: Iterable[Callable[[], T]], on_done: Callable[[int], None] | None) -> list[T]:
    """Each job's result in job order (``results``: a call each that gives it), reporting each as it is collected."""
    out = []
    for i, result in enumerate(results):
        out.append(result())
        if on_done:
            on_done(i + 1)
    return out


DASK_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")


def check_address(scheduler: str) -> None:
    """A usage error unless ``scheduler`` reads as SCHEME://HOST:PORT with a scheme Dask's comms know (no import needed)."""
    scheme, sep, location = scheduler.partition("://")
    if not sep:  # HOST:PORT alone means tcp, as for Dask itself
        scheme, location = "tcp", scheduler
    host, _, port = location.rpartition(":")
    if scheme not in DASK_SCHEMES or not host or not port.isdigit():
        raise UsageError(f"--scheduler {scheduler} is not a Dask scheduler address (SCHEME://HOST:PORT, SCHEME one of "
                         f"{', '.join(DASK_SCHEMES)}); fix: --scheduler tcp://HOST:PORT, or leave it out for a local cluster")


def require_dask() -> None:
    """A UsageError (exit 2) naming the extra to install where the dask extra (distributed) is missing."""
    try:
        import distributed  # noqa: F401 - only whether it imports
    except ImportError:
        raise UsageError(f"--backend dask needs the dask extra; fix: {install_extra('dask')}") from None


@contextlib.contextmanager
def dask_client(workers: int, scheduler: str | None, timeout: float = 10.0) -> Iterator[Any]:
    """A Dask client of the scheduler at ``scheduler``, or of a LocalCluster of ``workers`` one-thread processes on 127.0.0.1.

    ``timeout`` is how many seconds the scheduler has to answer before the client gives up.
    """
    if scheduler is not None:
        check_address(scheduler)
    require_dask()
    from distributed import Client, LocalCluster

    cluster: Any = None
    try:
        if scheduler is not None:
            client = Client(scheduler, timeout=timeout)
        else:
            cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None)
            client = Client(cluster)
    # a server that is not a Dask scheduler answers bytes that read as absurd frame sizes: MemoryError or ValueError
    except (OSError, TimeoutError, MemoryError, ValueError, EOFError) as exc:
        reason = str(exc) or type(exc).__name__
        if scheduler is None:
            raise UsageError(f"cannot start a local Dask cluster on 127.0.0.1 ({reason}); fix: --backend local, "
                             "or give --scheduler tcp://HOST:PORT") from None
        raise UsageError(f"cannot reach the Dask scheduler at {scheduler} ({reason}); fix: start it, check the address, "
                         "or leave out --scheduler") from None
    try:
        client.run(_one_thread)
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
