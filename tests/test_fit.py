"""`midle fit` through the CLI: the model artifact, lineage, scoring and bad input."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from conftest import invoke, run_json, snapshot

from midle_cli.artifacts import Store, model_io, predictions_io
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.manifest import content_digest
from midle_cli.model import score
from midle_cli.stages.common import model_task, to_sequences
from midle_cli.tasks import TaskState


@pytest.fixture(scope="module")
def fitted(tmp_path_factory) -> Path:
    store = tmp_path_factory.mktemp("fit") / "store"
    run_json("simulate", "--episodes", "12", "--steps", "8", "--store", str(store))
    run_json("fit", "--epochs", "3", "--store", str(store))
    return store


def test_model_artifact_files_curve_and_reload(fitted: Path) -> None:
    art = Store(fitted).resolve("model")
    curve = pq.read_table(art.path / "curve.parquet").to_pandas()
    assert list(curve.columns) == ["epoch", "train_loglik", "val_loglik", "theta_error", "theta_error_reference"]
    assert list(curve.epoch) == [0, 1, 2, 3] and curve.notna().all().all()
    model, meta = model_io.read(art.path)
    assert meta["task"]["name"] == "lunar-lander" and meta["theta_names"] == ["B_omega"]
    val = model_io.read_validation(art.path)
    assert len(val["episode_index"]) == len(meta["episodes"]["validation"]) >= 1
    assert not set(meta["episodes"]["train"]) & set(meta["episodes"]["validation"])
    assert art.manifest["summary"]["best_epoch"] == int(curve.val_loglik.idxmax())
    again = run_json("fit", "--epochs", "3", "--store", str(fitted))
    assert again["up_to_date"]


def test_same_seed_same_weights(fitted: Path, tmp_path: Path) -> None:
    store = tmp_path / "s"
    shutil.copytree(fitted, store)
    first = Store(fitted).resolve("model")
    out = run_json("fit", "--epochs", "3", "--store", str(store), "--force")
    assert out["artifact"]["id"] == first.id
    assert (Path(out["artifact"]["path"]) / "weights.pt").read_bytes() == (first.path / "weights.pt").read_bytes()


def test_init_from_records_the_parent_and_episode_selection_filters(fitted: Path, tmp_path: Path) -> None:
    store = tmp_path / "s"
    shutil.copytree(fitted, store)
    parent_art = Store(store).resolve("model")
    parent = parent_art.id
    out = run_json("fit", "--epochs", "1", "--init-from", "latest", "--episodes-where", "learner=prediction-error",
                "--episodes-where", "seed=0", "--set", "fit.val_fraction=0.5", "--store", str(store))
    child = Store(store).resolve("model", out["artifact"]["id"])
    assert {"kind": "model", "id": parent, "role": "init", "digest": content_digest(parent_art.manifest)} in child.manifest["inputs"]
    assert child.manifest["config"]["fit"]["episodes_where"] == ["learner=prediction-error", "seed=0"]
    bad = invoke("fit", "--episodes-where", "participant=nobody", "--store", str(store))
    assert bad.exit_code == 3 and "no episode matches participant=nobody" in bad.stderr


def test_score_only_flags_episodes_from_another_distribution(tmp_path: Path) -> None:
    store = tmp_path / "s"
    s = ("--store", str(store), "--set", "simulate.robot=noise", "--set", "task.demo_theta0_spread=0")  # one narrow demo distribution
    run_json("simulate", "--episodes", "40", "--steps", "8", *s)
    model = run_json("fit", "--epochs", "3", "--set", "fit.val_fraction=0.5", "--store", str(store))["artifact"]["id"]
    same = run_json("simulate", "--episodes", "20", "--steps", "8", "--seed", "7", *s)["artifact"]["id"]
    other = run_json("simulate", "--episodes", "6", "--steps", "8", "--set", "task.beta=5", "--set", "task.B_0=[0.0,0.3]", *s)["artifact"]["id"]
    s = ("--store", str(store))
    in_dist = run_json("fit", "--score-only", "--model", model, "--demos", same, *s)
    out_dist = run_json("fit", "--score-only", "--model", model, "--demos", other, *s)
    assert out_dist["flagged"] == 6, "a much noisier human with another prior scores below the validation quantile"
    assert in_dist["flagged"] <= 4 and in_dist["quantile"] == 0.05
    assert np.isclose(in_dist["threshold"], out_dist["threshold"])


BAD = [
    (["--task", "robot-arm"], 3, "were recorded for task lunar-lander, not robot-arm"),
    (["--epochs", "0"], 2, "fit.epochs must be >= 1, got 0"),
    (["--task", "junk"], 2, "unknown task 'junk'; valid tasks: lunar-lander, robot-arm"),
    (["--device", "tpu"], 2, "fit.device must be cpu or cuda"),
    (["--init-from", "ffffffff"], 4, "no model artifact matches 'ffffffff'"),
    (["--demos", "ffffffff"], 4, "no demos artifact matches 'ffffffff'"),
    (["--set", "fit.lr=1e6", "--set", "fit.arch=transformer"], 3, "training diverged"),  # the rule's bounded z stays finite
    (["--set", "fit.arch=lstm"], 2,
     "fit.arch must be one of auto, transformer, rule, gradient, gradient-step, bayes-step, adaptive, got 'lstm'; "
     "fix: --set fit.arch=transformer"),
    (["--set", "fit.response_robot=wobbly"], 2, "fit.response_robot one of auto, structured, noise, switching, got 50 and 'wobbly'"),
    (["--set", "fit.response_episodes=-1"], 2, "fit.response_episodes must be >= 0"),
    (["--set", "fit.confidence_floor=0"], 2, "fit.confidence_floor must be in (0, 1), got 0.0; fix: --set fit.confidence_floor=0.01"),
    (["--init-from", "latest", "--set", "fit.confidence=true"], 2,
     "the model has no confidence head, fit.confidence is true (floor 0.01); fix: --set fit.confidence=false"),
]


@pytest.mark.parametrize("args, code, message", BAD)
def test_bad_input_is_one_line_with_exit_code_and_no_model_published(fitted: Path, tmp_path: Path, args, code, message) -> None:
    store = tmp_path / "s"
    shutil.copytree(fitted, store)
    before = snapshot(store)
    result = invoke("fit", "--epochs", "2", *args, "--store", str(store))
    assert result.exit_code == code, result.stderr
    assert message in result.stderr and "Traceback" not in result.stderr
    assert snapshot(store) == before


def test_init_from_an_artifact_of_another_kind(fitted: Path) -> None:
    demos = Store(fitted).resolve("demos").id
    result = invoke("fit", "--init-from", demos[:8], "--store", str(fitted))
    assert result.exit_code == 4 and "is a demos artifact; fix: give a model artifact" in result.stderr


def test_demos_without_the_needed_columns_or_with_nan(fitted: Path, tmp_path: Path) -> None:
    store = tmp_path / "s"
    shutil.copytree(fitted, store)
    art = Store(store).resolve("demos")
    data = demos_io.read(art.path)
    frames = dict(data.frames)
    frames["action"] = frames["action"].copy()
    frames["action"][5, 0] = np.nan
    with Store(store).writer("demos", "0" * 16) as folder:
        with pytest.raises(Exception, match="frame column 'action' has NaN/inf values"):
            demos_io.write(folder, data._replace(frames=frames))
    with Store(store).writer("demos", "1" * 16) as folder:
        del frames["action"]
        with pytest.raises(Exception, match="frame column 'action' is missing"):
            demos_io.write(folder, data._replace(frames=frames))


def test_off_a_terminal_fit_writes_one_progress_line_per_epoch_with_its_log_likelihood(tmp_path: Path) -> None:
    store = tmp_path / "store"
    run_json("simulate", "--episodes", "6", "--steps", "5", "--store", str(store))
    result = invoke("fit", "--epochs", "2", "--store", str(store))
    assert result.exit_code == 0, result.stderr
    lines = result.stderr.strip().splitlines()
    curve = pq.read_table(Store(store).resolve("model").path / "curve.parquet").to_pandas()
    assert [line.split(" (")[0] for line in lines] == [
        f"fit: epoch {e} train {curve.train_loglik[e]:.3f} val {curve.val_loglik[e]:.3f} theta err {curve.theta_error[e]:.3f}"
        for e in range(3)]
    assert re.search(r"\(1/2, elapsed \d+s, ETA \d+s\)$", lines[1]), lines


def test_predict_matches_the_models_own_forward_pass(fitted: Path) -> None:
    out = run_json("predict", "--store", str(fitted))
    st = Store(fitted)
    pred = predictions_io.read(st.resolve("predictions").path).frames.to_pydict()
    net, meta = model_io.read(st.resolve("model").path)
    task = model_task(meta)
    data = demos_io.read(st.resolve("demos").path)
    assert out["frames"] == data.num_frames == len(pred["loglik"]) and pred["frame_index"][:8] == list(range(8))
    E, T = data.num_episodes, 8
    col = lambda c: torch.as_tensor(np.asarray(data.frames[c], dtype=np.float64)).reshape(E, T, -1)  # noqa: E731
    x, u_h, x_next, goal = col("observation.state"), col("action"), col("observation.next_state"), col("observation.goal")
    with torch.no_grad():
        theta = net(net.features(x, u_h, x_next, goal))[:, :-1]  # theta^_0 .. theta^_{T-1}, each from the steps before it
    assert np.allclose(np.asarray(pred["theta_hat"]), theta.reshape(E * T, -1).numpy(), atol=1e-6)
    state = TaskState(x.reshape(E * T, -1), torch.zeros(E * T, dtype=torch.int64), goal.reshape(E * T, -1))
    loglik = task.log_likelihood(theta.reshape(E * T, -1), state, u_h.reshape(E * T, -1))
    assert np.allclose(pred["loglik"], loglik.numpy(), atol=1e-6)
    assert np.allclose(np.asarray(pred["theta"]), np.asarray(data.frames["learner.theta"]), atol=1e-6)
    assert set(pred["participant"]) == set(data.episodes["participant"])
    again = run_json("predict", "--store", str(fitted))
    assert again["up_to_date"] and again["artifact"]["id"] == out["artifact"]["id"]


def test_predict_on_demos_of_another_task_is_exit_3_and_writes_nothing(fitted: Path, tmp_path: Path) -> None:
    store = tmp_path / "s"
    shutil.copytree(fitted, store)
    arm = run_json("simulate", "--task", "robot-arm", "--episodes", "2", "--steps", "4", "--store", str(store))["artifact"]["id"]
    before = Store(store).ids("predictions")
    result = invoke("predict", "--demos", arm, "--store", str(store))
    assert result.exit_code == 3 and len(result.stderr.strip().splitlines()) == 1
    assert re.search(r"demos \w+ are robot-arm, model \w+ was fitted to lunar-lander; fix: ", result.stderr)
    assert Store(store).ids("predictions") == before


def test_model_json_holds_the_response_to_another_robot(fitted: Path) -> None:
    art = Store(fitted).resolve("model")
    response = model_io.read_meta(art.path)["response"]
    assert response["robot"] == "switching" and response["demos_robot"] == "structured" and response["episodes"] == 50
    assert set(response["slope"]) == set(response["correlation"]) == {"B_omega"}
    assert -1.0 <= response["correlation"]["B_omega"] <= 1.0
    assert art.manifest["summary"]["response_correlation_min"] == round(response["correlation"]["B_omega"], 6)


def test_no_response_episodes_means_no_response_in_model_json(fitted: Path, tmp_path: Path) -> None:
    store = tmp_path / "s"
    shutil.copytree(fitted, store)
    out = run_json("fit", "--epochs", "1", "--set", "fit.response_episodes=0", "--store", str(store))
    assert model_io.read_meta(Path(out["artifact"]["path"]))["response"] is None and "response_slope_min" not in out


def test_predict_reads_ingested_demos_without_ground_truth(tmp_path: Path) -> None:
    examples = Path(__file__).resolve().parents[1] / "data" / "examples" / "csv"
    s = ("--store", str(tmp_path / "s"))
    run_json("ingest", str(examples / "arm_study.csv"), "--task", "robot-arm", "--set", f"ingest.mapping={examples / 'mapping.toml'}",
          "--set", "ingest.fps=5", *s)
    run_json("fit", "--epochs", "1", *s)
    out = run_json("predict", *s)
    frames = predictions_io.read(Path(out["artifact"]["path"])).frames
    assert "theta" not in frames.column_names and out["theta_error"] is None and frames.num_rows == out["frames"]
    assert set(frames.column("participant").to_pylist()) == {"P01", "P02"}
    assert all(len(v) == 4 for v in frames.column("theta_hat").to_pylist())


def test_predict_flags_the_episodes_a_constant_theta_fits_better(fitted: Path, tmp_path: Path) -> None:
    store = tmp_path / "s"
    shutil.copytree(fitted, store)
    # humans who never learn and all start at the task's theta_0: the constant theta_0 is their truth
    still = run_json("simulate", "--episodes", "6", "--steps", "8", "--seed", "9", "--learner", "threshold", "--set", "learner.epsilon=1e9",
                  "--set", "task.demo_theta0_spread=0", "--store", str(store))["artifact"]["id"]
    out = run_json("predict", "--demos", still, "--store", str(store))
    info = json.loads((Path(out["artifact"]["path"]) / "info.json").read_text())
    frames = predictions_io.read(Path(out["artifact"]["path"])).frames.to_pandas()
    task = model_task(model_io.read(Store(store).resolve("model").path)[1])
    assert info["constant_theta_is"] == "theta_0" and info["constant_theta"] == list(task.theta_0)
    data = demos_io.read(Path(Store(store).resolve("demos").path))
    x, g, u = (torch.as_tensor(np.asarray(data.frames[c], dtype=np.float64)) for c in ("observation.state", "observation.goal", "action"))
    theta0 = torch.tensor(task.theta_0, dtype=torch.float64).expand(len(x), -1)
    constant = task.log_likelihood(theta0, TaskState(x, torch.zeros(len(x), dtype=torch.int64), g), u).numpy()
    expect = [e for e in range(6) if frames.loglik[frames.episode_index == e].mean() < constant[8 * e : 8 * e + 8].mean()]
    assert info["worse_than_constant"] == expect and len(expect) >= 1 and out["worse_than_constant"] == len(expect)


def test_fit_pools_several_demos_of_one_task_and_refuses_another_task(fitted: Path, tmp_path: Path) -> None:
    store = tmp_path / "s"
    shutil.copytree(fitted, store)
    first = Store(store).resolve("demos").id
    second = run_json("simulate", "--episodes", "5", "--steps", "8", "--seed", "3", "--store", str(store))["artifact"]["id"]
    out = run_json("fit", "--epochs", "1", "--demos", first, "--demos", second, "--store", str(store))
    art = Store(store).resolve("model", out["artifact"]["id"])
    assert [(i["role"], i["id"]) for i in art.manifest["inputs"]] == [("demos", first), ("demos", second)]
    meta = model_io.read_meta(art.path)
    episodes = sorted(meta["episodes"]["train"] + meta["episodes"]["validation"])
    assert episodes == list(range(12 + 5))  # the second demos' episodes numbered on after the first's 12
    arm = run_json("simulate", "--task", "robot-arm", "--episodes", "2", "--steps", "4", "--store", str(store))["artifact"]["id"]
    before = Store(store).ids("model")
    bad = invoke("fit", "--epochs", "1", "--demos", first, "--demos", arm, "--store", str(store))
    assert bad.exit_code == 3 and len(bad.stderr.strip().splitlines()) == 1
    assert f"demos {arm} (robot-arm, 5 fps) cannot be pooled with demos {first} (lunar-lander, 5 fps)" in bad.stderr
    assert Store(store).ids("model") == before


def test_the_confidence_head_is_off_by_default_with_the_ids_and_files_of_before_and_on_is_read_back(fitted: Path, tmp_path: Path) -> None:
    store = tmp_path / "s"
    shutil.copytree(fitted, store)
    plain = Store(store).resolve("model")
    again = run_json("fit", "--epochs", "3", "--set", "fit.confidence=false", "--set", "fit.confidence_floor=0.5", "--store", str(store))
    assert again["up_to_date"] and again["artifact"]["id"] == plain.id  # the floor of an absent head changes nothing
    assert "confidence" not in json.loads((plain.path / "model.json").read_text())["model_config"]
    out = run_json("fit", "--epochs", "3", "--set", "fit.confidence=true", "--set", "fit.confidence_floor=0.2", "--store", str(store))
    assert out["artifact"]["id"] != plain.id
    model, meta = model_io.read(Path(out["artifact"]["path"]))
    assert meta["model_config"]["confidence"] == 0.2 and model.cfg.outputs == model.cfg.d + 1
    task = model_task(meta)
    data = demos_io.read(Store(store).resolve("demos").path)
    seq = to_sequences(data, list(range(data.num_episodes)), task, "demos")
    with torch.no_grad():
        s = score(model, task, seq)
    assert s.scale is not None and (s.scale[seq.mask] >= 0.2).all() and (s.scale[seq.mask] <= 1.0).all()
    val = model_io.read_validation(Path(out["artifact"]["path"]))
    per_episode = (s.loglik.sum(1) / seq.mask.sum(1)).tolist()
    episodes = list(data.episodes["episode_index"])
    expected = [per_episode[episodes.index(e)] for e in meta["episodes"]["validation"]]
    assert np.allclose(val["loglik_per_step"], expected, rtol=1e-9)  # the published scores use beta_hat_t
    bad = invoke("fit", "--epochs", "1", "--init-from", out["artifact"]["id"], "--store", str(store))
    assert bad.exit_code == 2 and "the model has a confidence head with floor 0.2, fit.confidence is false" in bad.stderr
    pred = run_json("predict", "--model", out["artifact"]["id"], "--store", str(store))
    frames = pq.read_table(Path(pred["artifact"]["path"]) / "predictions.parquet").to_pandas()
    assert np.allclose(frames["beta_hat"], task.beta * s.scale[seq.mask].numpy(), rtol=1e-12)
    assert np.allclose(frames["loglik"], s.loglik[seq.mask].numpy(), rtol=1e-9)
    plain_pred = run_json("predict", "--model", plain.id, "--store", str(store))
    assert "beta_hat" not in pq.read_table(Path(plain_pred["artifact"]["path"]) / "predictions.parquet").column_names
