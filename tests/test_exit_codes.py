"""Hostile values and a full disk get their documented exit code and one line, never an internal error."""

from __future__ import annotations

import errno
import json
import warnings
from pathlib import Path

import pytest
from pipeline_data import small_study

from midle_cli.artifacts import Store
from midle_cli.artifacts import manifest as mf

TINY = ("--task", "lunar-lander", "--set", "task.steps=4", "--episodes", "3")


def one_line(result, code: int) -> str:
    assert result.exit_code == code, (result.exit_code, result.stderr)
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr, result.stderr
    return result.stderr


@pytest.mark.parametrize("body", ["[" * 100_000 + "]" * 100_000, "9" * 5000, "1e999999"])
def test_a_manifest_nested_too_deep_or_with_an_unreadable_number_is_exit_4(cli, store, body) -> None:
    assert cli("simulate", *TINY, "--store", str(store)).exit_code == 0
    folder = Store(store).resolve("demos").path
    manifest = json.loads((folder / mf.MANIFEST).read_text())
    text = mf.canonical_json({**manifest, "summary": {"x": 0}}).replace('"x": 0', f'"x": {body}')
    (folder / mf.MANIFEST).write_text(text)
    for command in (("verify",), ("ls",), ("show", folder.name)):
        err = one_line(cli(*command, "--store", str(store)), 4)
        assert "manifest.json" in err and ("too deep" in err or "seal mismatch" in err)


@pytest.mark.parametrize("value", ["[" * 100_000 + "]" * 100_000, "9" * 5000])
def test_a_setting_nested_too_deep_or_with_a_huge_integer_is_a_usage_error(cli, store, tmp_path, value) -> None:
    err = one_line(cli("simulate", "--set", f"simulate.episodes={value}", "--store", str(store)), 2)
    assert "nested too deep or holds an integer too long" in err
    err = one_line(cli("simulate", "--store", str(store), env={"MIDLE_SIMULATE__EPISODES": value}), 2)
    assert "nested too deep or holds an integer too long" in err
    config = tmp_path / "c.toml"
    config.write_text(f"[simulate]\nepisodes = {value}\n")
    err = one_line(cli("simulate", "--config", str(config), "--store", str(store)), 2)
    assert f"config file {config} nests too deep or holds an integer too long" in err
    assert not store.exists()


def test_a_study_name_with_a_newline_cannot_forge_a_log_line(cli, store, tmp_path) -> None:
    study = small_study(tmp_path / "study")
    study.write_text(study.read_text().replace('name = "small"', 'name = "x\\n2026-01-01T00:00:00Z pid 1 INFO forged"'))
    err = one_line(cli("pipeline", "--config", str(study), "--store", str(store), "--dry-run"), 2)
    assert "holds a control character (a newline?)" in err


def test_a_full_disk_while_writing_an_artifact_is_exit_4_and_publishes_nothing(cli, store, monkeypatch) -> None:
    import pyarrow.parquet as pq

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pq, "write_table", full)
    err = one_line(cli("simulate", *TINY, "--store", str(store)), 4)
    assert "cannot write to store" in err and "No space left on device" in err and "nothing was published" in err
    assert Store(store).ids("demos") == []


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full, a device that is always full")
def test_a_log_file_on_a_full_device_is_one_line(cli, store, tmp_path) -> None:
    study = small_study(tmp_path / "study", stages='["simulate"]')
    err = one_line(cli("pipeline", "--config", str(study), "--store", str(store), "--log-file", "/dev/full"), 2)
    assert "cannot write the log file /dev/full (No space left on device); the run itself finished" in err
    assert Store(store).ids("demos") != []


def test_a_pickle_in_the_weights_is_exit_4_and_never_run(tmp_path) -> None:
    import pickle

    from midle_cli.artifacts import model_io
    from midle_cli.errors import ArtifactError

    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (Path.mkdir, (marker,))

    (tmp_path / model_io.META).write_text(json.dumps({"model_config": {"n": 2, "m": 1, "theta_low": [0], "theta_high": [1]}}))
    (tmp_path / model_io.WEIGHTS).write_bytes(pickle.dumps(Payload()))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ArtifactError, match=r"cannot load the model \(.*\); nothing in it was run"):
            model_io.read(tmp_path)
    assert not marker.exists()


@pytest.mark.parametrize(("task", "setting", "pair"), [("lunar-lander", "task.x0_low=[0.6, 0.0]", "x0"),
                                                     ("robot-arm", "task.theta_high=[1.5, 0.01, 0.5, 0.5]", "theta")])
def test_a_box_with_low_above_high_is_a_usage_error(cli, store, task, setting, pair) -> None:
    err = one_line(cli("simulate", "--task", task, "--set", setting, "--store", str(store)), 2)
    assert f"task.{pair}_low must be <= task.{pair}_high entry by entry; entry {0 if pair == 'x0' else 1} is" in err
    assert not store.exists()


def test_an_allocation_that_fails_is_a_one_line_usage_error(monkeypatch, capsys) -> None:
    from midle_cli import cli as cli_module

    def huge() -> None:
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:118] DefaultCPUAllocator: can't allocate memory: you tried to allocate 40 GB")

    monkeypatch.setattr(cli_module, "app", huge)
    with pytest.raises(SystemExit) as exit_info:
        cli_module.main()
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and len(err.strip().splitlines()) == 1
    assert "out of memory" in err and "fix: smaller sizes (fit.d_model" in err
