"""Task files: the linear task of a lab's own robot, read by every stage that takes a task, and checked like any setting."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from midle_cli import taskfile
from midle_cli.artifacts import demos as demos_io
from midle_cli.draws import Draws
from midle_cli.tasks import RobotArm
from midle_cli.tasks.linear import LinearTask


def run_json(cli, *args: str) -> dict:
    result = cli(*args, "--json")
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


def arm_file(tmp_path: Path) -> Path:
    """The built-in arm written as a task file, with its goals exactly as the arm computes them."""
    learner = RobotArm.learner_defaults["prediction-error"]
    task = LinearTask(goals=tuple(tuple(g) for g in RobotArm().goals().tolist()), eta=float(learner["eta"]),  # type: ignore[arg-type]
                      step_scale=tuple(learner["step_scale"]))  # type: ignore[arg-type]
    path = tmp_path / "arm.toml"
    path.write_text(taskfile.render(task, ["the built-in robot arm (bias-x) as a task file"]))
    return path


def test_a_task_file_equal_to_the_robot_arm_reproduces_its_demos_and_fit_exactly(cli, tmp_path) -> None:
    path = arm_file(tmp_path)
    args = ("--episodes", "8", "--steps", "12", "--seed", "4")
    arm = run_json(cli, "simulate", "--task", "robot-arm", *args, "--store", str(tmp_path / "a"))
    own = run_json(cli, "simulate", "--task-file", str(path), *args, "--store", str(tmp_path / "b"))
    frames_a = pq.read_table(Path(arm["artifact"]["path"]) / "data/chunk-000/file-000.parquet")
    frames_b = pq.read_table(Path(own["artifact"]["path"]) / "data/chunk-000/file-000.parquet")
    assert frames_a.equals(frames_b)  # the same bytes of every frame column
    fits = [run_json(cli, "fit", "--epochs", "2", "--store", str(tmp_path / s)) for s in "ab"]
    curves = [pq.read_table(Path(f["artifact"]["path"]) / "curve.parquet").to_pandas() for f in fits]
    assert np.allclose(curves[0].drop(columns="epoch").to_numpy(), curves[1].drop(columns="epoch").to_numpy(), rtol=1e-12, atol=1e-12)


def test_linear_task_hooks_match_the_arm_on_random_states() -> None:
    arm, own = RobotArm(), LinearTask()
    draws = Draws.of(torch.Generator().manual_seed(0))
    state, theta = arm.initial(16, draws, demo=True)
    theta = theta + 0.2 * torch.rand(theta.shape, generator=torch.Generator().manual_seed(1))
    u = torch.randn(16, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    assert torch.allclose(own.next_state(state, u), arm.next_state(state, u), atol=1e-15)
    assert torch.allclose(own.predict(theta, state, u), arm.predict(theta, state, u), atol=1e-15)
    assert torch.allclose(own.log_likelihood(theta, state, u), arm.log_likelihood(theta, state, u), atol=1e-9)
    assert own.theta_star == arm.theta_star and own.layout.names == ("B[0,0]", "B[1,1]", "w[0]", "w[1]")


def test_the_task_file_is_recorded_in_the_artifact_and_hashed_into_its_id(cli, tmp_path) -> None:
    path = tmp_path / "slider.toml"
    path.write_text('label = "slider"\nA = [[1.0]]\nB = [[0.5]]\nw = [0.0]\nQ = [[1.0]]\nR = [[0.2]]\ntheta = ["B[0,0]"]\n'
                    'theta_low = [0.05]\ntheta_high = [1.5]\ntheta_0 = [0.9]\ngoals = [[0.2], [-0.2]]\ndemo_centre = [0.0]\n'
                    'demo_spread = [0.3]\nstart = [0.0]\nstart_spread = [0.02]\nstate_names = ["x"]\nstate_units = ["m"]\n'
                    'command_names = ["v"]\ncommand_units = ["m/s"]\nsteps = 10\n')
    first = run_json(cli, "simulate", "--task-file", str(path), "--episodes", "4", "--store", str(tmp_path / "s"))
    info = json.loads((Path(first["artifact"]["path"]) / "meta/info.json").read_text())
    assert info["midle"]["task"]["name"] == "linear" and info["midle"]["task"]["label"] == "slider"
    assert info["midle"]["task"]["B"] == [[0.5]]
    data = demos_io.read(Path(first["artifact"]["path"]))
    assert data.frames["observation.state"].shape == (40, 1) and data.frames["learner.theta"].shape == (40, 1)
    path.write_text(path.read_text().replace("B = [[0.5]]", "B = [[0.6]]"))
    second = run_json(cli, "simulate", "--task-file", str(path), "--episodes", "4", "--store", str(tmp_path / "s"))
    assert second["artifact"]["id"] != first["artifact"]["id"] and not second["up_to_date"]


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, r"task file .*missing.toml does not exist; fix: midle task identify --demos REF"),
        ("A = [[1.0", r"task file .*bad.toml is not valid TOML"),
        ('name = "robot-arm"\n', r"name must be 'linear' \(the task a file defines\), got 'robot-arm'"),
        ("B = [[0.4, 0.0]]\n", r"task.B must be 3 x 2 \(n = 3 rows of A, m = 2 columns of B\)"),
        ('theta = ["C[0,0]"]\ntheta_low = [0.0]\ntheta_high = [1.0]\ntheta_0 = [0.5]\n', r"task.theta entry 'C\[0,0\]' must be"),
        ("R = [[0.2, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 0.2]]\n", r"task.R must be symmetric positive definite"),
        ("colour = 3\n", r"unknown setting 'task.colour'"),
        ("steps = " + "[" * 100_000 + "]" * 100_000 + "\n", r"task file .*bad.toml nests too deep or holds an integer too long to read"),
        ("steps = " + "9" * 5000 + "\n", r"task file .*bad.toml nests too deep or holds an integer too long to read \(over 4300 digits\)"),
        ("".join(f"{k} = {json.dumps(v)}\n" for k, v in {"A": [[1.0 if i == j else 0.0 for j in range(21)] for i in range(21)]}.items()),
         r"n = 21 states and m = 3 commands: at most 20 of each, since every Riccati solve holds a Stein system of n\^2 x n\^2 "
         r"\(at 21: 1.559 MB a thread"),
        ("demo_spread = [0.3, -0.3, 0.0]\n", r"task.demo_spread is a half-width and must be >= 0 entry by entry; entry 1 is -0.3"),
    ],
)
def test_bad_task_files_are_one_line_exit_2_naming_the_file(cli, tmp_path, content, message) -> None:
    path = tmp_path / ("missing.toml" if content is None else "bad.toml")
    if content is not None:
        path.write_text(content)
    result = cli("simulate", "--task-file", str(path), "--store", str(tmp_path / "s"))
    assert result.exit_code == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert re.search(message, result.stderr), result.stderr
    assert not (tmp_path / "s").exists()


SLIDER = ('label = "slider"\nA = [[1.0]]\nB = [[0.5]]\nw = [0.0]\nQ = [[1.0]]\nR = [[0.2]]\ntheta = ["B[0,0]"]\ntheta_low = [0.05]\n'
          'theta_high = [1.5]\ntheta_0 = [0.9]\ngoals = [[0.2], [-0.2]]\ndemo_centre = [0.0]\ndemo_spread = [0.3]\nstart = [0.0]\n'
          'start_spread = [0.02]\nstate_names = ["x"]\nstate_units = ["m"]\ncommand_names = ["v"]\ncommand_units = ["m/s"]\nsteps = 6\n')


def artifacts(store: Path) -> set[str]:
    """Every artifact folder and every build entry of a store."""
    return {p.relative_to(store).as_posix() for p in [*store.glob("*/*"), *store.glob(".tmp/*")] if p.parent.name != ".locks"}


def slider_files(tmp_path: Path) -> dict[str, Path]:
    """A 1-state slider, the same with B = 0.6, and a 2-state slider (two independent axes)."""
    two = {"A": "[[1.0, 0.0], [0.0, 1.0]]", "B": "[[0.5, 0.0], [0.0, 0.5]]", "w": "[0.0, 0.0]", "Q": "[[1.0, 0.0], [0.0, 1.0]]",
           "R": "[[0.2, 0.0], [0.0, 0.2]]", "goals": "[[0.2, 0.0], [-0.2, 0.0]]", "demo_centre": "[0.0, 0.0]", "demo_spread": "[0.3, 0.3]",
           "start": "[0.0, 0.0]", "start_spread": "[0.02, 0.02]", "state_names": '["x", "y"]', "state_units": '["m", "m"]',
           "command_names": '["v", "w"]', "command_units": '["m/s", "m/s"]'}
    lines = SLIDER.splitlines()
    texts = {"one": SLIDER, "other_b": SLIDER.replace("B = [[0.5]]", "B = [[0.6]]"),
             "two": "\n".join(f"{k} = {two[k]}" if (k := line.split(" = ")[0]) in two else line for line in lines) + "\n"}
    out = {}
    for name, text in texts.items():
        out[name] = tmp_path / f"{name}.toml"
        out[name].write_text(text)
    return out


def test_inputs_of_another_task_file_are_exit_3_naming_the_constant_before_any_environment(cli, tmp_path) -> None:
    files, s = slider_files(tmp_path), ("--store", str(tmp_path / "s"))
    demos = run_json(cli, "simulate", "--task-file", str(files["one"]), "--episodes", "4", *s)["artifact"]["id"]
    model = run_json(cli, "fit", "--epochs", "1", "--set", "fit.response_episodes=0", *s)["artifact"]["id"]
    policy = run_json(cli, "teach", "--timesteps", "64", "--n-envs", "4", "--set", "teach.n_steps=16", "--set", "teach.batch_size=32",
                      *s)["artifact"]["id"]
    two = run_json(cli, "simulate", "--task-file", str(files["two"]), "--episodes", "4", *s)["artifact"]["id"]
    other = run_json(cli, "simulate", "--task-file", str(files["other_b"]), "--episodes", "4", *s)["artifact"]["id"]
    sizes = "was made for another task: its state size n is 1, this run's is 2"
    cases = [
        (("teach", "--model", model, "--task-file", str(files["two"]), "--timesteps", "64"), f"model {model} {sizes}"),
        (("teach", "--model", model, "--task-file", str(files["other_b"]), "--timesteps", "64"), "its task.B is [[0.5]], this run's is [[0.6]]"),
        (("simulate", "--policy", policy, "--task-file", str(files["two"]), "--episodes", "2"), f"policy {policy} {sizes}"),
        (("evaluate", "--policy", policy, "--task-file", str(files["other_b"]), "--seeds", "1", "--episodes", "1"), "its task.B is [[0.5]]"),
        (("predict", "--model", model, "--demos", two), f"demos {two} was made for another task: its state size n is 2, this run's is 1"),
        (("fit", "--demos", two, "--init-from", model, "--epochs", "1"), f"--init-from {model} {sizes}"),
        (("fit", "--demos", demos, "--demos", other, "--epochs", "1"), "the task's constants and the rate must be the same, and B differs"),
        (("simulate", "--policy", policy, "--task", "robot-arm", "--episodes", "2"), f"--policy {policy} was trained for task linear, "
         "not robot-arm; fix: give a policy of robot-arm, or run it on its own task (--task-file with the task file it was trained on)"),
    ]
    before = artifacts(tmp_path / "s")
    for args, message in cases:
        result = cli(*args, *s)
        assert result.exit_code == 3 and message in result.stderr, (args, result.stderr)
        assert len(result.stderr.strip().splitlines()) == 1 and "--task linear" not in result.stderr
        assert artifacts(tmp_path / "s") == before, args  # nothing published, nothing left in .tmp
    tuned = run_json(cli, "fit", "--demos", other, "--init-from", model, "--epochs", "1", "--set", "fit.response_episodes=0", *s)
    assert not tuned["up_to_date"]  # a fine-tune may follow other dynamics of the same sizes


def test_a_named_tasks_policy_on_a_task_file_names_only_the_options_given(cli, live_store, tmp_path) -> None:
    result = cli("simulate", "--policy", live_store.ppo, "--task-file", str(slider_files(tmp_path)["one"]), "--store", str(live_store.root))
    assert result.exit_code == 3 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert result.stderr.rstrip().endswith(f"--policy {live_store.ppo} was trained for task lunar-lander, not linear; fix: give a policy of "
                                           "linear, or run it on its own task (--task lunar-lander)"), result.stderr
    assert "both name the task" not in result.stderr


def test_task_and_task_file_together_are_a_usage_error(cli, tmp_path) -> None:
    result = cli("simulate", "--task", "robot-arm", "--task-file", str(arm_file(tmp_path)), "--store", str(tmp_path / "s"))
    assert result.exit_code == 2 and "--task robot-arm and --task-file" in result.stderr and "both name the task" in result.stderr
