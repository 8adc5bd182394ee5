"""`midle teach` and `midle evaluate` through the CLI on a small study, and their bad input."""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import json
import shutil
import socket
import tempfile
import threading
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import snapshot
from scipy import stats
from typer.testing import CliRunner

from midle_cli.artifacts import Store, policy_io
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts import manifest as mf
from midle_cli.artifacts.schemas import load_schema
from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.cli import app
from midle_cli.draws import Draws
from midle_cli.learners import Learner, family, learner_config
from midle_cli.rollout import RandomCorrection, rollout
from midle_cli.tasks import TaskState
from midle_cli.tasks.lunar_lander import LunarLander
from midle_cli.teaching.baselines import RANDOM_STREAM_OFFSET
from midle_cli.teaching.mdp import observation
from midle_cli.teaching.people import EVALUATION_STREAM_OFFSET, PEOPLE_STREAM_OFFSET
from midle_cli.teaching.robots import PassiveRobot

SMALL_TEACH = ("--timesteps", "512", "--n-envs", "8", "--set", "teach.n_steps=32", "--set", "teach.batch_size=64")
SMALL_EVAL = ("--seeds", "2", "--episodes", "3", "--workers", "1")


def midle(*args: str) -> dict:
    result = CliRunner().invoke(app, [*args, "--json"], catch_exceptions=False)
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    """A lunar-lander store with demos, a model and the two trained teaching policies."""
    store = tmp_path_factory.mktemp("study") / "store"
    s = ("--store", str(store))
    midle("simulate", "--episodes", "10", "--steps", "8", *s)
    midle("fit", "--epochs", "2", *s)
    for baseline in ("active-teach", "oracle"):
        midle("teach", "--baseline", baseline, *SMALL_TEACH, *s)
    return store


@pytest.fixture(scope="module")
def assist_study(tmp_path_factory) -> Path:
    """A goal-influence store with demos, a model and the Learning Assist and Static Assist policies."""
    store = tmp_path_factory.mktemp("assist") / "store"
    s = ("--store", str(store))
    midle("simulate", "--task", "goal-influence", "--episodes", "10", "--steps", "8", *s)
    # a 2-epoch rule may still hold theta_0 (its last layer starts at zero); the transformer's random weights move theta
    midle("fit", "--epochs", "2", "--set", "fit.arch=transformer", *s)
    for baseline in ("learning-assist", "static-assist"):
        midle("teach", "--baseline", baseline, *SMALL_TEACH, *s)
    return store


def evaluation_files(out: dict) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    folder = Path(out["artifact"]["path"])
    return pd.read_parquet(folder / "steps.parquet"), pd.read_parquet(folder / "episodes.parquet"), json.loads((folder / "info.json").read_text())


def test_teach_writes_a_policy_and_is_up_to_date_the_second_time(study: Path) -> None:
    again = midle("teach", "--baseline", "oracle", *SMALL_TEACH, "--store", str(study))
    assert again["up_to_date"] and again["baseline"] == "oracle"
    policy = Path(again["artifact"]["path"])
    info = json.loads((policy / "policy.json").read_text())
    assert info["baseline"] == "oracle" and info["policy_type"] == "sb3-actor-critic"
    assert "mode" not in info and "planner" not in info  # policy_type alone says what the policy is
    assert info["learner"]["name"] == "prediction-error" and (policy / "policy.pt").stat().st_size > 0
    assert info["policy_type"] == "sb3-actor-critic" and not (policy / "policy.zip").exists()


def test_training_a_policy_leaves_nothing_in_the_temporary_folder(study: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where SB3's default logger would make its SB3-<time> folder
    midle("teach", "--baseline", "active-teach", *SMALL_TEACH, "--force", "--store", str(study))
    assert list(tmp_path.iterdir()) == []


def test_evaluation_has_every_baseline_and_the_schema_columns(study: Path, tmp_path: Path) -> None:
    out = midle("evaluate", *SMALL_EVAL, "--store", str(study))
    steps, episodes, info = evaluation_files(out)
    schema = load_schema("evaluation")
    assert [c["name"] for c in schema["step_columns"]] == list(steps.columns)
    assert [c["name"] for c in schema["episode_columns"]] == list(episodes.columns)
    assert info["baselines"] == ["active-teach", "oracle", "passive-learn", "random"]
    assert (info["people"], info["streams"]) == ("demos", "separate")  # the defaults, recorded; the old behaviour leaves no key
    assert len(steps) == 4 * 2 * 3 * 8 and len(episodes) == 4 * 2 * 3
    # the per-episode summaries are recomputed from the long table
    auc = steps.groupby(["baseline", "seed", "episode"])["theta_error"].sum()
    merged = episodes.set_index(["baseline", "seed", "episode"])["theta_error_auc"]
    assert np.allclose(auc.loc[merged.index].to_numpy(), merged.to_numpy(), rtol=0, atol=1e-12)
    passive = steps[steps.baseline == "passive-learn"]
    assert (passive.effort == 0).all() and passive.theta_hat.map(lambda v: np.isnan(v).all()).all()
    oracle = steps[steps.baseline == "oracle"]
    assert np.allclose(np.stack(oracle.theta), np.stack(oracle.theta_hat))
    # every baseline faces the same starting states on the same seed
    first = steps[steps.t == 0].groupby(["baseline"])["x"].apply(lambda s: np.stack(s.to_numpy()))
    assert all(np.array_equal(first.iloc[0], v) for v in first)


def test_an_evaluation_as_before_the_settings_records_neither(study: Path) -> None:
    out = midle("evaluate", *SMALL_EVAL, "--set", "evaluate.people=prior", "--set", "evaluate.streams=shared", "--store", str(study))
    _, _, info = evaluation_files(out)
    assert "people" not in info and "streams" not in info  # info.json has the bytes an evaluation made before them had


def test_the_assistance_chain_evaluates_learning_assist_and_static_assist(assist_study: Path) -> None:
    out = midle("evaluate", *SMALL_EVAL, "--store", str(assist_study))
    steps, episodes, info = evaluation_files(out)
    assert info["baselines"] == ["learning-assist", "static-assist", "random"] and len(episodes) == 3 * 2 * 3
    start = steps[steps.t == 0].set_index(["baseline", "seed", "episode"]).sort_index()
    static, learning = steps[steps.baseline == "static-assist"], steps[steps.baseline == "learning-assist"]
    # Static Assist believes the population's theta_0 for ever, though each person starts from a theta_0 of their own (the
    # demos' spread: evaluate.people = demos); Learning Assist's belief moves with f_phi
    task = TaskRecord.from_json(info["task"], "evaluation").build()
    theta0 = np.stack(start.loc["static-assist", "theta"].to_numpy())
    assert np.abs(theta0 - np.asarray(task.theta_0)).max(axis=1).min() > 1e-3 and np.ptp(theta0[:, 0]) > 0.1
    assert np.allclose(np.stack(static.theta_hat), np.asarray(task.theta_0)[None], rtol=0, atol=1e-12)
    first = np.stack([start.loc[("learning-assist", s, e), "theta_hat"] for s, e in zip(learning.seed, learning.episode)])
    assert np.abs(np.stack(learning.theta_hat) - first).max() > 1e-3
    assert np.allclose(steps.effort, [np.linalg.norm(np.asarray(u) - np.asarray(h)) for u, h in zip(steps.u, steps.u_h)], atol=1e-6)
    x0 = start["x"].groupby(level=0).apply(lambda v: np.stack(v.to_numpy()))
    assert all(np.array_equal(x0.iloc[0], v) for v in x0)
    report = midle("report", "--evaluation", out["artifact"]["id"], "--format", "json", "--store", str(assist_study))
    per_seed = episodes.groupby(["baseline", "seed"]).mean(numeric_only=True)
    for hid, metric in (("H4", "theta_error_auc"), ("H5", "task_cost_total")):
        h = next(h for h in report["hypotheses"] if h["id"] == hid)
        expected = stats.ttest_ind(per_seed.loc["learning-assist", metric], per_seed.loc["static-assist", metric], equal_var=False,
                                   alternative="less")
        assert h["verdict"] in ("supported", "not supported") and h["p_value"] == pytest.approx(expected.pvalue, rel=1e-9)


def test_results_are_the_same_bytes_whichever_backend_ran_them(study: Path, tmp_path: Path) -> None:
    outs = {}
    for name, extra in {"inline": ("--workers", "1"), "pool": ("--workers", "2")}.items():
        store = tmp_path / name
        shutil.copytree(study, store)
        outs[name] = midle("evaluate", "--seeds", "2", "--episodes", "3", *extra, "--store", str(store))
    if importlib.util.find_spec("distributed") is not None:  # the dask extra is optional
        store = tmp_path / "dask"
        shutil.copytree(study, store)
        outs["dask"] = midle("evaluate", "--seeds", "2", "--episodes", "3", "--backend", "dask", "--workers", "2", "--store", str(store))
    digest = {k: hashlib.sha256((Path(o["artifact"]["path"]) / "steps.parquet").read_bytes()).hexdigest() for k, o in outs.items()}
    assert len(set(digest.values())) == 1, digest
    assert len({o["artifact"]["id"] for o in outs.values()}) == 1


@pytest.mark.parametrize("name", ["kalman", "sign"])
def test_learner_override_runs_the_other_family_in_the_rollouts(study: Path, name: str) -> None:
    """The untrained baselines' theta_t in steps.parquet is a rollout of that family itself, and the oracle's moved off the default's."""
    out = midle("evaluate", *SMALL_EVAL, "--learner", name, "--store", str(study))
    steps, _, info = evaluation_files(out)
    assert info["learner"]["name"] == name
    task = TaskRecord.from_json(info["task"], "evaluation").build()
    for baseline, robot in (("passive-learn", lambda seed: PassiveRobot()),
                            ("random", lambda seed: RandomCorrection(task, task.assist_scale, Draws.shared(seed + RANDOM_STREAM_OFFSET)))):
        for seed in (0, 1):  # the default streams and people: seed s on its own stream, theta_0 drawn on another
            draws = Draws.shared(seed + EVALUATION_STREAM_OFFSET)
            state, _ = task.initial(3, draws, demo=False)
            theta0 = task.initial_theta(3, Draws.shared(seed + PEOPLE_STREAM_OFFSET), demo=True)
            traj = rollout(task, Learner(task, learner_config(task, name)), robot(seed), state, theta0, task.steps, 0.5, draws)
            rows = steps[(steps.baseline == baseline) & (steps.seed == seed)].sort_values(["episode", "t"])
            assert np.allclose(np.stack(rows.theta), traj.theta.reshape(-1, task.layout.dim).numpy(), rtol=0, atol=1e-12)
    default = evaluation_files(midle("evaluate", *SMALL_EVAL, "--store", str(study)))[0]
    oracle = lambda table: np.stack(table[table.baseline == "oracle"].sort_values(["seed", "episode", "t"]).theta)  # noqa: E731
    assert np.abs(oracle(steps) - oracle(default)).max() > 1e-3


def _replayed(task, name: str, rows: pd.DataFrame) -> np.ndarray:  # type: ignore[no-untyped-def]
    """theta_1..theta_{T-1} of one episode, recomputed from its theta_0 by the family's own step fed the recorded x, uH, u, x'."""
    col = lambda c: torch.tensor(np.stack(rows[c].to_numpy()), dtype=torch.float64)  # noqa: E731
    x, goal, u_h, u = col("x"), col("goal"), col("u_h"), col("u")
    step = family(name).step(task, learner_config(task, name))
    ls = step.init(col("theta")[:1])
    out = []
    for t in range(len(rows) - 1):  # x_{t+1} is the next row's x; the lander's phase is always 0
        ls = step.update(ls, TaskState(x[t : t + 1], torch.zeros(1, dtype=torch.long), goal[t : t + 1]), u_h[t : t + 1], u[t : t + 1],
                         x[t + 1 : t + 2])
        out.append(ls.theta[0].numpy())
    return np.stack(out)


def test_evaluate_learner_rolls_each_person_out_under_that_learners_own_step(study: Path) -> None:
    """Two --learner evaluations: every baseline's recorded theta_t follows its learner's step from the recorded commands and states,
    not the other learner's, and the two learners' people part after the same start."""
    runs = {name: evaluation_files(midle("evaluate", *SMALL_EVAL, "--learner", name, "--store", str(study)))
            for name in ("prediction-error", "kalman")}
    task = TaskRecord.from_json(runs["kalman"][2]["task"], "evaluation").build()
    for name, (steps, _, info) in runs.items():
        assert info["learner"]["name"] == name
        other = "kalman" if name == "prediction-error" else "prediction-error"
        for (baseline, seed, episode), rows in steps.groupby(["baseline", "seed", "episode"]):
            rows = rows.sort_values("t")
            recorded = np.stack(rows.theta.to_numpy())[1:]
            assert np.allclose(_replayed(task, name, rows), recorded, rtol=0, atol=1e-9), (name, baseline, seed, episode)
            if baseline == "active-teach" and seed == 0 and episode == 0:
                assert np.abs(_replayed(task, other, rows) - recorded).max() > 1e-3, (name, "the other learner's step fits too")
    theta = {name: np.stack(s.sort_values(["baseline", "seed", "episode", "t"]).theta.to_numpy()) for name, (s, _, _) in runs.items()}
    first = runs["kalman"][0].sort_values(["baseline", "seed", "episode", "t"]).t.to_numpy() == 0
    assert np.array_equal(theta["kalman"][first], theta["prediction-error"][first])  # the same people
    assert np.abs(theta["kalman"][~first] - theta["prediction-error"][~first]).max() > 1e-2


BAD = [
    (["evaluate", "--seeds", "0"], 2, "evaluate.seeds must be >= 1, got 0"),
    (["evaluate", "--episodes", "0"], 2, "evaluate.episodes must be >= 1"),
    (["evaluate", "--task", "robot-arm"], 4, "no policy artifact for robot-arm"),
    (["evaluate", "--learner", "bayes"], 2, "learner 'bayes' does not apply to task lunar-lander"),
    (["evaluate", "--physics", "mujoco"], 2, "mujoco"),
    (["evaluate", "--set", "evaluate.people=all"], 2, "evaluate.people must be one of demos, prior, got 'all'; fix: --set evaluate.people=demos"),
    # nothing listens on port 9: the client gives up after connect_timeout
    (["evaluate", "--backend", "dask", "--scheduler", "tcp://127.0.0.1:9", "--set", "evaluate.connect_timeout=1"], 2,
     "cannot reach the Dask scheduler at tcp://127.0.0.1:9"),
    (["evaluate", "--set", "evaluate.connect_timeout=0"], 2, "evaluate.connect_timeout must be > 0 seconds, got 0"),
    (["evaluate", "--backend", "dask", "--scheduler", "junk"], 2, "--scheduler junk is not a Dask scheduler address"),
    (["evaluate", "--backend", "dask", "--scheduler", "foo://x:1"], 2, "--scheduler foo://x:1 is not a Dask scheduler address"),
    (["teach", "--baseline", "learning-assist"], 2, "baseline learning-assist does not apply to task lunar-lander"),
    (["teach", "--baseline", "nope"], 2, "teach.baseline must be one of"),
    (["teach", "--task", "robot-arm"], 3, "model was fitted to task lunar-lander, not robot-arm"),
    (["teach", "--timesteps", "0"], 2, "teach.timesteps must be >= 1"),
    (["teach", "--task", "junk"], 2, "unknown task 'junk'; valid tasks: lunar-lander, robot-arm"),
    (["evaluate", "--task", "junk"], 2, "unknown task 'junk'; valid tasks: lunar-lander, robot-arm"),
    # a task whose constants are not the ones the model or policy was made for, before any environment is built
    (["teach", "--set", "task.Q=[2.0,1.0]"], 3, "was made for another task: its task.Q is [1.0, 1.0], this run's is [2.0, 1.0]"),
    (["evaluate", *SMALL_EVAL, "--set", "task.R=7"], 3, "was made for another task: its task.R is"),
    (["simulate", "--policy", "latest", "--episodes", "2", "--set", "task.A=[[1.0,0.3],[0.0,1.0]]"], 3, "its task.A is [[1.0, 0.2]"),
    (["evaluate", "--seeds", "1000000000"], 2, "x 1000000000 seeds x 10 episodes x 8 steps = "),
    (["evaluate", "--episodes", "1000000000"], 2, "is more than the 2000000 one evaluation holds in memory (about 5 GB); fix: fewer"),
]


@pytest.mark.parametrize("args, code, message", BAD, ids=[" ".join(a[0]) for a in BAD])
def test_bad_input_is_one_line_with_exit_code_and_nothing_published(study: Path, args: list[str], code: int, message: str) -> None:
    if message.startswith("cannot reach the Dask scheduler") and importlib.util.find_spec("distributed") is None:
        pytest.skip("the dask extra is not installed (without it, --backend dask is the usage error the extra's install names)")
    before = snapshot(study)
    result = CliRunner().invoke(app, [*args, "--store", str(study)], catch_exceptions=False)
    assert result.exit_code == code, result.stderr
    assert message.lower() in result.stderr.lower() and "Traceback" not in result.stderr
    assert snapshot(study) == before


@pytest.mark.skipif(importlib.util.find_spec("distributed") is None, reason="the dask extra is not installed")
def test_a_server_that_is_not_a_dask_scheduler_is_a_usage_error(study: Path) -> None:
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]

    def answer_garbage() -> None:
        with contextlib.suppress(OSError):
            while True:
                conn, _ = server.accept()
                conn.sendall(b"\xff" * 4096)  # read by distributed as an absurd frame size
                conn.close()

    threading.Thread(target=answer_garbage, daemon=True).start()
    before = snapshot(study)
    try:
        result = CliRunner().invoke(app, ["evaluate", *SMALL_EVAL, "--force", "--backend", "dask", "--scheduler", f"tcp://127.0.0.1:{port}",
                                          "--store", str(study)], catch_exceptions=False)  # --force: an up-to-date run connects nowhere
    finally:
        server.close()
    assert result.exit_code == 2 and f"cannot reach the Dask scheduler at tcp://127.0.0.1:{port}" in result.stderr, result.stderr
    assert snapshot(study) == before


@pytest.mark.slow  # over 10 s on 2 cores
def test_a_dare_failure_inside_a_worker_comes_back_as_the_same_error(study: Path, tmp_path: Path) -> None:
    """A policy recorded for a task whose Riccati equation has no solution (as an edited, resealed policy.json can be):
    the error raised in a worker process comes back as itself (exit 3), not as a broken process pool."""
    store = tmp_path / "s"
    shutil.copytree(study, store)
    folder = Store(store).resolve("policy").path
    info = json.loads((folder / "policy.json").read_text())
    info["task"]["Q"] = [0.0, 0.0]
    (folder / "policy.json").write_text(json.dumps(info))
    manifest = json.loads((folder / mf.MANIFEST).read_text())
    entry = next(f for f in manifest["files"] if f["path"] == "policy.json")
    entry.update(sha256=mf.sha256_file(folder / "policy.json"), size=(folder / "policy.json").stat().st_size)
    manifest["seal"] = mf.seal(manifest)
    (folder / mf.MANIFEST).write_text(mf.canonical_json(manifest))
    before = snapshot(store)
    result = CliRunner().invoke(app, ["evaluate", "--policy", folder.name, "--seeds", "2", "--episodes", "1", "--workers", "2",
                                      "--store", str(store)], catch_exceptions=False)
    assert result.exit_code == 3 and "no certified stabilising solution" in result.stderr, result.stderr
    assert snapshot(store) == before


def test_episode_constants_may_differ_from_the_policys(study: Path) -> None:
    out = midle("evaluate", *SMALL_EVAL, "--set", "task.steps=5", "--set", "task.B_0=[0.0, 0.9]", "--store", str(study))
    steps, _, _ = evaluation_files(out)
    assert steps["t"].max() == 4


def test_a_policy_that_fails_to_load_is_exit_4(study: Path, tmp_path: Path) -> None:
    store = tmp_path / "s"
    shutil.copytree(study, store)
    policy = Store(store).resolve("policy", Store(store).ids("policy")[0]).path / "policy.pt"
    policy.write_bytes(b"not a zip")
    result = CliRunner().invoke(app, ["evaluate", *SMALL_EVAL, "--store", str(store)], catch_exceptions=False)
    assert result.exit_code == 4 and "policy.pt" in result.stderr


def test_simulate_with_a_policy_records_its_corrections_and_its_id(study: Path) -> None:
    st = Store(study)
    oracle = next(a for a in (st.find("policy", i) for i in st.ids("policy")) if a.manifest["summary"]["baseline"] == "oracle")
    out = midle("simulate", "--policy", oracle.id[:8], "--episodes", "4", "--store", str(study))
    art = st.resolve("demos", out["artifact"]["id"])
    assert [i["id"] for i in art.manifest["inputs"]] == [oracle.id] and out["policy"] == oracle.id
    data = demos_io.read(art.path)
    assert data.episodes["policy"] == [oracle.id] * 4
    ppo, info = policy_io.read(oracle.path)
    task = LunarLander(steps=8)
    f = {k: torch.as_tensor(np.asarray(v, dtype=np.float64)) for k, v in data.frames.items() if k != "next.done"}
    t = torch.as_tensor(np.asarray(data.frames["frame_index"]))
    for step in range(8):
        rows = t == step
        state = TaskState(f["observation.state"][rows], torch.zeros(4, dtype=torch.int64), f["observation.goal"][rows])
        obs = observation(task, state, f["learner.theta"][rows], f["action"][rows], step).numpy().astype(np.float32)
        a = np.clip(ppo.predict(obs, deterministic=True)[0], -1, 1) * task.action_bound  # the Oracle reads the true theta
        assert np.allclose(f["assist.action"][rows] - f["action"][rows], a.reshape(4, 1), atol=1e-5)
    again = midle("simulate", "--policy", oracle.id, "--episodes", "4", "--store", str(study))
    assert again["up_to_date"]


def test_a_ppo_policy_keeps_its_training_curve(study: Path) -> None:
    out = midle("teach", "--baseline", "oracle", *SMALL_TEACH, "--store", str(study))
    folder = Path(out["artifact"]["path"])
    curve = pd.read_parquet(folder / "curve.parquet")
    info = json.loads((folder / "policy.json").read_text())
    # 512 steps in rollouts of 32 steps x 8 envs: two updates, each of 4 whole 8-step episodes per env
    assert curve["update"].tolist() == [1, 2] and curve.timesteps.tolist() == [256, 512]
    assert np.allclose(curve.return_effort + curve.return_rest, curve.return_mean) and (curve.return_effort <= 0).all()
    # SB3's Monitor kept every one of those 64 episodes' returns: their mean is the mean of the two updates' means
    assert np.isclose(curve.return_mean.mean(), info["training"]["mean_return_last"], atol=1e-5)


def test_the_report_plots_the_evaluated_ppo_policies_training_curves(study: Path) -> None:
    out = midle("evaluate", *SMALL_EVAL, "--store", str(study))
    stats = midle("report", "--evaluation", out["artifact"]["id"], "--store", str(study))
    folder = Store(study).load("report", stats["id"]).path
    figure = [f for f in stats["figures"] if f["file"] == "figures/ppo_curve.png"]
    assert len(figure) == 1 and figure[0]["section"] == "evaluation" and (folder / "figures/ppo_curve.png").stat().st_size > 0
    assert "active-teach (policy " in figure[0]["caption"] and "oracle (policy " in figure[0]["caption"]
    assert "figures/ppo_curve.png" in (folder / "report.md").read_text()
