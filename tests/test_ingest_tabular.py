"""`midle ingest` of CSV and JSON Lines logs, through the CLI: grid, quarantine, raw copy, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import snapshot

from midle_cli.artifacts import demos as demos_io

MAPPING = """
[source]
time = "t"
episode = "trial"
participant = "who"
[signals]
state = ["x", "y", "z"]
command = ["ux", "uy", "uz"]
goal = [0.5, 0.0, 0.2]
"""


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def csv_log(rows: list[tuple]) -> str:
    lines = ["t,trial,who,x,y,z,ux,uy,uz"] + [",".join(str(v) for v in r) for r in rows]
    return "\n".join(lines) + "\n"


def ingest(cli, store: Path, *args: str) -> dict:
    result = cli("ingest", *args, "--task", "robot-arm", "--store", str(store), "--json")
    assert result.exit_code == 0, result.stderr
    return json.loads(result.stdout)


def quarantine(out: dict):
    return pq.read_table(Path(out["artifact"]["path"]) / "meta/quarantine.parquet").to_pandas()


def test_regular_csv_lands_on_the_grid_with_next_state_from_the_next_row(cli, store, tmp_path) -> None:
    rows = [(k * 0.2, "a", "P1", 0.1 * k, 0.0, 0.2, 1, 0, 0) for k in range(6)]
    log, mapping = write(tmp_path, "log.csv", csv_log(rows)), write(tmp_path, "map.toml", MAPPING)
    out = ingest(cli, store, str(log), "--mapping", str(mapping), "--fps", "5")
    assert (out["episodes"], out["frames"], out["rows_in"], out["rows_dropped"]) == (1, 5, 6, 0)
    assert out["rate_before_hz"] == pytest.approx(5.0) and out["quarantine"] == {}
    data = demos_io.read(Path(out["artifact"]["path"]))
    x, x_next = data.frames["observation.state"], data.frames["observation.next_state"]
    assert np.allclose(x[:, 0], [0.0, 0.1, 0.2, 0.3, 0.4], atol=1e-6) and np.allclose(x_next[:, 0], [0.1, 0.2, 0.3, 0.4, 0.5], atol=1e-6)
    assert np.allclose(data.frames["observation.goal"], [0.5, 0.0, 0.2]) and np.allclose(data.frames["timestamp"], np.arange(5) * 0.2)
    # no robot recorded: uR = uH and u = uH
    assert np.array_equal(data.frames["assist.action"], data.frames["action"])
    assert np.array_equal(data.frames["action.executed"], data.frames["action"])
    assert data.episodes["learner"] == [""] and data.episodes["seed"] == [-1] and data.episodes["participant"] == ["P1"]
    assert "theta_0" not in data.episodes and "learner.theta" not in data.frames
    assert data.midle["task"]["dt"] == pytest.approx(0.2) and data.midle["learner"] is None
    assert out["derived"] == ["action.executed", "assist.action"]


def test_duplicates_backwards_rows_and_nan_are_counted_and_explain_the_row_counts(cli, store, tmp_path) -> None:
    rows = [
        (0.0, "a", "P", 0.0, 0, 0, 1, 0, 0), (0.1, "a", "P", 0.1, 0, 0, 1, 0, 0), (0.1, "a", "P", 9.9, 0, 0, 1, 0, 0),
        (0.05, "a", "P", 9.9, 0, 0, 1, 0, 0), (0.2, "a", "P", "nan", 0, 0, 2, 0, 0), (0.3, "a", "P", 0.3, "abc", 0, 3, 0, 0),
        (0.4, "a", "P", 0.4, 0, 0, 4, 0, 0),
    ]
    log, mapping = write(tmp_path, "log.csv", csv_log(rows)), write(tmp_path, "map.toml", MAPPING)
    out = ingest(cli, store, str(log), "--mapping", str(mapping), "--fps", "10")
    assert out["quarantine"] == {"time_duplicate": 1, "time_backwards": 1, "nan": 1, "non_numeric": 1}
    assert out["rows_in"] == 7 and out["rows_dropped"] == 2 and out["rows_used"] == 5 and out["frames"] == 4
    q = quarantine(out)
    dropped = q[q.action == "dropped"].sort_values("raw_row")
    assert list(dropped.raw_row) == [2, 3] and list(dropped.reason) == ["time_duplicate", "time_backwards"]
    filled = q[q.action == "filled"].sort_values("raw_row")
    assert list(filled.raw_row) == [4, 5] and list(filled.column) == ["x", "y"] and list(filled.episode_index) == [0, 0]
    data = demos_io.read(Path(out["artifact"]["path"]))
    # the bad states at t = 0.2 and 0.3 are interpolated between 0.1 and 0.4; the command is held (previous value)
    assert np.allclose(data.frames["observation.state"][:, 0], [0.0, 0.1, 0.2, 0.3], atol=1e-6)
    assert np.allclose(data.frames["action"][:, 0], [1, 1, 2, 3])


def test_time_order_sort_keeps_late_rows_and_counts_them(cli, store, tmp_path) -> None:
    rows = [(0.0, "a", "P", 0.0, 0, 0, 1, 0, 0), (0.2, "a", "P", 0.2, 0, 0, 1, 0, 0), (0.1, "a", "P", 0.1, 0, 0, 1, 0, 0),
            (0.3, "a", "P", 0.3, 0, 0, 1, 0, 0)]
    log, mapping = write(tmp_path, "log.csv", csv_log(rows)), write(tmp_path, "map.toml", MAPPING)
    out = ingest(cli, store, str(log), "--mapping", str(mapping), "--fps", "10", "--set", "ingest.time_order=sort")
    assert out["rows_dropped"] == 0 and out["quarantine"] == {"reordered": 2} and out["frames"] == 3
    data = demos_io.read(Path(out["artifact"]["path"]))
    assert np.allclose(data.frames["observation.state"][:, 0], [0.0, 0.1, 0.2], atol=1e-6)


def test_epoch_millisecond_times_and_units_scale_and_sign(cli, store, tmp_path) -> None:
    t0 = 1_700_000_000_000
    rows = [(t0 + 50 * k + (3 if k % 2 else 0), "a", "P", 100.0 * k, 0, 0, 1, 0, 0) for k in range(11)]
    mapping = MAPPING.replace('time = "t"', 'time = "t"\ntime_unit = "epoch_ms"') + '[units]\nstate = "mm"\n[scale]\ncommand = [1, -1, 1]\n'
    log, mapfile = write(tmp_path, "log.csv", csv_log(rows)), write(tmp_path, "map.toml", mapping)
    out = ingest(cli, store, str(log), "--mapping", str(mapfile), "--fps", "20")
    assert out["frames"] == 10 and out["quarantine"] == {}
    data = demos_io.read(Path(out["artifact"]["path"]))
    # 100 mm per 50 ms row (2 m/s): the grid at 20 Hz reads 0.1 m per frame despite the 3 ms jitter
    assert np.allclose(np.diff(data.frames["observation.state"][:, 0]), 0.1, atol=0.007)
    assert np.allclose(data.frames["action"][0], [1, 0, 0])


def test_gaps_split_or_reject_the_episode(cli, store, tmp_path) -> None:
    rows = [(k * 0.1, "a", "P", k, 0, 0, 1, 0, 0) for k in range(5)] + [(2.0 + k * 0.1, "a", "P", k, 0, 0, 1, 0, 0) for k in range(5)]
    log, mapping = write(tmp_path, "log.csv", csv_log(rows)), write(tmp_path, "map.toml", MAPPING)
    split = ingest(cli, store, str(log), "--mapping", str(mapping), "--fps", "10")
    assert split["episodes"] == 2 and split["frames"] == 8 and split["rows_dropped"] == 0
    data = demos_io.read(Path(split["artifact"]["path"]))
    assert data.episodes["segment"] == [0, 1] and data.episodes["source_start_s"] == pytest.approx([0.0, 2.0])
    rejected = cli("ingest", str(log), "--mapping", str(mapping), "--fps", "10", "--task", "robot-arm", "--store", str(store),
                   "--set", "ingest.on_gap=reject")
    assert rejected.exit_code == 3 and "no episode is left after cleaning" in rejected.stderr and "gap_rejected" in rejected.stderr


def test_one_file_per_episode_and_default_time_column(cli, store, tmp_path) -> None:
    paths = []
    for i in range(3):
        text = "time,x,y,z,ux,uy,uz\n" + "".join(f"{k * 0.2},{k},{i},0,1,0,0\n" for k in range(4 + i))
        paths.append(str(write(tmp_path, f"trial{i}.csv", text)))
    mapping = write(tmp_path, "map.toml", '[signals]\nstate = ["x", "y", "z"]\ncommand = ["ux", "uy", "uz"]\n')
    out = ingest(cli, store, *paths, "--mapping", str(mapping), "--participant", "P7", "--condition", "bias-x")
    assert out["episodes"] == 3 and out["frames"] == 3 + 4 + 5 and out["fps"] == 5.0
    data = demos_io.read(Path(out["artifact"]["path"]))
    assert data.episodes["source_episode"] == ["trial0", "trial1", "trial2"] and set(data.episodes["condition"]) == {"bias-x"}
    assert set(data.episodes["participant"]) == {"P7"}
    assert "observation.goal" in out["derived"] and any("no goal" in w for w in out["warnings"])


def test_raw_copy_keeps_every_cell_as_written_and_reingest_is_up_to_date(cli, store, tmp_path) -> None:
    text = csv_log([(0.0, "a", "P", "0.10", 0, 0, 1, 0, 0), (0.2, "a", "P", " 1e-1 ", 0, 0, 1, 0, 0), (0.4, "a", "P", 0.3, 0, 0, 1, 0, 0)])
    log, mapping = write(tmp_path, "log.csv", text), write(tmp_path, "map.toml", MAPPING)
    out = ingest(cli, store, str(log), "--mapping", str(mapping))
    folder = Path(out["artifact"]["path"])
    raw = pq.read_table(folder / "raw/000-log.parquet").to_pandas()
    assert list(raw["x"]) == ["0.10", " 1e-1 ", "0.3"] and list(raw.columns) == "t,trial,who,x,y,z,ux,uy,uz".split(",")
    manifest = json.loads((folder / "manifest.json").read_text())
    assert [r["path"] for r in manifest["raw_inputs"]] == [str(log.resolve())] and manifest["raw_inputs"][0]["size"] == len(text)
    assert manifest["config"]["ingest"]["mapping"]["signals"]["state"]["refs"] == ["x", "y", "z"]
    before = snapshot(store)
    again = ingest(cli, store, str(log), "--mapping", str(mapping))
    assert again["up_to_date"] and again["artifact"]["id"] == out["artifact"]["id"] and snapshot(store) == before
    log.write_text(text.replace("0.3", "0.31"))
    assert ingest(cli, store, str(log), "--mapping", str(mapping))["artifact"]["id"] != out["artifact"]["id"]


def test_jsonl_nested_keys_lists_and_bad_lines(cli, store, tmp_path) -> None:
    lines = [
        {"stamp": 1_700_000_000_000 + 100 * k, "ep": "e1", "ee": {"pos": [0.1 * k, 0.2, 0.3]}, "cmd": {"vx": 1, "vy": 0, "vz": 0}}
        for k in range(6)
    ]
    # the same guard as config files: a line nested 100,000 deep or holding a 5000-digit integer is a bad line, not a crash
    hostile = '{"stamp": ' + "9" * 5000 + '}\n{"ee": ' + "[" * 100_000 + "]" * 100_000 + "}\n"
    text = "\n".join(json.dumps(r) for r in lines[:3]) + "\nnot json\n\n" + hostile + "\n".join(json.dumps(r) for r in lines[3:]) + "\n"
    log = write(tmp_path, "log.jsonl", text)
    mapping = write(tmp_path, "map.toml", '[source]\ntime = "stamp"\ntime_unit = "epoch_ms"\nepisode = "ep"\n'
                    '[signals]\nstate = "ee.pos"\ncommand = ["cmd.vx", "cmd.vy", "cmd.vz"]\n')
    out = ingest(cli, store, str(log), "--mapping", str(mapping), "--fps", "10")
    assert out["quarantine"] == {"invalid_json": 3, "blank_line": 1} and out["rows_in"] == 10 and out["frames"] == 5
    data = demos_io.read(Path(out["artifact"]["path"]))
    assert np.allclose(data.frames["observation.state"][:, 0], 0.1 * np.arange(5), atol=1e-6)


@pytest.mark.parametrize(
    ("text", "mapping", "message"),
    [
        ("", MAPPING, r"log.csv: the file is empty"),
        ("t,trial,who,x,y,z,ux,uy,uz\n", MAPPING, r"log.csv: has a header \(t, trial"),
        ("t,a,b\n0,1,2\n", MAPPING, r"names 'trial' \(episode\), 'who' \(participant\), 'x' \(state\).*columns found: t, a, b"),
        (csv_log([(0.5, "a", "P", 1, 0, 0, 1, 0, 0)] * 4), MAPPING, r"episode a: all 4 timestamps of t are equal"),
        (csv_log([(0.2 * (3 - k), "a", "P", k, 0, 0, 1, 0, 0) for k in range(4)]), MAPPING,
         r"episode a: 3 of the 4 timestamps of t are earlier than the first one \(row 0\).*fix: --set ingest.time_order=sort"),
        ("t,x\n0,1\n", "[signals]\nstate = ['x']\n", r"no mapping for command; columns found: t, x"),
        (csv_log([(0.2 * k, "a", "P", 1e300 if k == 2 else 0.1 * k, 0, 0, 1, 0, 0) for k in range(5)]), MAPPING,
         r"frame column 'observation.state' has values beyond the float32 range .* \(first at row 2\); fix: check the units"),
    ],
)
def test_bad_csv_is_one_line_exit_3_and_publishes_nothing(cli, store, tmp_path, text, mapping, message) -> None:
    log, mapfile = write(tmp_path, "log.csv", text), write(tmp_path, "map.toml", mapping)
    result = cli("ingest", str(log), "--mapping", str(mapfile), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr
    import re

    assert re.search(message, result.stderr), result.stderr
    assert not (store / "demos").exists()


def test_wrong_widths_and_mapping_syntax_are_usage_errors(cli, store, tmp_path) -> None:
    log = write(tmp_path, "log.csv", csv_log([(k * 0.2, "a", "P", k, 0, 0, 1, 0, 0) for k in range(4)]))
    narrow = write(tmp_path, "narrow.toml", MAPPING.replace('state = ["x", "y", "z"]', 'state = ["x", "y"]'))
    result = cli("ingest", str(log), "--mapping", str(narrow), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 2 and "state has 2 entries (x, y), the task needs 3" in result.stderr
    broken = write(tmp_path, "broken.toml", "[signals\nstate = 1")
    result = cli("ingest", str(log), "--mapping", str(broken), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 2 and "is not valid TOML" in result.stderr
    unknown = write(tmp_path, "unknown.toml", MAPPING + "[sources]\nx = 1\n[scale]\nstates = 2\n")
    result = cli("ingest", str(log), "--mapping", str(unknown), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 2 and "unknown table [sources]" in result.stderr and "unknown signal [scale] states" in result.stderr
    result = cli("ingest", str(log), "--mapping", str(tmp_path / "nope.toml"), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 2 and "nope.toml does not exist" in result.stderr
    assert not (store / "demos").exists()



@pytest.mark.parametrize(
    ("mapping", "message"),
    [
        (MAPPING + "[scale]\nstate = nan\n", r"\[scale\] state must be a finite number"),
        (MAPPING + "[offset]\ncommand = [0.0, inf, 0.0]\n", r"\[offset\] command must be a finite number"),
        (MAPPING + "[limits]\ncommand = [-inf, inf]\n", r"\[limits\] command must be \[low, high\] .* finite numbers"),
        (MAPPING.replace("goal = [0.5, 0.0, 0.2]", "goal = [0.5, nan, 0.2]"), r"\[signals\] goal must be .* finite numbers"),
        (MAPPING.replace("[source]", "[source]\nrate = inf"), r"\[source\] rate must be a positive number"),
    ],
)
def test_non_finite_mapping_numbers_are_usage_errors_naming_the_key(cli, store, tmp_path, mapping, message) -> None:
    import re

    log = write(tmp_path, "log.csv", csv_log([(k * 0.2, "a", "P", k, 0, 0, 1, 0, 0) for k in range(4)]))
    mapfile = write(tmp_path, "map.toml", mapping)
    result = cli("ingest", str(log), "--mapping", str(mapfile), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 2, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "map.toml" in result.stderr
    assert re.search(message, result.stderr), result.stderr
    assert not (store / "demos").exists()


def test_an_integer_time_too_large_for_a_float_is_time_missing(cli, store, tmp_path) -> None:
    rows = [(10**400 if k == 3 else k * 0.2, "a", "P", k, 0, 0, 1, 0, 0) for k in range(8)]
    log, mapfile = write(tmp_path, "log.csv", csv_log(rows)), write(tmp_path, "map.toml", MAPPING)
    out = ingest(cli, store, str(log), "--mapping", str(mapfile), "--fps", "5")
    assert out["quarantine"] == {"time_missing": 1} and out["rows_used"] == 7
    assert quarantine(out)["raw_row"].tolist() == [3]


def test_an_unreadable_log_is_exit_3_naming_it(cli, store, tmp_path, monkeypatch) -> None:
    log = write(tmp_path, "log.csv", csv_log([(0.2 * k, "a", "P", k, 0, 0, 1, 0, 0) for k in range(4)]))
    mapfile = write(tmp_path, "map.toml", MAPPING)
    real_open = open

    def guarded(path, *args, **kwargs):  # chmod 000 does not stop root, so refuse the read here
        if Path(path) == log:
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr("builtins.open", guarded)
    result = cli("ingest", str(log), "--mapping", str(mapfile), "--task", "robot-arm", "--store", str(store))
    assert result.exit_code == 3, result.stderr
    assert f"{log}: cannot be read (Permission denied); fix: check that the file exists and is readable" in result.stderr
    assert "Traceback" not in result.stderr and not (store / "demos").exists()


def test_a_folder_of_logs_is_read_file_by_file_and_an_empty_one_is_a_usage_error(cli, store, tmp_path) -> None:
    folder = tmp_path / "logs"
    folder.mkdir()
    for name, trial in (("a.csv", "a"), ("b.csv", "b")):
        write(folder, name, csv_log([(0.2 * k, trial, "P", 0.1 * k, 0, 0, 1, 0, 0) for k in range(6)]))
    write(folder, ".notes", "not a log")
    mapfile = write(tmp_path, "map.toml", MAPPING)
    out = ingest(cli, store, str(folder), "--mapping", str(mapfile))
    assert out["format"] == "csv" and out["episodes"] == 2
    empty = tmp_path / "empty"
    empty.mkdir()
    result = cli("ingest", str(empty), "--format", "csv", "--mapping", str(mapfile), "--task", "robot-arm", "--store", str(tmp_path / "s2"))
    assert result.exit_code == 2 and f"{empty}: a folder without csv files (*.csv, *.tsv, *.txt)" in result.stderr


def test_logs_over_the_row_limit_are_refused_by_their_line_count_before_parsing(cli, store, tmp_path, monkeypatch) -> None:
    from midle_cli.ingest import tabular

    a = write(tmp_path, "a.csv", csv_log([(0.2 * k, "a", "P", k, 0, 0, 1, 0, 0) for k in range(4)]))  # 5 lines
    b = write(tmp_path, "b.csv", csv_log([(0.2 * k, "b", "P", k, 0, 0, 1, 0, 0) for k in range(3)]).rstrip("\n"))  # 4, no final newline
    mapfile = write(tmp_path, "map.toml", MAPPING)
    assert [tabular._lines(p) for p in (a, b)] == [len(p.read_text().splitlines()) for p in (a, b)] == [5, 4]
    monkeypatch.setattr(tabular, "read_csv", lambda *a: pytest.fail("parsed past the limit"))
    result = cli("ingest", str(a), str(b), "--mapping", str(mapfile), "--task", "robot-arm", "--store", str(store),
                 "--set", "ingest.max_rows=8")
    assert result.exit_code == 3 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert f"{a}, {b}: 9 lines, more than ingest.max_rows = 8, the source rows one run reads" in result.stderr
    assert not store.exists()


def test_csv_rows_split_from_the_text_exactly_as_from_a_file_opened_with_newline_empty() -> None:
    import csv
    import io
    import random

    from midle_cli.ingest.tabular import LINE

    rng = random.Random(1)
    pieces = ["a", ",", '"', "\n", "\r", "\r\n", " ", "\x0b", "\u2028", "x;y", '""', "\t"]
    for _ in range(1000):
        text = "".join(rng.choice(pieces) for _ in range(rng.randint(0, 30)))
        got, expected = [], []
        for rows, out in ((csv.reader(m.group() for m in LINE.finditer(text)), got), (csv.reader(io.StringIO(text, newline="")), expected)):
            try:
                out += list(rows)
            except csv.Error as exc:
                out.append(str(exc))
        assert got == expected, repr(text)
