"""The trust checks of theta^ (midle_cli/model/trust.py): each fails on a case built to fail it, naming the right first fix.

The fast tests judge a perfect f_phi, whose theta^_t is the simulated learner's own theta_t, on simulated arm demos and on
copies of them made wrong in one way each (the goal moved, the command's axes turned, commands logged as position targets,
too few episodes, bounds that cut theta off), so each check is tested on what it looks at. The slow test goes through the CLI
(ingest of a CSV log, fit, the model's trust block) as a lab would.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.model import ModelConfig, Scores, build_model, pad_episodes
from midle_cli.model.trust import FIXES, Check, Trust, assess, constant_loglik
from midle_cli.tasks import TaskState
from midle_cli.tasks.identify import as_targets, coupled_entries, identify, target_entries

COLUMNS = {"x": "observation.state", "u_h": "action", "x_next": "observation.next_state", "goal": "observation.goal",
           "theta": "learner.theta"}
TURN = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 degrees about z


@pytest.fixture(scope="module")
def arm(tmp_path_factory: pytest.TempPathFactory) -> demos_io.DemosData:
    from conftest import run_json

    store = tmp_path_factory.mktemp("trust") / "store"
    out = run_json("simulate", "--task", "robot-arm", "--episodes", "16", "--steps", "40", "--seed", "3", "--store", str(store))
    return demos_io.read(Path(out["artifact"]["path"]))


def judged(data: demos_io.DemosData, *, frames: dict[str, np.ndarray] | None = None, episodes: int | None = None,
           task_changes: dict[str, object] | None = None, theta_high: float | None = None) -> Trust:
    """assess() of a perfect f_phi (theta^_t = the learner's theta_t, clipped to the task's bounds) on edited demos."""
    task = TaskRecord.from_json(data.midle["task"], "demos").build()
    if task_changes:
        task = task.replace(**task_changes)
    f = {**data.frames, **(frames or {})}
    lengths = [int(k) for k in data.episodes["length"]][:episodes]
    rows = int(sum(lengths))
    seq = pad_episodes({k: np.asarray(f[c])[:rows] for k, c in COLUMNS.items()}, lengths)
    executed = pad_episodes({k: np.asarray(f["action.executed"])[:rows] for k in ("x", "u_h", "x_next", "goal")}, lengths).u_h
    assert seq.theta is not None
    theta = task.layout.project(seq.theta)
    m = seq.mask
    state = TaskState(seq.x[m], torch.zeros(int(m.sum()), dtype=torch.int64), seq.goal[m])
    loglik = torch.zeros(m.shape, dtype=torch.float64).masked_scatter(m, task.log_likelihood(theta[m], state, seq.u_h[m]))
    model = build_model(ModelConfig(task.n, task.m, task.layout.low, task.layout.high, arch="rule"))
    held = list(range(0, len(lengths), 4))
    return assess(task, model, seq, executed=executed, heldout=held, scores=Scores(loglik, theta))


def by_name(trust: Trust) -> dict[str, Check]:
    return {c.name: c for c in trust.checks}


def test_the_well_specified_arm_passes_every_check(arm) -> None:
    trust = judged(arm)
    checks = by_name(trust)
    assert trust.trusted, trust.line()
    assert trust.line().startswith("trust theta^: every check passes on 16 episodes, 4 held out")
    assert all(c.status in ("pass", "warn", "n/a") for c in trust.checks)
    held = checks["held-out"].values
    assert held["loglik"] > held["constant_loglik"] > held["start_held_loglik"]  # the true learner beats any constant theta
    cover = checks["coverage"].values
    assert 0.4 < cover["cover_50"] < 0.6 and 0.85 < cover["cover_90"] < 0.95  # the model's own noise: chi^2 coverage
    assert checks["goal"].values["toward_share"] > 0.9
    assert checks["command type"].values["target_entries"] == []
    assert checks["axes"].values["rotation_from_task"] < 1e-6


@pytest.mark.parametrize(
    ("case", "first", "failed"),
    [
        ("goal", "goal", r"^[4-7]\d% of the motion the commands ask for, away from the goal, heads towards it .*: the commands aim elsewhere"),
        ("axes", "axes", r"axes turned from the task's \(\|\|R - I\|\| = 2,"),
        ("target", "command type", r"the commands are absolute position targets, not velocities: the state closes a share k = 0\.25"),
        ("few", "episodes", r"^4 episodes, 1 held out"),
        ("bounds", "bounds", r"theta\^ B_\w\w sits at its upper bound 0\.5 in \d+% of frames"),
    ],
)
def test_a_case_built_to_fail_a_check_is_flagged_with_its_first_fix(arm, case, first, failed) -> None:
    f = arm.frames
    x, x_next = f["observation.state"].astype(np.float64), f["observation.next_state"].astype(np.float64)
    target = x + (x_next - x) / 0.25  # a position controller closing a quarter of the gap to its target each step
    edits = {
        "goal": {"frames": {"observation.goal": f["observation.goal"] + np.array([0.25, -0.25, 0.0])}},
        "axes": {"frames": {k: f[k] @ TURN.T for k in ("action", "assist.action", "action.executed")}},
        "target": {"frames": {"action": target, "assist.action": target, "action.executed": target}},
        "few": {"episodes": 4},
        "bounds": {"task_changes": {"theta_high": (0.5, 0.5, 0.5, 0.5), "theta_0": (0.45, 0.45, 0.0, 0.0)}},
    }[case]
    trust = judged(arm, **edits)  # type: ignore[arg-type]
    assert not trust.trusted
    assert trust.failed[0].fix == first, trust.line()
    assert __import__("re").search(failed, trust.failed[0].detail), trust.failed[0].detail
    assert f"first fix ({first}): {trust.failed[0].advice}" in trust.line()
    block = trust.as_json()
    assert block["first_fix"] == first and block["trusted"] is False and json.loads(json.dumps(block)) == block


def test_checks_that_do_not_apply_say_so_and_a_mixture_human_is_not_judged_by_one_gaussian(tmp_path) -> None:
    from conftest import run_json

    out = run_json("simulate", "--task", "goal-influence", "--episodes", "12", "--steps", "10", "--store", str(tmp_path / "s"))
    data = demos_io.read(Path(out["artifact"]["path"]))
    checks = by_name(judged(data))
    assert checks["coverage"].status == "n/a" and "mixture" in checks["coverage"].detail
    assert checks["bounds"].status == "n/a" and "probabilities" in checks["bounds"].detail


def test_the_constant_theta_log_likelihood_with_one_riccati_solution_matches_the_task_frame_by_frame(arm) -> None:
    task = TaskRecord.from_json(arm.midle["task"], "demos").build()
    N = 500
    state = TaskState(torch.tensor(arm.frames["observation.state"][:N], dtype=torch.float64), torch.zeros(N, dtype=torch.int64),
                      torch.tensor(arm.frames["observation.goal"][:N], dtype=torch.float64))
    u = torch.tensor(arm.frames["action"][:N], dtype=torch.float64)
    theta = torch.tensor([0.55, 0.6, -0.1, 0.05], dtype=torch.float64)
    expected = task.log_likelihood(theta.expand(N, -1), state, u)
    assert torch.allclose(constant_loglik(task, theta, state, u), expected, atol=1e-10)


def test_a_position_target_is_told_from_a_velocity_by_the_identified_step() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 3))
    target = x + rng.normal(size=(400, 3))
    k = np.array([0.1, 0.2, 0.3])
    x_next = x + k * (target - x) + 1e-4 * rng.normal(size=(400, 3))
    found = identify(x, target, x_next)
    assert target_entries(found) == [0, 1, 2]
    assert np.allclose(np.diag(found.A), 1 - k, atol=1e-3) and np.allclose(np.diag(found.B), k, atol=1e-3)
    read = as_targets(x, target, x_next)  # the same steps read as target - state: A = I, B = diag(k)
    assert np.allclose(read.A, np.eye(3), atol=1e-3) and np.allclose(read.B, np.diag(k), atol=1e-3)
    velocity = identify(x, target, x + 0.4 * target)
    assert target_entries(velocity) == []


def test_coupled_entries_name_the_off_diagonal_terms_over_half_their_diagonal() -> None:
    B = np.array([[-0.023, 0.0], [0.31, 0.4]])
    assert [(i, j) for i, j, _ in coupled_entries(B)] == [(1, 0)]
    assert coupled_entries(np.diag([0.4, 0.4])) == []


def test_fixes_are_in_the_order_a_lab_would_take_them() -> None:
    assert FIXES.index("command type") < FIXES.index("units") < FIXES.index("axes") < FIXES.index("goal") < FIXES.index("episodes") \
        < FIXES.index("bounds") < FIXES.index("noise")
    checks = (Check("bounds", "fail", "b", "bounds", "widen"), Check("goal", "fail", "g", "goal", "map the goal"))
    trust = Trust(checks, 20, 5, 100)
    assert trust.failed[0].name == "goal" and trust.line() == "do not trust theta^: g; first fix (goal): map the goal (then: bounds)"
    assert math.isfinite(len(trust.as_json()["checks"]))


def _csv(data: demos_io.DemosData, path: Path, frames: dict[str, np.ndarray] | None = None, episodes: int | None = None) -> None:
    """The demos as a CSV log a lab might keep: one row per grid time, the last next state closing each episode."""
    f = {**data.frames, **(frames or {})}
    rows = []
    for e, (a, k) in enumerate(zip(data.episodes["dataset_from_index"], data.episodes["length"])):
        if episodes is not None and e >= episodes:
            break
        cols = {"t": np.arange(k + 1) * 0.2, "episode": e}
        for name, col in (("x", "observation.state"), ("u", "action"), ("a", "assist.action"), ("e", "action.executed"),
                          ("g", "observation.goal")):
            values = np.asarray(f[col][a : a + k], dtype=np.float64)
            last = np.asarray(f["observation.next_state"][a + k - 1], dtype=np.float64) if name == "x" else values[-1]
            values = np.vstack([values, last])
            cols |= {f"{name}{i}": values[:, i] for i in range(3)}
        rows.append(pd.DataFrame(cols))
    pd.concat(rows).to_csv(path, index=False)


MAPPING = """[source]
time = "t"
episode = "episode"
[signals]
state = ["x0", "x1", "x2"]
command = ["u0", "u1", "u2"]
assist = ["a0", "a1", "a2"]
executed = ["e0", "e1", "e2"]
goal = ["g0", "g1", "g2"]
"""


@pytest.mark.slow
def test_through_the_cli_each_case_is_flagged_by_fit_and_the_well_specified_arm_is_trusted(cli, tmp_path) -> None:
    from conftest import run_json

    s = ("--store", str(tmp_path / "store"))
    made = {}
    for name, extra in (("good", ()), ("pinned", ("--set", "task.theta_0=[1.2,1.2,0.0,0.0]"))):
        out = run_json("simulate", "--task", "robot-arm", "--episodes", "30", "--steps", "40", "--seed", "3", *extra, *s)
        made[name] = demos_io.read(Path(out["artifact"]["path"]))
    good = made["good"].frames
    x, x_next = good["observation.state"].astype(np.float64), good["observation.next_state"].astype(np.float64)
    target = x + (x_next - x) / 0.25
    cases = {"good": ("good", {}, None, None), "goal": ("good", {"observation.goal": good["observation.goal"] + [0.25, -0.25, 0.0]}, None, "goal"),
             "axes": ("good", {k: good[k] @ TURN.T for k in ("action", "assist.action", "action.executed")}, None, "axes"),
             "target": ("good", {"action": target, "assist.action": target, "action.executed": target}, None, "command type"),
             "few": ("good", {}, 4, "episodes"), "pinned": ("pinned", {}, None, "bounds")}
    (tmp_path / "map.toml").write_text(MAPPING)
    for name, (source, frames, episodes, first) in cases.items():
        _csv(made[source], tmp_path / f"{name}.csv", frames, episodes)
        ing = run_json("ingest", str(tmp_path / f"{name}.csv"), "--task", "robot-arm", "--mapping", str(tmp_path / "map.toml"), "--fps", "5", *s)
        bounds = ("--set", "task.theta_high=[0.6,0.6,0.5,0.5]", "--set", "task.theta_0=[0.5,0.5,0.0,0.0]") if name == "pinned" else ()
        fit = run_json("fit", "--demos", ing["artifact"]["id"], "--epochs", "6", "--set", "fit.arch=gradient-step",
                       "--set", "fit.response_episodes=0", *bounds, *s)
        trust = json.loads((Path(fit["artifact"]["path"]) / "model.json").read_text())["trust"]
        assert trust["first_fix"] == first, (name, trust["verdict"])
        assert fit["trusted"] is (first is None) and fit["trust"] == trust["verdict"]
