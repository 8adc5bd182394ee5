"""`midle task identify`: estimate a linear task's A, B (and motor bias w) from demos and write a task file.

Least squares on the logged steps (``midle_cli.tasks.identify``): x_{t+1} from x_t and the executed
command, with standard errors and the residual. The task file keeps what the demos' own task
says about the human when it is a task file's (names, units, Q, R, beta, theta), else starts
from the linear task's defaults with the demos' feature names; theta defaults to the diagonal
of B, the robot's responsiveness per axis, which a person learns while operating it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from midle_cli import taskfile
from midle_cli.artifacts import Store
from midle_cli.artifacts import demos as demos_io
from midle_cli.errors import UsageError
from midle_cli.settings import build_task
from midle_cli.tasks.identify import BIAS_FORMS, Identified, identify
from midle_cli.tasks.linear import LinearTask

THETA0_RATIO = 1.75  # the human starts believing the robot 1.75x as responsive as it is (the arm's 0.7 against 0.4)


def run(
    store: Store, *, demos: str | None, out: Path, bias: bool | None = None, bias_form: str = "auto", force: bool = False,
) -> dict[str, Any]:
    """Identify the demos' dynamics, write the task file ``out`` and return the estimates (the --json form).

    ``bias_form`` reads the motor bias's sign from the goal error, the command, or whichever fits better ('auto').
    """
    if bias_form not in BIAS_FORMS:
        raise UsageError(f"--bias-form must be one of {', '.join(BIAS_FORMS)}, got '{bias_form}'; fix: --bias-form auto")
    if out.exists() and not force:
        raise UsageError(f"{out} exists; fix: --out another file, or --force to replace it")
    art = store.load("demos", demos)
    data = demos_io.read(art.path)
    f = data.frames
    x, u, x_next, goal = (np.asarray(f[k], dtype=np.float64) for k in
                          ("observation.state", "action.executed", "observation.next_state", "observation.goal"))
    n, m = x.shape[1], u.shape[1]
    use_bias = (n == m and bool(np.abs(goal).max() > 0)) if bias is None else bias
    found = identify(x, u, x_next, goal if use_bias else None, source=f"demos {art.id}", bias=bias_form)
    task = _task(found, data, use_bias)
    notes = [f"identified by `midle task identify` from demos {art.id} ({found.frames} steps, {data.fps:g} frames/s)",
             "A, B and w are least-squares estimates; Q, R, beta, theta and its bounds describe the human and are not",
             "identifiable from the dynamics: edit them (docs/your-robot.md)"]
    if found.bias_form == "command":
        notes.append("w was fitted against the command's direction (x' = A x + B (u + sign(u) w)); the linear task applies it "
                     "against the goal error, which is the same while commands point towards the goal")
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(taskfile.render(task, notes), encoding="utf-8")
    tmp.replace(out)  # a reader never sees half a file
    return {"demos": art.id, "task_file": str(out), "frames": found.frames, "bias": use_bias, **_estimates(found)}


def _task(found: Identified, data: demos_io.DemosData, use_bias: bool) -> LinearTask:
    """The linear task of the estimates, keeping the human's side from the demos' own task file when they have one."""
    recorded = dict(data.midle.get("task", {}))
    n, m = found.B.shape
    A, B = _matrix(found.A), _matrix(found.B)
    w = tuple(float(v) for v in found.w) if use_bias and found.w is not None else (0.0,) * m
    first = _first_states(data)
    centre = first.mean(0)
    spread = np.abs(first - centre).max(0)
    goals = np.unique(np.round(np.asarray(data.frames["observation.goal"], dtype=np.float64), 9), axis=0)[:16]
    values: dict[str, Any] = {
        "A": A, "B": B, "w": w, "dt": 1.0 / data.fps, "steps": int(np.median(data.episodes["length"])),
        "goals": _matrix(goals), "demo_centre": _vector(centre), "demo_spread": _vector(spread), "start": _vector(centre),
        "start_spread": _vector(spread), "Q": _matrix(np.eye(n)), "R": _matrix(0.2 * np.eye(m)),
    }
    if recorded.get("name") == LinearTask.name and len(recorded.get("A", [])) == n:
        keep = ("label", "state_names", "state_units", "command_names", "command_units", "Q", "R", "beta", "learner", "eta",
                "eta_likelihood", "epsilon", "step_scale", "theta", "theta_low", "theta_high", "theta_0")
        values.update({k: recorded[k] for k in keep if k in recorded})
    else:
        fields = data.midle.get("ingest", {}).get("source_fields", {})  # the log's own field names, where ingest kept them
        names = fields.get("state") or data.names.get("observation.state") or [f"x{i}" for i in range(n)]
        commands = fields.get("command") or data.names.get("action") or [f"u{i}" for i in range(m)]
        values.update(label=f"identified from {recorded.get('name', 'demos')} demos", state_names=tuple(names),
                      command_names=tuple(commands), state_units=("?",) * n, command_units=("?",) * m)
    if not _theta_fits(values, found):
        values.update(_theta_on_diagonal(found.B))
    task = build_task(LinearTask.name, {k: _plain(v) for k, v in values.items()})
    assert isinstance(task, LinearTask)
    return task


def _theta_fits(values: dict[str, Any], found: Identified) -> bool:
    """Whether a kept theta layout still holds the new theta* within its bounds."""
    if "theta" not in values:
        return False
    probe = dataclasses.replace(LinearTask(), A=values["A"], B=values["B"], w=values["w"], theta=tuple(values["theta"]))
    low, high = values.get("theta_low", ()), values.get("theta_high", ())
    star = probe.theta_star
    return len(low) == len(high) == len(star) and all(lo <= s <= hi for s, lo, hi in zip(star, low, high))


def _theta_on_diagonal(B: np.ndarray) -> dict[str, Any]:
    """theta = diag B with bounds from 1/8 to 4 times each entry and theta_0 = THETA0_RATIO times it."""
    k = min(B.shape)
    diag = [float(B[i, i]) for i in range(k)]
    low = tuple(min(b / 8, 4 * b) for b in diag)
    high = tuple(max(b / 8, 4 * b) for b in diag)
    return {"theta": tuple(f"B[{i},{i}]" for i in range(k)), "theta_low": low, "theta_high": high,
            "theta_0": tuple(THETA0_RATIO * b for b in diag)}


def _first_states(data: demos_io.DemosData) -> np.ndarray:
    x = np.asarray(data.frames["observation.state"], dtype=np.float64)
    return x[np.asarray(data.episodes["dataset_from_index"], dtype=np.int64)]


def _matrix(M: np.ndarray) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in row) for row in M)


def _vector(v: np.ndarray) -> tuple[float, ...]:
    return tuple(float(e) for e in v)


def _plain(value: Any) -> Any:
    """Tuples as lists: the settings layer reads JSON-like values."""
    return [_plain(v) for v in value] if isinstance(value, (tuple, list)) else value


def _estimates(found: Identified) -> dict[str, Any]:
    out = {"A": found.A.tolist(), "B": found.B.tolist(), "se_A": found.se_A.tolist(), "se_B": found.se_B.tolist(),
           "residual_rms": found.residual_rms.tolist(), "r2": [None if np.isnan(v) else float(v) for v in found.r2]}
    if found.w is not None and found.se_w is not None:
        out.update(w=found.w.tolist(), se_w=found.se_w.tolist(), bias_form=found.bias_form, rss=found.rss)
    return out


def summary_text(out: dict[str, Any]) -> str:
    """The lines `midle task identify` prints without --json."""
    def rows(name: str, values: list[Any], errors: list[Any]) -> list[str]:
        cells = [", ".join(f"{v:.4g} ± {e:.2g}" for v, e in zip(row, err)) for row, err in zip(values, errors)]
        return [f"  {name} = [{cells[0]}]"] + [f"      [{c}]" for c in cells[1:]]

    lines = [f"identified from {out['frames']} steps of demos {out['demos']} (least squares, ± one standard error)"]
    lines += rows("A", out["A"], out["se_A"]) + rows("B", out["B"], out["se_B"])
    if "w" in out:
        lines += rows("w", [out["w"]], [out["se_w"]])
        against = {"goal": "the goal error, sign(x - x_g)", "command": "the command's direction, -sign(u)"}[out["bias_form"]]
        compared = ", ".join(f"{k} {v:.4g}" for k, v in out["rss"].items())
        lines.append(f"  bias against {against} (residual sum of squares: {compared})")
    lines.append("  residual rms per state entry: " + ", ".join(f"{v:.3g}" for v in out["residual_rms"]) +
                 "; R^2 of the change: " + ", ".join("-" if v is None else f"{v:.3f}" for v in out["r2"]))
    lines.append(f"wrote task file {out['task_file']} (Q, R, beta and theta describe the human: check them)")
    return "\n".join(lines)
