"""`midle ls` as a table people read (plain aligned columns off a terminal), its filters, and the same --json."""

from __future__ import annotations

from pipeline_data import midle

from midle_cli.cli_common import plain_table


def test_plain_table_aligns_every_column_under_its_header() -> None:
    text = plain_table(["kind", "id", "summary"], [["demos", "ab12", "x"], ["evaluation", "cd", "long summary"]])
    lines = text.splitlines()
    assert lines == ["kind        id    summary", "demos       ab12  x", "evaluation  cd    long summary"]
    assert {line.index(word) for line, word in zip(lines, ["id", "ab12", "cd"])} == {12}


def test_ls_prints_a_header_and_one_aligned_row_per_artifact_and_filters(cli, study_store) -> None:
    store = str(study_store[1])
    out = cli("ls", "--store", store)
    lines = out.stdout.splitlines()
    assert out.exit_code == 0 and lines[0].split() == ["kind", "id", "tags", "created", "summary", "latest"]
    rows = midle("ls", "--store", store)[1]["artifacts"]
    assert len(lines) == 1 + len(rows)
    starts = {line.index(r["id"]) for line, r in zip(lines[1:], rows)}
    assert starts == {lines[0].index("id")}  # every id sits in its column
    models = cli("ls", "--store", store, "--where", "task=lunar-lander", "--kind", "model").stdout.splitlines()
    assert len(models) == 2 and "lunar-lander: best epoch" in models[1]
    assert cli("ls", "--store", store, "--where", "fit.epochs=3").stdout == ""
    policies = midle("ls", "--store", store, "--where", "baseline=oracle")[1]["artifacts"]
    assert [r["summary"]["baseline"] for r in policies] == ["oracle"]


def test_bad_where_and_kind_are_usage_errors(cli, study_store) -> None:
    store = str(study_store[1])
    bad = cli("ls", "--store", store, "--where", "colour=red")
    assert bad.exit_code == 2 and "no artifact has a field 'colour'" in bad.stderr
    bad = cli("ls", "--store", store, "--where", "task")
    assert bad.exit_code == 2 and "expected KEY=VALUE" in bad.stderr
    bad = cli("ls", "--store", store, "--kind", "modle")
    assert bad.exit_code == 2 and "unknown artifact kind 'modle'" in bad.stderr


def test_ls_of_no_store_names_its_path_on_one_line_whatever_the_path_holds(cli, tmp_path) -> None:
    result = cli("ls", "--store", str(tmp_path / "a\nb\x1b[31m"))
    assert result.exit_code == 0 and result.stderr == f"no store at {tmp_path}/a\\nb\\x1b[31m\n", result.stderr
