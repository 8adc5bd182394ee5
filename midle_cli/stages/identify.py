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
from midle_cli.coercion import build_task
from midle_cli.errors import UsageError, one_of
from midle_cli.tasks.identify import BIAS_FORMS, Identified, as_targets, coupled_entries, goal_gap, identify, target_entries
from midle_cli.tasks.linear import LinearTask

THETA0_RATIO = 1.75  # the human starts believing the robot 1.75x as responsive as it is (the arm's 0.7 against 0.4)


THETA_FORMS = ("diag", "full")
"""theta as the diagonal of B (each axis's responsiveness), or every entry of B (axes the human may have turned)."""


def run(
    store: Store, *, demos: str | None, out: Path, bias: bool | None = None, bias_form: str = "auto", force: bool = False,
    theta: str = "diag",
) -> dict[str, Any]:
    """Identify the demos' dynamics, write the task file ``out`` and return the estimates (the --json form).

    ``bias_form`` reads the motor bias's sign from the goal error, the command, or whichever fits better ('auto'); ``theta``
    is diag (theta = diag B) or full (every entry of B). The estimates come with warnings, with their numbers, where the log
    does not look like velocity commands towards a goal along the state's own axes.
    """
    one_of("--bias-form", bias_form, BIAS_FORMS, "--bias-form auto")
    one_of("--theta", theta, THETA_FORMS, "--theta diag")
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
    task = _task(found, data, use_bias, theta)
    warnings = log_warnings(found, x, u, x_next, goal, [int(k) for k in data.episodes["length"]], task)
    notes = [f"identified by `midle task identify` from demos {art.id} ({found.frames} steps, {data.fps:g} frames/s)",
             "A, B and w are least-squares estimates; Q, R, beta, theta and its bounds describe the human and are not",
             "identifiable from the dynamics: edit them (docs/your-robot.md)"] + [f"warning: {w}" for w in warnings]
    if found.bias_form == "command":
        notes.append("w was fitted against the command's direction (x' = A x + B (u + sign(u) w)); the linear task applies it "
                     "against the goal error, which is the same while commands point towards the goal")
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(taskfile.render(task, notes), encoding="utf-8")
    tmp.replace(out)  # a reader never sees half a file
    return {"demos": art.id, "task_file": str(out), "frames": found.frames, "bias": use_bias, "label": task.label, "theta": list(task.theta),
            **_estimates(found), "warnings": warnings}


def log_warnings(found: Identified, x: np.ndarray, u: np.ndarray, x_next: np.ndarray, goal: np.ndarray, lengths: list[int],
                 task: LinearTask) -> list[str]:
    """What the estimates say the log is not: velocity commands along the state's axes towards a mapped goal, with the numbers."""
    out = []
    targets = target_entries(found)
    if targets:
        read = as_targets(x, u, x_next)
        diag = ", ".join(f"{found.A[i, i]:.3g}" for i in range(found.A.shape[0]))
        out.append(f"A is far from I with B about I - A (A_ii {diag}; entries {targets}): the commands look like absolute position "
                   f"targets, not velocities; read as targets (mapping [source] command_type = \"target\") A would be diag("
                   f"{', '.join(f'{read.A[i, i]:.3g}' for i in range(read.A.shape[0]))}); re-ingest, then identify again")
    k = min(found.B.shape)
    flipped = [i for i in range(k) if found.B[i, i] <= 0]
    if flipped:
        entries = ", ".join(f"B[{i},{i}] = {found.B[i, i]:.3g}" for i in flipped)
        out.append(f"{entries} <= 0: the command moves its state entry backwards (or not at all), so theta's bounds for it would be "
                   f"negative; fix: flip or reorder the command's axes ([scale] / [order] command), or --theta full")
    coupled = coupled_entries(found.B)
    if coupled:
        i, j, ratio = coupled[0]
        out.append(f"off-diagonal B[{i},{j}] = {found.B[i, j]:.3g} is {ratio:.0%} of the diagonal it couples (B[{i},{i}] = "
                   f"{found.B[i, i]:.3g}, B[{j},{j}] = {found.B[j, j]:.3g}): the command's axes are turned against the state's, and "
                   f"theta = diag B {'(as written) ' if task.theta[0] == 'B[0,0]' else ''}ignores it; fix: turn the axes in the "
                   f"mapping ([order] / [scale] command), or --theta full (theta = every entry of B)")
    if bool((goal == 0).all()):
        nearest, extent = goal_gap(x, goal, lengths)
        if nearest > 0.5 * extent:
            out.append(f"the goal is the origin (the mapping names none), which the states come no nearer than {nearest:.3g} (median "
                       f"per episode; they move {extent:.3g} in one): the human model would aim there; fix: [signals] goal = "
                       f"\"final\" (each episode's last state) or the target's fields, then ingest again")
    return out


def _task(found: Identified, data: demos_io.DemosData, use_bias: bool, theta: str = "diag") -> LinearTask:
    """The linear task of the estimates, keeping the human's side from the demos' own task file when they have one."""
    recorded = dict(data.midle.get("task", {}))
    n, m = found.B.shape
    A, B = _matrix(found.A), _matrix(found.B)
    w = tuple(float(v) for v in found.w) if use_bias and found.w is not None else (0.0,) * m
    states = np.asarray(data.frames["observation.state"], dtype=np.float64)
    first = states[np.asarray(data.episodes["dataset_from_index"], dtype=np.int64)]  # each episode's first state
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
        values.update(_names(data, n, m))
    if theta == "full":
        values.update(_theta_full(found.B))
    elif not _theta_fits(values, found):
        values.update(_theta_on_diagonal(found.B))
    task = build_task(LinearTask.name, values)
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


def _names(data: demos_io.DemosData, n: int, m: int) -> dict[str, Any]:
    """The robot and its signals as the log names them: label, state and command names, units (``?`` where the mapping gave none)."""
    ingest = data.midle.get("ingest", {})
    fields = ingest.get("source_fields", {})  # the log's own field names, where ingest kept them
    names = fields.get("state") or data.names.get("observation.state") or [f"x{i}" for i in range(n)]
    commands = fields.get("command") or data.names.get("action") or [f"u{i}" for i in range(m)]
    units = ingest.get("units", {})
    robot = ingest.get("robot_type") or data.midle.get("task", {}).get("name", "demos")
    where = f"{ingest['format']} {ingest['source']}" if ingest.get("source") else "demos"
    reading = " (commands read as target - state)" if ingest.get("command_type") == "target" else ""
    return {"label": f"{robot}: {', '.join(names)} from {where}{reading}", "state_names": tuple(names), "command_names": tuple(commands),
            "state_units": (units.get("state") or "?",) * n, "command_units": (units.get("command") or "?",) * m}


def _theta_full(B: np.ndarray) -> dict[str, Any]:
    """theta = every entry of B, each bounded by the largest |B| on either side of both its value and theta_0 = THETA0_RATIO times it."""
    scale = float(np.abs(B).max())
    entries = [(i, j, float(B[i, j])) for i in range(B.shape[0]) for j in range(B.shape[1])]
    return {"theta": tuple(f"B[{i},{j}]" for i, j, _ in entries),
            "theta_low": tuple(min(b, THETA0_RATIO * b) - scale for _, _, b in entries),
            "theta_high": tuple(max(b, THETA0_RATIO * b) + scale for _, _, b in entries),
            "theta_0": tuple(THETA0_RATIO * b for _, _, b in entries)}


def _theta_on_diagonal(B: np.ndarray) -> dict[str, Any]:
    """theta = diag B with bounds from 1/8 to 4 times each entry and theta_0 = THETA0_RATIO times it."""
    k = min(B.shape)
    diag = [float(B[i, i]) for i in range(k)]
    low = tuple(min(b / 8, 4 * b) for b in diag)
    high = tuple(max(b / 8, 4 * b) for b in diag)
    return {"theta": tuple(f"B[{i},{i}]" for i in range(k)), "theta_low": low, "theta_high": high,
            "theta_0": tuple(THETA0_RATIO * b for b in diag)}


def _matrix(M: np.ndarray) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in row) for row in M)


def _vector(v: np.ndarray) -> tuple[float, ...]:
    return tuple(float(e) for e in v)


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
    lines.append(f"wrote task file {out['task_file']} ({out.get('label', '')}; theta {', '.join(out.get('theta', []))}; Q, R, beta "
                 "and theta describe the human: check them)")
    lines += [f"  warning: {w}" for w in out.get("warnings", [])]
    return "\n".join(lines)
