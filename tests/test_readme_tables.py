"""README.md's reproduction and speed tables are what claims/readme_tables.py writes from the recorded artifacts."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def generator():
    """claims/readme_tables.py as a module (it is a script, not part of the package)."""
    spec = importlib.util.spec_from_file_location("readme_tables", ROOT / "claims" / "readme_tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_table_in_the_readme_is_the_generators_output(generator) -> None:
    text = (ROOT / "README.md").read_text()
    made = generator.tables()
    found = {m.group("name"): m.group("body") for m in generator.BLOCK.finditer(text)}
    assert sorted(found) == sorted(made) == ["assistance", "h1", "paper", "speed", "stages", "teaching"]
    for name, body in found.items():
        assert body == made[name], f"README.md table {name} differs from the recordings; fix: make readme-tables"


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


def test_markers_without_a_table_or_tables_without_markers_are_named(generator) -> None:
    made = {"h1": "| a |\n", "speed": "| b |\n"}
    text = "x\n<!-- table h1 -->\nold\n<!-- /table h1 -->\ny\n<!-- table speed -->\n<!-- /table speed -->\n"
    assert generator.fill(text, made) == "x\n<!-- table h1 -->\n| a |\n<!-- /table h1 -->\ny\n<!-- table speed -->\n| b |\n<!-- /table speed -->\n"
    with pytest.raises(SystemExit, match=r"markers for unknown tables \['nope'\], tables without markers \['speed'\]"):
        generator.fill("<!-- table h1 -->\n<!-- /table h1 -->\n<!-- table nope -->\n<!-- /table nope -->\n", made)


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
