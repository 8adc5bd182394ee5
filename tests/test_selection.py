"""`fit.arch = auto`: candidates fitted, scored on held-out people as the robot reads theta^, the best one published."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from conftest import invoke, run_json
from test_forms import demos

from midle_cli.artifacts import Store, model_io
from midle_cli.model import FORMS, ModelConfig, build_model
from midle_cli.model.selection import CANDIDATES, choose, heldout_score, selection_block
from midle_cli.model.trust import negative_gains
from midle_cli.tasks import TASKS, TaskState


def test_the_best_score_wins_and_a_tie_goes_to_the_earlier_candidate() -> None:
    assert choose([1.0, 2.0, 1.5]) == 1
    assert choose([2.0, 2.0 + 1e-12, 1.0]) == 0  # within TIE: the candidates' order decides
    assert choose([2.0, 2.0 + 1e-6, 1.0]) == 1
    assert choose([math.nan, -math.inf, -5.0]) == 2  # a diverged candidate never wins over a finite one
    assert choose([2.0 + 1e-12, 2.0, 1.0]) == 0 and choose([1.0, 2.0, 2.0 - 1e-12]) == 1  # the order decides a tie, not the value
    assert choose([-1.0, -1.0, -1.0]) == 0 and choose([math.nan, math.nan]) == 0  # all tied, all diverged: the first


def test_the_reason_names_the_winner_its_score_and_its_margin() -> None:
    rows = [{"form": "transformer", "heldout_loglik": 1.0, "read_by": "f_phi's start"},
            {"form": "gradient-step", "heldout_loglik": 1.25, "read_by": "command filter"},
            {"form": "adaptive", "left_out": "takes no confidence head"}]
    block = selection_block(rows, 1)
    assert block["chosen"] == "gradient-step" and block["candidates"] == rows
    assert block["reason"] == ("gradient-step: the highest held-out log-likelihood per command (1.25, read by command filter), "
                               "0.25 above the next candidate")


def test_the_held_out_score_reads_theta_as_f_phi_does_without_a_filter() -> None:
    task = TASKS["lunar-lander"]().replace(steps=7)
    layout = task.layout
    torch.manual_seed(0)
    model = build_model(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, d_model=16, n_heads=2, n_layers=1,
                                    d_ff=16, encoder_hidden=16, arch="transformer"), task)
    seq = demos(task)
    model.set_feature_scale(seq)
    with torch.no_grad():
        theta = model(model.features(seq.x, seq.u_h, seq.x_next, seq.goal))[:, :-1]  # theta_t from the steps before t
        m = seq.mask
        state = TaskState(seq.x[m], torch.zeros(int(m.sum()), dtype=torch.int64), seq.goal[m])
        by_hand = float(task.log_likelihood(theta[m], state, seq.u_h[m]).mean())
    scored = heldout_score(model, task, seq, None)
    assert scored.read_by == "f_phi's start"
    assert scored.loglik == pytest.approx(by_hand, rel=1e-6)


def test_a_gain_against_the_evidence_is_named_and_a_tiny_one_is_not() -> None:
    task = TASKS["lunar-lander"]()
    layout = task.layout
    model = build_model(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, arch="gradient-step"), task)
    with torch.no_grad():
        model.gain.copy_(torch.tensor([-0.2]))
    assert negative_gains(model, layout.names) == ["B_omega (gain -0.2)"]
    arm = TASKS["robot-arm"]()
    two = build_model(ModelConfig(arm.n, arm.m, arm.layout.low, arm.layout.high, arm.layout.simplex, arch="gradient-step"), arm)
    with torch.no_grad():
        two.gain.copy_(torch.tensor([0.3, -0.001, 0.1, 0.2]))  # a step 1/300 of the other entry's: no step, whatever its sign
    assert negative_gains(two, arm.layout.names) == []
    with torch.no_grad():
        two.gain.copy_(torch.tensor([0.3, -0.05, 0.1, 0.2]))
    assert negative_gains(two, arm.layout.names) == [f"{arm.layout.names[1]} (gain -0.05)"]


def test_the_adaptive_forms_rate_never_runs_against_the_evidence() -> None:
    task = TASKS["lunar-lander"]()
    layout = task.layout
    model = build_model(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, arch="adaptive"), task)
    with torch.no_grad():
        model.rate.fill_(-30.0)
    assert bool((model.gains() > 0).all()) and negative_gains(model, layout.names) == []


@pytest.fixture(scope="module")
def auto_store(tmp_path_factory) -> Path:
    store = tmp_path_factory.mktemp("auto") / "store"
    run_json("simulate", "--episodes", "10", "--steps", "8", "--store", str(store))
    run_json("fit", "--epochs", "2", "--set", "fit.arch=auto", "--set", "fit.response_episodes=0", "--store", str(store))
    return store


def fixture_fit(store: Path):  # type: ignore[no-untyped-def]
    """The fixture's own auto fit (default candidates, no parent): other tests add models to the store in any order."""
    return next(a for a in Store(store).artifacts("model") if not any(i["role"] == "init" for i in a.manifest["inputs"])
                and json.loads((a.path / "model.json").read_text()).get("selection", {}).get("chosen")
                and [r["form"] for r in json.loads((a.path / "model.json").read_text())["selection"]["candidates"]] == list(CANDIDATES))


def test_auto_publishes_the_chosen_form_with_every_candidates_row(auto_store: Path) -> None:
    art = fixture_fit(auto_store)
    model, meta = model_io.read(art.path)
    block = meta["selection"]
    assert [r["form"] for r in block["candidates"]] == list(CANDIDATES)
    assert model.cfg.arch == block["chosen"] == art.manifest["summary"]["form"]
    for row in block["candidates"]:
        assert row["start"] == ("episode" if FORMS[row["form"]].recurrent else "shared")
        assert row["read_by"] == ("command filter" if FORMS[row["form"]].filterable else "f_phi's start")
        assert math.isfinite(row["heldout_loglik"]) and row["theta_error"] >= 0
    best = max(block["candidates"], key=lambda r: r["heldout_loglik"])
    assert block["chosen"] == best["form"]
    assert art.manifest["config"]["fit"]["arch"] == "auto"
    assert set(art.manifest["measured"]["fit_seconds"]) == set(CANDIDATES)  # wall times beside the files, not in model.json
    assert all(s >= 0 for s in art.manifest["measured"]["fit_seconds"].values())


def test_an_auto_models_id_follows_its_candidates_and_not_when_a_form_is_given(auto_store: Path) -> None:
    from midle_cli.settings import Layers
    from midle_cli.stages import fit

    store = Store(auto_store)

    def model_id(*sets: str) -> str:
        resolved, art = fit.resolve_settings(store, Layers({"fit.epochs": 2}, ("fit.response_episodes=0", *sets), env={}), None)
        return fit.model_id(resolved, store, art.id)

    first = fixture_fit(auto_store).id
    assert model_id("fit.arch=auto") == first  # the fixture's model: found up to date, not fitted again
    assert model_id("fit.arch=auto", 'fit.candidates=["gradient-step", "transformer"]') != first
    for setting in ("fit.d_model=32", "fit.n_layers=1", "fit.encoder_hidden=32", "fit.lr=0.001"):  # a candidate's own settings
        assert model_id("fit.arch=auto", setting) != first, setting
    assert model_id("fit.candidates=[\"transformer\"]") == model_id()  # candidates count only under auto


def test_a_candidate_that_cannot_fit_the_demos_is_left_out_with_its_reason(auto_store: Path) -> None:
    out = run_json("fit", "--epochs", "1", "--set", "fit.arch=auto", "--set", 'fit.candidates=["bayes-step", "gradient-step"]',
                   "--set", "fit.response_episodes=0", "--store", str(auto_store))
    block = json.loads((Path(out["artifact"]["path"]) / "model.json").read_text())["selection"]
    assert block["chosen"] == "gradient-step"
    assert "left_out" in block["candidates"][0] and "bayes-step" in block["candidates"][0]["left_out"]


def test_a_tie_in_a_fit_goes_to_the_first_candidate_whichever_order_they_come_in(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every candidate scored alike (the score replaced by a constant): the chosen form is the first listed, and the reason says why."""
    from midle_cli.model.selection import Scored
    from midle_cli.stages import fit

    monkeypatch.setattr(fit, "heldout_score", lambda model, task, seq, belief: Scored(-1.25, "f_phi's start"))
    store = str(tmp_path / "store")
    run_json("simulate", "--episodes", "6", "--steps", "6", "--store", store)
    for order in (["transformer", "gradient-step"], ["gradient-step", "transformer"]):
        out = run_json("fit", "--epochs", "1", "--set", "fit.arch=auto", "--set", f"fit.candidates={json.dumps(order)}",
                       "--set", "fit.response_episodes=0", "--store", store)
        block = json.loads((Path(out["artifact"]["path"]) / "model.json").read_text())["selection"]
        assert block["chosen"] == out["form"] == order[0], order
        assert block["reason"].endswith("0 above the next candidate (a tie, broken by the candidates' order)"), block["reason"]


@pytest.mark.parametrize("setting, message", [
    ('fit.candidates=["transformer", "transformer"]', "each once"),
    ('fit.candidates=["transformr"]', "fit.arch must be one of"),
    ("fit.start=episode", "each candidate takes its own start"),
])
def test_bad_candidates_are_a_usage_error(auto_store: Path, setting: str, message: str) -> None:
    result = invoke("fit", "--set", "fit.arch=auto", "--set", setting, "--store", str(auto_store))
    assert result.exit_code == 2 and message in result.stderr and "Traceback" not in result.stderr


def test_a_fine_tune_under_auto_keeps_its_parents_form(auto_store: Path) -> None:
    parent = Store(auto_store).resolve("model", "latest")
    form = json.loads((parent.path / "model.json").read_text())["model_config"]["arch"]
    out = run_json("fit", "--epochs", "1", "--set", "fit.arch=auto", "--set", "fit.response_episodes=0", "--init-from", parent.id,
                   "--store", str(auto_store))
    model, meta = model_io.read(Path(out["artifact"]["path"]))
    assert model.cfg.arch == form and "selection" not in meta


@pytest.mark.slow
@pytest.mark.parametrize("task", ["lunar-lander", "robot-arm"])
def test_auto_picks_the_gradient_step_form_on_demos_of_a_prediction_error_learner(tmp_path: Path, task: str) -> None:
    store = tmp_path / "store"
    run_json("simulate", "--task", task, "--learner", "prediction-error", "--store", str(store))
    out = run_json("fit", "--set", "fit.arch=auto", "--set", 'fit.candidates=["transformer", "gradient-step"]', "--store", str(store))
    assert out["form"] == "gradient-step"


def test_the_report_shows_every_candidate_and_the_reason_for_the_choice(auto_store: Path) -> None:
    art = next(a for a in Store(auto_store).artifacts("model") if "selection" in json.loads((a.path / "model.json").read_text()))
    meta = json.loads((art.path / "model.json").read_text())
    result = invoke("report", "--model", art.id, "--format", "md", "--store", str(auto_store), "--json")
    assert result.exit_code == 0, result.stderr
    stats = json.loads(result.stdout)
    assert stats["fit"]["selection"] == meta["selection"]
    page = next(Store(auto_store).resolve("report").path.glob("*.md")).read_text()
    assert "chosen from the data (fit.arch = auto)" in page and meta["selection"]["reason"] in page
    for row in meta["selection"]["candidates"]:
        assert f"| {row['form']} |" in page


def test_two_runs_of_one_auto_fit_write_byte_identical_files(tmp_path: Path) -> None:
    """Wall times live in the manifest's `measured`: the model's files, and so every id made from them, repeat exactly."""
    made = []
    for k in range(2):
        store = tmp_path / f"store{k}"
        run_json("simulate", "--episodes", "6", "--steps", "6", "--store", str(store))
        fit = run_json("fit", "--epochs", "1", "--set", "fit.arch=auto", "--set", "fit.response_episodes=0", "--store", str(store))
        art = Store(store).load("model", fit["artifact"]["id"])
        made.append({f["path"]: f["sha256"] for f in art.manifest["files"]} | {"id": art.id})
        assert set(art.manifest["measured"]["fit_seconds"]) == set(CANDIDATES)
    assert made[0] == made[1]
