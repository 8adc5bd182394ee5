"""The generated tables of README.md and docs/ are what claims/readme_tables.py writes from the recorded artifacts and the settings."""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
from pathlib import Path

import pytest
from conftest import script

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def generator():
    """claims/readme_tables.py as a module (it is a script, not part of the package)."""
    return script(ROOT / "claims" / "readme_tables.py")


TABLES = {  # every generated table and the one file that holds it
    "README.md": ["summary"],
    "docs/reproduction.md": ["paper", "h1", "response", "teaching", "dyna", "assistance"],
    "docs/performance.md": ["speed", "stages", "startup"],
    "docs/configuration.md": ["settings-stages", "settings-tasks", "settings-learners"],
    "docs/learners.md": ["zoo", "zoo-teach", "likelihood-sweep"],
    "docs/live.md": ["live"],
}


@pytest.fixture(scope="module")
def made(generator) -> dict[str, str]:
    """Every table as the recordings, the benchmarks and the settings give it now."""
    return generator.tables()


def test_every_generated_table_in_every_file_is_the_generators_output(generator, made) -> None:
    assert sorted(made) == sorted(name for names in TABLES.values() for name in names)
    files = {str(p.relative_to(ROOT)) for p in generator.documents()}
    assert set(TABLES) <= files and "docs/index.md" in files and "docs/commands/fit.md" in files  # README.md and every docs page
    for path in generator.documents():
        where = str(path.relative_to(ROOT))
        found = {m.group("name"): m.group("body") for m in generator.BLOCK.finditer(path.read_text())}
        assert list(found) == TABLES.get(where, []), where
        for name, body in found.items():
            assert body == made[name], f"{where} table {name} differs from the recordings; fix: make readme-tables"
    assert generator.stale(made=made) == []


def copy_documents(generator, root: Path) -> None:
    """README.md and docs/ of the checkout under root, as generator.documents() finds them."""
    for path in generator.documents():
        target = root / path.relative_to(ROOT)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, target)


def test_check_names_each_stale_file_and_a_rewrite_fixes_it(generator, made, tmp_path: Path, monkeypatch) -> None:
    copy_documents(generator, tmp_path)
    for where, name in (("README.md", "summary"), ("docs/configuration.md", "settings-stages")):
        page = tmp_path / where
        page.write_text(page.read_text().replace(made[name], made[name].replace("|", "!", 3)))
    assert generator.stale(tmp_path, made) == ["README.md", "docs/configuration.md"]
    for path, (_, new) in generator.render(tmp_path, made).items():
        path.write_text(new)
    assert generator.stale(tmp_path, made) == []
    monkeypatch.setattr(generator, "stale", lambda: ["README.md", "docs/configuration.md"])
    monkeypatch.setattr(sys, "argv", ["readme_tables.py", "--check"])
    with pytest.raises(SystemExit, match=r"^README.md, docs/configuration.md: tables differ from the recordings, benchmarks or settings; "
                                         r"fix: make readme-tables$"):
        generator.main()


def test_a_table_placed_twice_or_nowhere_is_named(generator, made, tmp_path: Path) -> None:
    copy_documents(generator, tmp_path)
    (tmp_path / "docs" / "extra.md").write_text("<!-- table summary -->\n<!-- /table summary -->\n")
    twice = r"tables without markers \[\], tables placed more than once \{'summary': \['README.md', 'docs/extra.md'\]\}"
    with pytest.raises(SystemExit, match=twice):
        generator.render(tmp_path, made)
    (tmp_path / "docs" / "extra.md").unlink()
    (tmp_path / "docs" / "performance.md").write_text("no tables\n")
    with pytest.raises(SystemExit, match=r"tables without markers \['speed', 'stages', 'startup'\], tables placed more than once \{\}"):
        generator.render(tmp_path, made)


def test_each_recording_is_a_report_of_its_chain(generator) -> None:
    """Recorded chains hold what the tables read, for the stages they ran (a chain not recorded shows as such in its table).

    Not a full schema check: stats.json gains fields as the report grows, and a recording made before
    stays valid for the tables until `make claims` records it again.
    """
    study = generator.pipeline.load(generator.STUDY)
    chains = study.chains
    recorded = [c for c in chains if generator.recording(c.name).is_file()]
    pools = [name for name in study.pools if generator.recording(name).is_file()]
    made = {generator.recording(n).name for n in [c.name for c in recorded] + pools}
    paper = {generator.PAPER.name} if generator.PAPER.is_file() else set()  # `make paper`'s claims, not a chain of the claims study
    assert {p.name for p in generator.recording("x").parent.glob("*.json")} == made | paper
    for name in pools:  # a pooled recording holds each seed's evaluation, in the order of the chain's seeds
        stats = json.loads(generator.recording(name).read_text())
        assert len(stats["pooled"]["evaluations"]) == len(study.pools[name]), name
    fit_keys = {"val_loglik_epoch0", "val_loglik_best", "theta_error_epoch0", "theta_error_best", "theta_error_reference_best"}
    for chain in recorded:
        stats = json.loads(generator.recording(chain.name).read_text())
        assert [h["id"] for h in stats["hypotheses"]] == [f"H{i}" for i in range(1, 8)], chain.name
        assert all(h["verdict"] in ("supported", "not supported", "not testable") for h in stats["hypotheses"]), chain.name
        assert (stats["fit"] is not None) == ("fit" in chain.stages) and (stats["evaluation"] is not None) == ("evaluate" in chain.stages)
        assert stats["fit"] is None or fit_keys <= set(stats["fit"]), chain.name
        assert stats["fit"] is None or stats["fit"]["task"] == chain.task, chain.name


def test_a_changed_recording_changes_the_table_and_its_verdict(generator, tmp_path: Path) -> None:
    chain = generator.pipeline.load(generator.STUDY).chains[0]
    source = generator.recording(chain.name)
    copy = tmp_path / source.name
    shutil.copy(source, copy)

    def record(name: str) -> Path:
        return copy if name == chain.name else tmp_path / "absent.json"

    stats = json.loads(copy.read_text())
    stats["fit"]["theta_error_best"], stats["fit"]["theta_error_epoch0"] = 0.25, 0.5
    h1 = stats["hypotheses"][0]
    h1["verdict"], h1["checks"][0]["passed"], h1["checks"][0]["value"] = "not supported", False, 0.02
    for check in h1["checks"][1:]:  # only the changed criterion fails, whatever the recording's others did
        check["passed"] = True
    copy.write_text(json.dumps(stats))
    lines = generator.tables(record=record)["h1"].splitlines()
    first = next(line for line in lines if line.startswith(f"| {generator.label(chain)} |"))
    assert "→ 0.25 (0.5×)" in first and "**not supported** (p(theta_error < theta_error_reference) = 0.02, needs < 0.01)" in first
    assert sum(generator.NOT_RECORDED in line for line in lines) == len(lines) - 3


def test_a_marker_of_a_table_that_does_not_exist_is_named(generator) -> None:
    made = {"h1": "| a |\n", "speed": "| b |\n"}
    text = "x\n<!-- table h1 -->\nold\n<!-- /table h1 -->\ny\n<!-- table speed -->\n<!-- /table speed -->\n"
    assert generator.fill(text, made) == "x\n<!-- table h1 -->\n| a |\n<!-- /table h1 -->\ny\n<!-- table speed -->\n| b |\n<!-- /table speed -->\n"
    assert generator.fill("<!-- table h1 -->\n<!-- /table h1 -->\n", made) == "<!-- table h1 -->\n| a |\n<!-- /table h1 -->\n"
    with pytest.raises(SystemExit, match=r"docs/x.md: markers for unknown tables \['nope'\]; fix: remove them"):
        generator.fill("<!-- table h1 -->\n<!-- /table h1 -->\n<!-- table nope -->\n<!-- /table nope -->\n", made, "docs/x.md")


def test_a_benchmark_key_that_results_json_lacks_is_named(generator) -> None:
    with pytest.raises(SystemExit, match="no dare_forward_us_per_system, .*fix: run `make bench`"):
        generator.speed_table({"dare_forward_speedup_vs_scipy": 3.0})
    with pytest.raises(SystemExit, match=r"no stage_default_simulate_s, stage_default_teach_s, stage_g1_simulate_s, stage_g1_fit_s; "
                                         r"fix: run `make bench` \(its stages benchmark\)"):
        generator.stage_table({"stage_default_fit_s": 3.0})


def test_the_stage_table_shows_cpu_and_wall_seconds_now_and_before_with_the_load(generator) -> None:
    results = {f"stage_{k}_s": 10.0 * (i + 1) for i, (k, _) in enumerate(generator.STAGES)}
    results |= {f"stage_{k}_cpu_s": 1.0 * (i + 1) for i, (k, _) in enumerate(generator.STAGES)}
    results |= {"baseline_stage_g1_fit_s": 99.0, "baseline_stage_g1_fit_cpu_s": 9.5, "stages_load_avg_start": 0.5, "stages_load_avg_end": 1.25}
    lines = generator.stage_table(results)
    g1 = 2 + [k for k, _ in generator.STAGES].index("g1_fit")  # the header and its rule come first
    assert lines[2].endswith("| 1 (10) |  |  |  |  |") and lines[g1].endswith(f"| {g1 - 1:g} ({10 * (g1 - 1):g}) |  | 9.5 (99) |  |  |")
    assert "0.5 at the start, 1.2 at the end (now); not measured (before)" in lines[-1]


def test_the_stage_table_predicts_the_time_from_the_math_core_alone(generator) -> None:
    # before 60 s of which 40 in the core; now the core takes 4: the kernels alone predict 60 - 40 + 4 = 24 s
    results = {f"stage_{k}_{part}": 1.0 for k, _ in generator.STAGES for part in ("s", "cpu_s")}
    results |= {"stage_g1_fit_s": 30.0, "stage_g1_fit_cpu_s": 29.0, "stage_g1_fit_mathcore_s": 4.0, "stage_g1_fit_mathcore_cpu_s": 3.5,
                "baseline_stage_g1_fit_s": 60.0, "baseline_stage_g1_fit_cpu_s": 58.0, "baseline_stage_g1_fit_mathcore_s": 40.0,
                "baseline_stage_g1_fit_mathcore_cpu_s": 39.5, "stage_g1_fit_epochs": 50, "baseline_stage_g1_fit_epochs": 26}
    g1 = generator.stage_table(results)[2 + [k for k, _ in generator.STAGES].index("g1_fit")].split(" | ")
    assert g1[0].endswith("(50 epochs run, before 26)")
    assert g1[1:] == ["29 (30)", "3.5 (4)", "58 (60)", "39.5 (40)", f"{58 - 39.5 + 3.5:g} ({60 - 40 + 4:g}) |"]




def test_a_rows_label_names_the_demos_the_model_form_the_planner_its_settings_and_the_dyna_round(generator, tmp_path: Path) -> None:
    from midle_cli import pipeline

    study = tmp_path / "study.toml"
    study.write_text('[study]\nname = "s"\n\n[[chain]]\nname = "c"\nstages = ["simulate", "fit", "teach", "evaluate"]\n'
                     'task = "robot-arm"\nseed = 1\nrounds = 3\n[chain.fit]\narch = "rule"\n[chain.teach]\nplanner = "mpc"\n')
    chain = pipeline.load(study).chains[0]
    assert generator.label(chain) == "robot-arm, prediction-error, fit.arch=rule, teach.planner=mpc, round 3 of Dyna, seed 1"
    study.write_text(study.read_text().replace("rounds = 3\n", ""))
    plain = pipeline.load(study).chains[0]
    assert generator.label(plain) == "robot-arm, prediction-error, fit.arch=rule, teach.planner=mpc, seed 1"
    study.write_text(study.read_text() + "[chain.teach.mpc]\nhorizon = 40\n")
    planned = pipeline.load(study).chains[0]
    assert generator.label(planned) == "robot-arm, prediction-error, fit.arch=rule, teach.planner=mpc, teach.mpc.horizon=40, seed 1"
    study.write_text(study.read_text() + "[chain.simulate]\nepisodes = 200\n")
    more = pipeline.load(study).chains[0]
    assert generator.label(more) == "robot-arm, prediction-error, 200 demos, fit.arch=rule, teach.planner=mpc, teach.mpc.horizon=40, seed 1"


def _stats(rid: str, verdicts: dict[str, str], fit: str | None = None, evaluation: str | None = None, **more) -> dict:
    hypotheses = [{"id": f"H{i}", "verdict": verdicts.get(f"H{i}", "not testable")} for i in range(1, 8)]
    return {"id": rid, "hypotheses": hypotheses, "fit": {"id": fit} if fit else None,
            "evaluation": {"id": evaluation} if evaluation else None, **more}


def test_the_summary_counts_each_claim_in_the_paper_study_and_once_per_model_or_evaluation(generator, tmp_path: Path) -> None:
    paper = tmp_path / "paper.json"
    paper.write_text(json.dumps({"claims": [
        {"claim": "H1", "verdict": "supported", "agrees": True}, {"claim": "H1", "verdict": "not supported", "agrees": False},
        {"claim": "H3", "verdict": "not supported", "agrees": True}, {"claim": "H7", "verdict": "not testable", "agrees": None}]}))
    recorded = [(None, _stats("r1", {"H1": "supported", "H2": "supported"}, fit="m1", evaluation="e1")),
                (None, _stats("r2", {"H1": "supported", "H2": "not supported"}, fit="m1", evaluation="e2")),  # the same model again
                (None, None)]  # not recorded
    pooled = {"p": _stats("r3", {"H2": "supported"}, evaluation="e3")}
    lines = generator.summary_table(recorded, pooled, paper)
    rows = {line.split(" | ")[0][2:]: line for line in lines[2:lines.index("")]}
    assert rows["H1"].endswith("| 1 of 2 (1 agree) | 1 of 1 | — |")
    assert rows["H2"].endswith("| — | 1 of 2 | 1 of 1 |") and rows["H3"].endswith("| 0 of 1 (1 agree) | — | — |")
    assert rows["H7"].endswith("| — | — | — |")
    assert generator.summary_table([], {}, tmp_path / "absent.json")[2].endswith("| not recorded | — | — |")


def _rounds(aucs: list[float]) -> list[dict]:
    return [{"round": r + 1, "oracle_ratio": auc / 2.0, "theta_error_auc": {"active-teach": auc, "oracle": 2.0, "passive-learn": 9.0},
             "response": {"correlation": {"B_xx": 0.5 + r / 10, "B_yy": 0.25}}} for r, auc in enumerate(aucs)]


def test_the_dyna_table_has_a_row_per_round_and_a_column_per_seed(generator, tmp_path: Path) -> None:
    from midle_cli import pipeline

    study = tmp_path / "study.toml"
    study.write_text('[study]\nname = "s"\n\n[[chain]]\nname = "d"\nstages = ["simulate", "fit", "teach", "evaluate", "report"]\n'
                     'task = "robot-arm"\nseed = [0, 1]\npool = true\nrounds = 2\n')
    loaded = pipeline.load(study)
    runs = dict(zip([c.name for c in loaded.chains], [{"rounds": _rounds([6.0, 4.0])}, {"rounds": _rounds([8.0])}]))
    lines = generator.dyna_table([(c, runs[c.name]) for c in loaded.chains], loaded)
    assert lines[0] == f"**{generator.label(dataclasses.replace(loaded.chains[0], seed=None))}** (chain `d`)"
    assert lines[2:7] == ["| round | seed 0 | seed 1 |", "| --- | --- | --- |", "| 1 | 6 (3×; 0.5 / 0.25) | 8 (4×; 0.5 / 0.25) |",
                          f"| 2 | 4 (2×; 0.6 / 0.25) | {generator.NOT_RECORDED} |", "| passive-learn / oracle | 9 / 2 | 9 / 2 |"]


def test_the_response_table_shows_a_model_two_chains_share_once(generator) -> None:
    chains = generator.pipeline.load(generator.STUDY).chains[:2]
    fit = {"id": "m", "theta_error_best": 0.1, "theta_error_reference_best": 0.2,
           "response": {"slope": {"B_omega": 0.9}, "correlation": {"B_omega": 0.8}}}
    lines = generator.response_table([(chains[0], {"fit": fit}), (chains[0], {"fit": fit}), (chains[1], {"fit": None})])
    assert lines[2:] == [f"| {generator.fit_label(chains[0])} | {chains[0].seed} | 0.1 (0.2) | B_omega 0.9 / 0.8 |"]


def test_the_startup_table_needs_its_benchmark_and_shows_each_process_against_python(generator) -> None:
    with pytest.raises(SystemExit, match=r"no python_start_s, cli_help_start_s, pipeline_up_to_date_s; fix: run `make bench` \(its startup"):
        generator.startup_table({"cli_noop_start_s": 0.2})
    results = {f"{key}_s": 0.01 * (i + 1) for i, (key, _) in enumerate(generator.STARTUP)} | {"pipeline_local_first_run_s": 9.0}
    lines = generator.startup_table(results)
    assert lines[3] == "| `midle ls` on an empty store | 0.02 | n/a | 2 |"
    assert lines[10] == "| `midle pipeline --backend dask` (a 2-worker LocalCluster) | not measured (no dask extra) |"


def _chain(tmp_path: Path, learner: str, fit: str):  # type: ignore[no-untyped-def]
    from midle_cli import pipeline

    study = tmp_path / "study.toml"
    study.write_text(f'[study]\nname = "s"\n\n[[chain]]\nname = "c"\nstages = ["simulate", "fit", "teach", "evaluate"]\n'
                     f'task = "lunar-lander"\nlearner = "{learner}"\n{fit}')
    return pipeline.load(study).chains[0]


def test_a_row_says_whether_the_fitted_form_holds_the_learners_rule(generator, tmp_path: Path) -> None:
    """From the forms' records: the transformer is general, gradient-step holds the prediction-error learner and no other."""
    step = '[chain.fit]\narch = "gradient-step"\n'
    assert generator.holds(_chain(tmp_path, "prediction-error", ""), None) == "general (transformer)"
    assert generator.holds(_chain(tmp_path, "prediction-error", step), None) == "yes (gradient-step)"
    assert generator.holds(_chain(tmp_path, "likelihood", step), None) == "no (gradient-step)"
    gated = _chain(tmp_path, "threshold", step)
    assert generator.holds(gated, None) == "no (gradient-step; its ungated prediction-error rule: yes)"
    assert generator.holds(gated, None, bare=True) == "no, ungated yes"
    assert generator.holds(_chain(tmp_path, "sign", '[chain.fit]\narch = "adaptive"\n'), None) == "in a limit (adaptive)"
    auto = _chain(tmp_path, "kalman", '[chain.fit]\narch = "auto"\n')
    assert generator.holds(auto, {"fit": {"selection": {"chosen": "gradient-step"}}}) == "no (auto: gradient-step)"
    assert generator.holds(auto, {"fit": {"id": "m"}}) == "auto, its choice not recorded"


def test_the_summary_splits_each_claim_by_whether_the_form_holds_the_rule(generator, tmp_path: Path) -> None:
    step = '[chain.fit]\narch = "gradient-step"\n'
    recorded = [(_chain(tmp_path, "prediction-error", step), _stats("r1", {"H2": "supported"}, evaluation="e1")),
                (_chain(tmp_path, "prediction-error", ""), _stats("r2", {"H2": "not supported"}, evaluation="e2")),
                (_chain(tmp_path, "likelihood", ""), _stats("r3", {"H2": "supported"}, evaluation="e3")),
                (_chain(tmp_path, "threshold", step), _stats("r4", {"H2": "supported"}, evaluation="e4"))]
    lines = generator.summary_table(recorded, {}, tmp_path / "absent.json")
    split = lines[lines.index("") + 1:]
    assert split[0].endswith("| yes | general | no (its ungated rule: yes) |")
    assert split[3] == "| H2 | 1 of 1 | 1 of 2 | 1 of 1 |" and split[2] == "| H1 | — | — | — |"


def test_a_pooled_row_of_auto_fits_names_each_seeds_choice(generator, tmp_path: Path) -> None:
    from midle_cli import pipeline

    study = tmp_path / "study.toml"
    study.write_text('[study]\nname = "s"\n\n[[chain]]\nname = "a"\nstages = ["simulate", "fit", "teach", "evaluate", "report"]\n'
                     'task = "lunar-lander"\nseed = [0, 1]\npool = true\n[chain.fit]\narch = "auto"\n')
    loaded = pipeline.load(study)
    hypotheses = [{"id": h, "verdict": "not testable", "p_value": None} for h in ("H2", "H3")]
    chosen = iter(["gradient-step", "transformer"])
    recorded = [(c, {"evaluation": {"summary": []}, "hypotheses": hypotheses, "fit": {"selection": {"chosen": next(chosen)}}})
                for c in loaded.chains]
    lines = generator.evaluation_table(recorded, generator.TEACHING, generator.teaching_cell, ("H2", "H3"), {"a": None})
    assert "| yes (auto: gradient-step) |" in lines[2] and "| general (auto: transformer) |" in lines[3]
    assert "| yes (auto: gradient-step); general (auto: transformer) |" in lines[4] and generator.NOT_RECORDED in lines[4]
