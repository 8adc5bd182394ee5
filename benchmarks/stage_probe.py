"""Run one midle command in this process and record the seconds it spent in the math core (``midle_cli.lq``).

Usage: ``python benchmarks/stage_probe.py OUT.json -- fit --epochs 50 --store DIR``. Every public
function of ``midle_cli.lq`` is wrapped before the command's modules import it; the outermost call
is timed (forward), and where its inputs require gradients its whole backward runs inside one timed
autograd node, so the time counts every backward operation the core's forward recorded. Only the
package's public names are used, so the probe measures older checkouts too
(``PYTHONPATH=<checkout> python benchmarks/stage_probe.py ...``).
"""

from __future__ import annotations

import functools
import json
import runpy
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.utils import _pytree as pytree


class Clock:
    """Wall and CPU seconds of the math core, forward and backward, and its outermost calls."""

    def __init__(self) -> None:
        self.seconds = {"forward": 0.0, "backward": 0.0, "forward_cpu": 0.0, "backward_cpu": 0.0}
        self.calls = 0
        self.depth = 0  # > 0 inside a timed call: the core's calls of its own public functions are not timed twice

    def add(self, part: str, wall: float, cpu: float) -> None:
        """Add one timed call's seconds to ``part`` (forward or backward)."""
        self.seconds[part] += wall
        self.seconds[part + "_cpu"] += cpu


CLOCK = Clock()


class _TimedBackward(torch.autograd.Function):
    """Identity on the core's outputs, fed by its inputs, whose backward runs the core's recorded graph under the clock."""

    @staticmethod
    def forward(ctx: Any, graph: tuple[list[torch.Tensor], list[torch.Tensor]], *roots: torch.Tensor) -> Any:
        ctx.graph = graph
        return tuple(o.detach() for o in graph[0])

    @staticmethod
    def backward(ctx: Any, *grads: torch.Tensor) -> Any:
        outs, leaves = ctx.graph
        wall, cpu = time.perf_counter(), time.process_time()
        CLOCK.depth += 1
        try:
            # the outer backward may be asked again (retain_graph); this graph is freed with the outer one
            got = torch.autograd.grad(outs, leaves, grads, allow_unused=True, retain_graph=True, create_graph=torch.is_grad_enabled())
        finally:
            CLOCK.depth -= 1
        CLOCK.add("backward", time.perf_counter() - wall, time.process_time() - cpu)
        return (None, *got)


def _with_timed_backward(fn: Callable[..., Any], args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
    """fn(*args, **kwargs) on detached leaves of its grad-requiring inputs, joined to the caller's graph by one timed node."""
    flat, spec = pytree.tree_flatten((args, kwargs))
    roots = [i for i, v in enumerate(flat) if isinstance(v, torch.Tensor) and v.requires_grad]
    if not roots or not torch.is_grad_enabled():
        return fn(*args, **kwargs)
    originals = [flat[i] for i in roots]
    leaves = [v.detach().requires_grad_() for v in originals]
    for i, leaf in zip(roots, leaves):
        flat[i] = leaf
    args2, kwargs2 = pytree.tree_unflatten(flat, spec)
    result = fn(*args2, **kwargs2)
    out_flat, out_spec = pytree.tree_flatten(result)
    graded = [i for i, v in enumerate(out_flat) if isinstance(v, torch.Tensor) and v.requires_grad]
    if not graded:
        return result
    joined = _TimedBackward.apply(([out_flat[i] for i in graded], leaves), *originals)
    for i, value in zip(graded, joined):
        out_flat[i] = value
    return pytree.tree_unflatten(out_flat, out_spec)


def timed(fn: Callable[..., Any]) -> Callable[..., Any]:
    """fn with its outermost calls' forward and backward seconds added to CLOCK."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        if CLOCK.depth:
            return fn(*args, **kwargs)
        CLOCK.depth += 1
        CLOCK.calls += 1
        wall, cpu = time.perf_counter(), time.process_time()
        try:
            return _with_timed_backward(fn, args, kwargs)
        finally:
            CLOCK.add("forward", time.perf_counter() - wall, time.process_time() - cpu)
            CLOCK.depth -= 1

    return wrapper


def install() -> list[str]:
    """Wrap every public function of midle_cli.lq wherever the modules loaded so far hold it; returns their names."""
    import midle_cli.lq as lq

    originals = {name: getattr(lq, name) for name in lq.__all__ if callable(getattr(lq, name))
                 and not isinstance(getattr(lq, name), type)}
    wrapped = {id(fn): timed(fn) for fn in originals.values()}
    for module in [m for name, m in sys.modules.items() if name.startswith("midle_cli") and m is not None]:
        for attr, value in list(vars(module).items()):
            if id(value) in wrapped and value in originals.values():
                setattr(module, attr, wrapped[id(value)])
    return sorted(originals)


def main() -> None:
    """Run the command after ``--`` with the core wrapped, write the clock to OUT.json, exit with the command's status."""
    out, argv = Path(sys.argv[1]), sys.argv[sys.argv.index("--") + 1:]
    names = install()
    sys.argv = ["midle", *argv]
    code = 0
    try:
        runpy.run_module("midle_cli", run_name="__main__")
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else 1
    out.write_text(json.dumps({"functions": names, "calls": CLOCK.calls, **CLOCK.seconds}, indent=2) + "\n")
    sys.exit(code)


if __name__ == "__main__":
    main()
