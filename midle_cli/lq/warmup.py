"""Compile every DARE and likelihood kernel once, so that numba's disk cache holds them (``make setup`` runs it).

Run as ``python -m midle_cli.lq.warmup``: it solves a few tiny systems on each forward path
and differentiates them, which is all the first real solve would otherwise compile.
"""

from __future__ import annotations

import itertools
import sys
import time
from collections.abc import Callable

import torch

from midle_cli.lq.dare import solve_gain
from midle_cli.lq.kernels import PARALLEL_MIN
from midle_cli.lq.likelihood import boltzmann_log_likelihood

PATHS = {(3, 3, True): "diagonal 3x3", (2, 1, False): "pair 2x1", (3, 2, False): "doubling 3x2"}


def compile_kernels(say: Callable[[str], None] | None = None) -> None:
    """Solve, evaluate and differentiate one batch per forward path (diagonal, pair, doubling), small and large.

    A small batch runs each kernel's serial copy, one of PARALLEL_MIN systems its threaded copy; ``say`` hears each as it is
    done, with its seconds (numba compiles what its cache lacks, else loads it).
    """
    f64 = torch.float64
    for (n, m, diagonal), N in itertools.product(PATHS, (2, PARALLEL_MIN)):
        start = time.perf_counter()
        A = torch.eye(n, dtype=f64) if diagonal else torch.eye(n, dtype=f64) + 0.1 * torch.ones(n, n, dtype=f64)
        B = torch.eye(n, m, dtype=f64) + (0.0 if diagonal else 0.5)
        Q, R = torch.eye(n, dtype=f64), torch.eye(m, dtype=f64)
        a, b, q, r = (X.expand(N, *X.shape).clone().requires_grad_(True) for X in (A, B, Q, R))
        P, K, S = solve_gain(a, b, q, r)
        (P.sum() + K.sum() + S.sum()).backward()
        x, u = torch.ones(N, n, dtype=f64), torch.ones(N, m, dtype=f64)
        boltzmann_log_likelihood(a, b, q, r, torch.zeros(N, n, dtype=f64), torch.zeros(N, m, dtype=f64), x, u, 1.0).sum().backward()
        if say is not None:
            copy = "threaded" if N >= PARALLEL_MIN else "serial"
            say(f"  {PATHS[(n, m, diagonal)]} ({copy} copy): {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    verbose = "--verbose" in sys.argv[1:]
    if verbose:
        print("  numba compiles each kernel once into its disk cache (__pycache__); about 3 minutes on 2 idle cores", flush=True)
    compile_kernels((lambda line: print(line, flush=True)) if verbose else None)
