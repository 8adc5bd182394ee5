"""`midle report` through the CLI: the artifact and its files, inputs and lineage, H1 from a fitted model, bad input."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import jsonschema
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from conftest import run_json, snapshot
from report_data import episode_table as report_data_episodes
from report_data import publish_evaluation, rollout_evaluation, study_demos, table_evaluation
from scipy import stats

from midle_cli.artifacts import Store, model_io
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.schemas import load_schema
from midle_cli.coercion import build_task
from midle_cli.config import ReportConfig
from midle_cli.reporting import sections
from midle_cli.reporting.tables import BASELINES
from midle_cli.stages.report import report_id

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def full(tmp_path_factory) -> dict[str, object]:
    """A store with lunar-lander demos, a model fitted to them and an evaluation."""
    store = tmp_path_factory.mktemp("full") / "store"
    demos = run_json("simulate", "--episodes", "10", "--steps", "10", "--store", str(store))["artifact"]["id"]
    model = run_json("fit", "--epochs", "3", "--store", str(store))["artifact"]["id"]
    steps, info = rollout_evaluation("lunar-lander", seeds=3, episodes=2, steps=10)
    evaluation = publish_evaluation(store, steps, info)
    return {"store": store, "demos": demos, "model": model, "evaluation": evaluation}


def test_evaluation_baselines_match_the_evaluation_schema() -> None:
    assert {k: list(v) for k, v in BASELINES.items()} == load_schema("evaluation")["baselines"]


def test_report_of_all_inputs_writes_every_file_and_a_second_run_is_up_to_date(cli, full) -> None:
    store = full["store"]
    args = ("report", "--store", str(store), "--evaluation", full["evaluation"], "--model", full["model"], "--demos", full["demos"])
    result = cli(*args)
    assert result.exit_code == 0, result.stderr
    assert "midle report" in result.stdout and "H1" in result.stdout and "report.html" in result.stdout
    art = Store(store).load("report")
    out = json.loads((art.path / "stats.json").read_text())
    jsonschema.validate(out, load_schema("report")["stats_json"])
    assert [h["id"] for h in out["hypotheses"]] == ["H1", "H2", "H3", "H4", "H5", "H6", "H7"]
    ids = {k: full[k] for k in ("evaluation", "model", "demos")}
    assert {i["role"]: i["id"] for i in art.manifest["inputs"]} == ids and report_id(ReportConfig(), Store(store), ids) == art.id == out["id"]
    files = {f["file"] for f in out["figures"]}
    assert files == {"figures/teaching.png", "figures/fit_curve.png", "figures/theta_tracks.png"}
    for name in files:
        data = (art.path / name).read_bytes()
        assert data.startswith(PNG) and len(data) > 10_000
    html = (art.path / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 3 and 'src="figures/' not in html and "<script" not in html
    md = (art.path / "report.md").read_text()
    assert all(f"]({name})" in md for name in files) and "| H2 | " in md
    for figure in out["figures"]:
        assert figure["caption"] in md and len(figure["caption"]) > 120
    before = snapshot(store)
    again = cli(*args, "--json")
    assert again.exit_code == 0 and json.loads(again.stdout) == out and snapshot(store) == before
    assert "is up to date" in cli(*args).stdout


def test_h1_and_the_theta_tracks_agree_with_the_models_own_files(full) -> None:
    out = run_json("report", "--store", str(full["store"]), "--model", full["model"], "--format", "json")
    folder = full["store"] / "model" / full["model"]
    val = pq.read_table(folder / "validation.parquet").to_pandas()
    one = stats.ttest_rel(val["theta_error"], val["theta_error_reference"], alternative="less")
    h1 = out["hypotheses"][0]
    assert h1["statistic"] == pytest.approx(one.statistic, rel=1e-9) and h1["p_value"] == pytest.approx(one.pvalue, rel=1e-9)
    assert h1["n"] == len(val) and out["fit"]["validation_episodes"] == len(val)
    curve = pq.read_table(folder / "curve.parquet").to_pandas().set_index("epoch")
    best = json.loads((folder / "model.json").read_text())["best_epoch"]
    gain = next(c for c in h1["checks"] if c["name"].startswith("val_loglik"))
    assert gain["value"] == pytest.approx(curve.at[best, "val_loglik"] - curve.at[0, "val_loglik"], rel=1e-9)
    expected = "supported" if one.pvalue < 0.01 and all(c["passed"] for c in h1["checks"][1:]) else "not supported"
    assert h1["verdict"] == expected
    # the report's predictions of theta_t are the model's: per validation episode, the same mean |theta^ - theta|
    model, meta = model_io.read(folder)
    data = demos_io.read(full["store"] / "demos" / full["demos"])
    task = build_task(meta["task"]["name"], {k: v for k, v in meta["task"].items() if k not in ("name", "n", "m")})
    chosen = [list(data.episodes["episode_index"]).index(e) for e in val["episode_index"]]
    true, guess = sections.predict_tracks(data, chosen, model, task)
    errors = [np.abs(g - t).mean() for t, g in zip(true, guess)]
    assert np.allclose(errors, val["theta_error"], rtol=1e-6)


def test_no_input_reports_the_latest_of_each_kind_and_an_empty_store_is_a_usage_error(cli, full, tmp_path: Path) -> None:
    out = run_json("report", "--store", str(full["store"]), "--format", "json")
    assert out["inputs"] == {k: full[k] for k in ("evaluation", "model", "demos")}
    empty = cli("report", "--store", str(tmp_path / "nothing"))
    assert empty.exit_code == 2 and empty.stderr.startswith("midle: error: nothing to report: store")
    assert "fix: run `midle simulate`" in empty.stderr and "Traceback" not in empty.stderr


@pytest.mark.parametrize(("formats", "present", "absent"), [
    ("md", {"report.md", "stats.json", "figures/teaching.png"}, {"report.html"}),
    ("json", {"stats.json"}, {"report.md", "report.html", "figures"}),
    ("html,json", {"report.html", "stats.json"}, {"report.md"}),
])
def test_format_selects_the_documents(full, formats: str, present: set, absent: set) -> None:
    out = run_json("report", "--store", str(full["store"]), "--evaluation", full["evaluation"], "--format", formats)
    folder = full["store"] / "report" / out["id"]
    assert all((folder / p).exists() for p in present) and not any((folder / a).exists() for a in absent)
    assert bool(out["figures"]) == (formats != "json")


@pytest.mark.parametrize(("args", "code", "message"), [
    (("--format", "pdf"), 2, r"report.formats must be a non-empty list of md, html, json, got \['pdf'\]; fix: --format md,html,json"),
    (("--format", ","), 2, r"report.formats must be a non-empty list"),
    (("--set", "report.episodes=0"), 2, r"report.episodes must be >= 1, got 0"),
    (("--evaluation", "ffff"), 4, r"no evaluation artifact matches 'ffff' in store .*; fix: `midle ls --kind evaluation` lists them"),
    (("--model", "latest"), 4, r"no model artifact in store"),
])
def test_bad_options_and_refs_are_one_line_errors(cli, full, args: tuple, code: int, message: str) -> None:
    store = full["store"] if "--model" not in args else full["store"].parent / "other"
    result = cli("report", "--store", str(store), *args)
    assert result.exit_code == code and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert re.search(message, result.stderr), result.stderr


def test_a_tampered_or_empty_evaluation_is_refused(cli, store: Path) -> None:
    steps, info = table_evaluation({"active-teach": 1.0, "passive-learn": 2.0}, seeds=2)
    eid = publish_evaluation(store, steps, info)
    target = store / "evaluation" / eid / "steps.parquet"
    target.write_bytes(target.read_bytes()[:-20])
    result = cli("report", "--store", str(store), "--evaluation", eid)
    assert result.exit_code == 4 and f"{target} does not match its hash in the manifest" in result.stderr
    folder = _empty_evaluation(store, info)
    result = cli("report", "--store", str(store), "--evaluation", folder)
    assert result.exit_code == 3 and "has 0 step rows and 0 episode rows: nothing to report" in result.stderr
    assert not (store / "report").exists() or not Store(store).ids("report")


def _empty_evaluation(store: Path, info: dict) -> str:
    schema = load_schema("evaluation")
    types = {"string": pa.string(), "int64": pa.int64(), "float64": pa.float64(), "list<float64>": pa.list_(pa.float64())}
    st = Store(store)
    with st.writer("evaluation", "0" * 16) as folder:
        for key, spec in (("steps", "step_columns"), ("episodes", "episode_columns")):
            pq.write_table(pa.table({c["name"]: pa.array([], types[c["dtype"]]) for c in schema[spec]}), folder / f"{key}.parquet")
        (folder / "info.json").write_text(json.dumps(info))
        st.publish(folder, kind="evaluation", id="0" * 16, stage="evaluate", config={}, inputs=[])
    return "0" * 16


def test_a_corrupted_figure_folder_is_exit_4_until_forced(cli, full) -> None:
    store = full["store"]
    args = ("report", "--store", str(store), "--evaluation", full["evaluation"], "--format", "md")
    out = run_json(*args)
    folder = store / "report" / out["id"]
    (folder / "figures" / "teaching.png").write_bytes(b"not a picture")
    result = cli(*args)
    assert result.exit_code == 4 and f"{folder / 'figures' / 'teaching.png'} does not match its hash" in result.stderr
    assert "re-run with --force to rebuild it" in result.stderr
    shutil.rmtree(folder / "figures")
    assert cli(*args).exit_code == 4 and cli("verify", out["id"], "--store", str(store)).exit_code == 4
    assert run_json(*args, "--force")["id"] == out["id"]
    assert (folder / "figures" / "teaching.png").read_bytes().startswith(PNG)
    assert cli("verify", out["id"], "--store", str(store)).exit_code == 0


def test_a_failure_while_writing_publishes_nothing(cli, store: Path, monkeypatch) -> None:
    steps, info = table_evaluation({"active-teach": 1.0, "passive-learn": 2.0}, seeds=2)
    eid = publish_evaluation(store, steps, info)

    def broken(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("midle_cli.reporting.render.html_page", broken)
    result = cli("report", "--store", str(store), "--evaluation", eid)
    assert result.exit_code == 130 and "nothing was published" in result.stderr
    assert Store(store).ids("report") == [] and not any((store / ".tmp").iterdir())


def test_arm_evaluation_draws_trajectories_and_says_when_the_strip_cannot_be_rendered(store: Path, monkeypatch) -> None:
    steps, info = rollout_evaluation("robot-arm", seeds=2, episodes=1, steps=16, baselines=("active-teach", "passive-learn", "random"))
    eid = publish_evaluation(store, steps, info)
    monkeypatch.setenv("MUJOCO_GL", "nonsense")
    out = run_json("report", "--store", str(store), "--evaluation", eid, "--format", "md")
    assert {f["file"] for f in out["figures"]} == {"figures/teaching.png", "figures/trajectories.png"}
    strip = [n for n in out["notes"] if n.startswith("The arm frame strip was not rendered")]
    assert len(strip) == 1 and "MUJOCO_GL='nonsense' is not an offscreen backend" in strip[0]
    caption = next(f["caption"] for f in out["figures"] if f["file"] == "figures/trajectories.png")
    assert "x-y plane" in caption and "dashed: the goal path (the diamond of goals" in caption and "coloured by time" in caption
    assert out["evaluation"]["missing_baselines"] == ["oracle"] and out["hypotheses"][1]["verdict"] == "not testable"


def test_demos_without_true_theta_make_h1_not_testable(store: Path) -> None:
    demos, _ = study_demos(store, effect=1.0, participants=2, steps=6)
    model = run_json("fit", "--store", str(store), "--demos", demos, "--epochs", "1")["artifact"]["id"]
    out = run_json("report", "--store", str(store), "--model", model, "--demos", demos)
    h1 = out["hypotheses"][0]
    assert h1["verdict"] == "not testable" and "without the true theta" in h1["reason"]
    assert out["demos"]["ground_truth"] is False and len(out["participants"]["episodes"]) == out["demos"]["episodes"]
    assert {"figures/fit_curve.png", "figures/participants_theta.png"} <= {f["file"] for f in out["figures"]}
    assert [h["verdict"] for h in out["hypotheses"][1:5]] == ["not testable"] * 4


@pytest.mark.slow  # over 10 s on 2 cores
def test_an_ensembles_members_disagreement_is_in_the_participants_figure_and_matches_predict(store: Path) -> None:
    from midle_cli.model import pad_episodes

    demos, _ = study_demos(store, effect=1.0, participants=2, steps=6)
    s = ("--store", str(store))
    model = run_json("fit", *s, "--demos", demos, "--epochs", "1", "--ensemble", "2", "--set", "fit.response_episodes=0")["artifact"]
    out = run_json("report", *s, "--model", model["id"], "--demos", demos)
    people = out["participants"]
    predicted = run_json("predict", *s, "--model", model["id"], "--demos", demos)
    frames = pq.read_table(Path(predicted["artifact"]["path"]) / "predictions.parquet").to_pandas()
    by_predict = np.stack(frames["theta_hat_std"].to_numpy()).mean(0)
    # the members' std by hand: each member's forward pass, population std across the two
    net, _ = model_io.read(Path(model["path"]))
    data = demos_io.read(store / "demos" / demos)
    names = {"x": "observation.state", "u_h": "action", "x_next": "observation.next_state", "goal": "observation.goal"}
    seq = pad_episodes({k: data.frames[c] for k, c in names.items()}, [int(k) for k in data.episodes["length"]])
    with torch.no_grad():
        steps = net.features(seq.x, seq.u_h, seq.x_next, seq.goal)
        each = [net.member(k)(steps)[:, :-1][seq.mask].numpy() for k in range(2)]
    by_hand = np.abs(each[0] - each[1]).mean(0) / 2  # the population std of two values is half their distance
    assert people["ensemble"] == 2 and np.allclose(people["theta_hat_std_mean"], by_hand, rtol=1e-6)
    assert np.allclose(by_predict, by_hand, rtol=1e-4) and max(by_hand) > 0
    caption = next(f["caption"] for f in out["figures"] if f["file"] == "figures/participants_theta.png")
    assert "Hatched: ±1 std of the 2 ensemble members' θ^_t around the mean" in caption
    single = run_json("report", *s, "--model", run_json("fit", *s, "--demos", demos, "--epochs", "1")["artifact"]["id"], "--demos", demos)
    assert single["participants"]["ensemble"] == 1 and single["participants"]["theta_hat_std_mean"] is None


@pytest.mark.slow
def test_arm_evaluation_embeds_a_rendered_strip_where_a_gl_backend_works(store: Path) -> None:
    steps, info = rollout_evaluation("robot-arm", seeds=2, episodes=1, steps=16, baselines=("active-teach", "passive-learn"))
    out = run_json("report", "--store", str(store), "--evaluation", publish_evaluation(store, steps, info), "--format", "html")
    failed = [n for n in out["notes"] if n.startswith("The arm frame strip was not rendered")]
    if failed:
        pytest.skip(failed[0])
    strip = store / "report" / out["id"] / "figures" / "arm_strip.png"
    assert strip.read_bytes().startswith(PNG) and "figures/arm_strip.png" in {f["file"] for f in out["figures"]}
    assert (store / "report" / out["id"] / "report.html").read_text().count("data:image/png;base64,") == 3


def test_planning_times_are_the_mean_of_each_evaluations_measured_times_and_stay_out_of_the_report(tmp_path: Path) -> None:
    from midle_cli.artifacts.store import Artifact
    from midle_cli.reporting.tables import EvaluationTables
    from midle_cli.stages.report import planning_lines, planning_times

    planned = Artifact("evaluation", "e1", tmp_path, {"measured": {"plan_ms": {"oracle": [2.0, 4.0, 9.0], "active-teach": [1.0, 2.0]}}})
    plain = Artifact("evaluation", "e2", tmp_path, {})
    assert planning_times([planned, plain]) == {"e1": {"active-teach": 1.5, "oracle": 5.0}}
    report = Artifact("report", "r1", tmp_path, {"measured": {"plan_ms": planning_times([planned, plain])}})
    assert planning_lines(report) == ["planning time per episode-step in evaluation e1 (mean over the steps, measured while "
                                      "evaluating; not part of the report's files): active-teach 1.50 ms, oracle 5.00 ms"]
    assert planning_lines(Artifact("report", "r2", tmp_path, {})) == []
    steps, info = table_evaluation({"oracle": 1.0, "passive-learn": 2.0}, seeds=2)
    ev = EvaluationTables("e1", steps, report_data_episodes(steps), info)
    assert not [n for n in sections.evaluation(ev, ReportConfig(), tmp_path, draw=False).notes if "planning" in n]
