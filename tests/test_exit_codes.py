"""Hostile values and a full disk get their documented exit code and one line, never an internal error."""

from __future__ import annotations

import errno
import json
import warnings
from pathlib import Path

import pytest
from pipeline_data import small_chain, small_study
from studies import write_study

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
    study = write_study(tmp_path / "study", [small_chain()], name="x\n2026-01-01T00:00:00Z pid 1 INFO forged")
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
    study = small_study(tmp_path / "study", stages=("simulate",))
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


def _without_file_access_override() -> list[str]:
    """A command prefix under which chmod 000 really denies reads: root loses the capabilities that bypass file modes."""
    import os
    import shutil
    import subprocess

    if os.geteuid() != 0:
        return []
    if shutil.which("setpriv") is None:
        pytest.skip("running as root without setpriv: an unreadable file cannot be made")
    prefix = ["setpriv", "--bounding-set=-dac_override,-dac_read_search", "--"]
    if subprocess.run([*prefix, "true"], capture_output=True).returncode != 0:
        pytest.skip("setpriv cannot drop capabilities here")
    return prefix


def _denied(prefix: list[str], *args: str) -> tuple[int, str]:
    import subprocess
    import sys

    done = subprocess.run([*prefix, sys.executable, "-m", "midle_cli", *args], capture_output=True, text=True)
    return done.returncode, done.stderr


@pytest.fixture
def unreadable():
    """chmod 000 on paths for the test, restored afterwards (so tmp_path can be cleaned)."""
    import os

    changed: list[tuple[Path, int]] = []

    def deny(path: Path) -> Path:
        changed.append((path, path.stat().st_mode))
        os.chmod(path, 0)
        return path

    yield deny
    for path, mode in reversed(changed):
        os.chmod(path, mode)


@pytest.mark.slow  # a whole study or a process of its own: seconds each, `make test-slow`
def test_verify_ls_and_gc_name_an_unreadable_file_manifest_or_kind_folder_on_one_line_with_exit_4(cli, store, unreadable) -> None:
    prefix = _without_file_access_override()
    assert cli("simulate", *TINY, "--store", str(store)).exit_code == 0
    folder = Store(store).resolve("demos").path
    data = unreadable(folder / "data/chunk-000/file-000.parquet")
    code, err = _denied(prefix, "verify", "--store", str(store))
    assert code == 4 and f"{data} cannot be read (Permission denied); fix: make it readable" in err, err
    data.chmod(0o644)  # only the manifest is unreadable below
    manifest = unreadable(folder / mf.MANIFEST)
    for command in (("verify",), ("ls",), ("gc", "--dry-run")):
        code, err = _denied(prefix, *command, "--store", str(store))
        assert code == 4 and f"{manifest} cannot be read (Permission denied); fix: make it readable" in err, (command, err)
        assert "Traceback" not in err and len(err.strip().splitlines()) <= 2, err  # verify adds its count line
    manifest.chmod(0o644)
    kind = unreadable(store / "demos")
    for command in (("verify",), ("ls",), ("gc", "--dry-run")):
        code, err = _denied(prefix, *command, "--store", str(store))
        assert code == 4 and f"{kind}" in err and "Permission denied" in err and "Traceback" not in err, (command, err)


@pytest.mark.slow  # two ingest processes, each importing torch
def test_ingest_of_an_unreadable_log_or_dataset_folder_is_exit_3_on_one_line(store, tmp_path, unreadable) -> None:
    import shutil

    prefix = _without_file_access_override()
    root = Path(__file__).resolve().parents[1] / "data/examples"
    log = unreadable(Path(shutil.copy(root / "csv/arm_study.csv", tmp_path / "log.csv")))
    code, err = _denied(prefix, "ingest", str(log), "--mapping", str(root / "csv/mapping.toml"), "--task", "robot-arm",
                        "--store", str(store))
    assert (code, err.strip()) == (3, f"midle: error: {log}: cannot be read (Permission denied); fix: check that the file exists "
                                      "and is readable")
    dataset = Path(shutil.copytree(root / "lerobot/arm_v21", tmp_path / "ds"))
    chunk = unreadable(dataset / "data/chunk-000")
    code, err = _denied(prefix, "ingest", str(dataset), "--task", "robot-arm", "--store", str(store))
    assert (code, err.strip()) == (3, f"midle: error: {chunk}: the folder cannot be listed (Permission denied); fix: make it readable")
    assert not store.exists()


def test_a_dataset_folder_that_cannot_be_listed_is_exit_3_not_an_empty_dataset(cli, store, tmp_path, monkeypatch) -> None:
    import os
    import shutil

    dataset = Path(shutil.copytree(Path(__file__).resolve().parents[1] / "data/examples/lerobot/arm_v21", tmp_path / "ds"))
    chunk, real = dataset / "data/chunk-000", os.scandir

    def scandir(path):  # what listing a folder of mode 000 raises for a user without root's override
        if Path(path) == chunk:
            raise PermissionError(13, "Permission denied", str(path))
        return real(path)

    monkeypatch.setattr(os, "scandir", scandir)
    err = one_line(cli("ingest", str(dataset), "--task", "robot-arm", "--store", str(store)), 3)
    assert f"{chunk}: the folder cannot be listed (Permission denied); fix: make it readable" in err
    assert not store.exists()


class SmallDisk:
    """A 4 MB tmpfs mounted for one test, which ``fill`` fills up to its last ``room`` bytes."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fill(self, room: int) -> None:
        import os

        st = os.statvfs(self.path)
        with open(self.path / "filler", "ab") as f:
            f.write(b"\0" * max(0, st.f_bavail * st.f_frsize - room))


@pytest.fixture
def small_disk(tmp_path):
    import subprocess

    path = tmp_path / "disk"
    path.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(path)], capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root and mount rights)")
    try:
        yield SmallDisk(path)
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def _nothing_half_written(store: Path, kind: str, before: list[str]) -> None:
    assert Store(store).ids(kind) == before
    assert [p.name for p in (store / ".tmp").iterdir() if p.is_dir()] == []


@pytest.mark.parametrize("room", [0, 16_000])
def test_simulate_and_fit_on_a_full_file_system_are_exit_4_on_one_line_and_publish_nothing(cli, small_disk, room) -> None:
    store = small_disk.path / "store"
    assert cli("simulate", *TINY, "--store", str(store)).exit_code == 0
    demos = Store(store).ids("demos")
    small_disk.fill(room)  # room 0: not even a lock file fits; 16 kB: the build starts and a write stops part way
    err = one_line(cli("simulate", "--task", "lunar-lander", "--set", "task.steps=40", "--episodes", "60", "--store", str(store)), 4)
    assert f"cannot write to store {store}" in err and "nothing was published" in err
    _nothing_half_written(store, "demos", demos)
    result = cli("fit", "--epochs", "1", "--store", str(store))
    errors = [line for line in result.stderr.splitlines() if not line.startswith("fit: epoch")]  # its progress lines
    assert result.exit_code == 4 and len(errors) == 1 and "Traceback" not in result.stderr, result.stderr
    assert f"cannot write to store {store}" in errors[0] and "nothing was published" in errors[0]
    _nothing_half_written(store, "model", [])


def test_a_log_file_on_a_full_file_system_is_one_line_and_the_run_is_kept(cli, small_disk, tmp_path) -> None:
    study = small_study(tmp_path / "study", stages=("simulate",))
    store = tmp_path / "store"
    small_disk.fill(0)
    log = small_disk.path / "pipeline.log"
    err = one_line(cli("pipeline", "--config", str(study), "--store", str(store), "--log-file", str(log)), 2)
    assert f"cannot write the log file {log} (No space left on device); the run itself finished" in err
    assert Store(store).ids("demos") != []


def test_an_infinite_number_in_a_setting_flag_variable_or_config_is_a_usage_error(cli, store, tmp_path) -> None:
    config = tmp_path / "c.toml"
    config.write_text("[simulate]\nepisodes = 1e999999\n")
    for args, env, where in [(("--set", "simulate.episodes=1e999999"), None, ""),
                             ((), {"MIDLE_SIMULATE__EPISODES": "1e999999"}, "environment (MIDLE_* variables): "),
                             (("--config", str(config)), None, f"config file {config}: ")]:
        err = one_line(cli("simulate", *args, "--store", str(store), env=env), 2)
        assert f"midle: error: {where}simulate.episodes: expected an integer, got Infinity" in err, err
    err = one_line(cli("simulate", "--set", "learner.eta=1e999999", "--store", str(store)), 2)
    assert "learner.eta: expected a finite number, got Infinity" in err
    assert not store.exists()


def test_a_transformer_larger_than_the_machine_is_refused_before_any_allocation(cli, store, monkeypatch) -> None:
    import os

    from midle_cli.config import TRAINING_BYTES_PER_WEIGHT

    assert cli("simulate", *TINY, "--store", str(store)).exit_code == 0
    weights = 2 * (4 * 100_000**2 + 2 * 100_000 * 128)  # two blocks: q, k, v, out (d x d each) and the d x d_ff feed-forward pair
    err = one_line(cli("fit", "--set", "fit.d_model=100000", "--store", str(store)), 2)
    have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    assert (f"fit.d_model = 100000, fit.d_ff = 128, fit.n_layers = 2 make {weights:.3g} weights, "
            f"{TRAINING_BYTES_PER_WEIGHT * weights / 1e9:.3g} GB to train" in err and f"more than this machine's {have / 1e9:.3g} GB" in err)
    assert Store(store).ids("model") == []


@pytest.mark.parametrize("flag", ["input", "--mapping", "--config", "--task-file"])
def test_a_fifo_given_as_any_input_file_is_named_as_not_a_regular_file_and_never_opened(cli, store, tmp_path, flag) -> None:
    import os

    fifo = tmp_path / "x.csv"
    os.mkfifo(fifo)  # opening it for reading would wait for a writer forever
    log = Path(__file__).resolve().parents[1] / "data/examples/csv/arm_study.csv"
    args = {"input": (str(fifo),), "--mapping": (str(log), "--mapping", str(fifo)), "--config": (str(log), "--config", str(fifo)),
            "--task-file": (str(log), "--task-file", str(fifo))}[flag]
    task = () if flag == "--task-file" else ("--task", "robot-arm")
    err = one_line(cli("ingest", *args, *task, "--store", str(store)), 3 if flag == "input" else 2)
    assert f"{fifo} is not a regular file" in err and "(a FIFO, socket" in err, err


def test_a_value_with_line_breaks_is_echoed_escaped_on_one_line(cli, store) -> None:
    err = one_line(cli("simulate", "--set", "simulate.robot=a\nb\r\x1b[31mc", "--store", str(store)), 2)
    assert "got 'a\\nb\\r\\x1b[31mc'" in err and "\x1b" not in err


def test_pipeline_on_the_dask_backend_without_the_extra_is_a_usage_error_before_anything_runs(cli, store, tmp_path, monkeypatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "distributed", None)  # what a machine without the dask extra imports
    study = small_study(tmp_path / "study", stages=("simulate",))
    err = one_line(cli("pipeline", "--config", str(study), "--backend", "dask", "--store", str(store)), 2)
    assert "--backend dask needs the dask extra; fix: pip install -e '.[dask]'" in err and not store.exists()


def test_pipeline_and_gc_on_a_full_file_system_say_free_space(cli, small_disk, tmp_path) -> None:
    store = small_disk.path / "store"
    assert cli("simulate", *TINY, "--store", str(store)).exit_code == 0
    assert cli("simulate", *TINY, "--seed", "1", "--store", str(store)).exit_code == 0  # the first demos are no latest now
    (store / ".pipeline.lock").unlink(missing_ok=True)
    small_disk.fill(0)
    study = small_study(tmp_path / "study", stages=("simulate",))
    err = one_line(cli("pipeline", "--config", str(study), "--store", str(store)), 4)
    assert "No space left on device" in err and err.rstrip().endswith("or free space on its disk")
    result = cli("gc", "--store", str(store), "--json")  # gc frees space, so a full disk must not stop it
    assert result.exit_code == 0 and len(json.loads(result.stdout)["removed"]) == 1, result.stderr


def test_gc_dry_run_and_verify_work_on_a_read_only_store(cli, tmp_path) -> None:
    import shutil
    import subprocess

    source, mount = tmp_path / "store", tmp_path / "ro"
    assert cli("simulate", *TINY, "--store", str(source)).exit_code == 0
    shutil.rmtree(source / ".locks", ignore_errors=True)
    mount.mkdir()
    if subprocess.run(["mount", "--bind", str(source), str(mount)], capture_output=True).returncode != 0:
        pytest.skip("cannot bind-mount here (needs root and mount rights)")
    try:
        subprocess.run(["mount", "-o", "remount,bind,ro", str(mount)], check=True)
        for command in (("gc", "--dry-run"), ("verify",), ("ls",)):
            result = cli(*command, "--store", str(mount))
            assert result.exit_code == 0 and "Traceback" not in result.stderr, (command, result.stderr)
        err = one_line(cli("gc", "--store", str(mount)), 4)
        assert "Read-only file system" in err and err.rstrip().endswith("or mount this one writable")
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def test_ctrl_c_ends_the_console_script_at_once_with_130(monkeypatch, capsys) -> None:
    import os

    from midle_cli import cli as cli_module

    exits: list[int] = []

    def leave(code: int) -> None:  # os._exit: no teardown, no return
        exits.append(code)
        raise SystemExit(code)

    def interrupted() -> None:
        raise KeyboardInterrupt

    def handled() -> None:  # a command's own handler printed its line and exits 130
        raise SystemExit(130)

    monkeypatch.setattr(os, "_exit", leave)
    for app, message in ((interrupted, "midle: interrupted; nothing was published\n"), (handled, "")):
        monkeypatch.setattr(cli_module, "app", app)
        with pytest.raises(SystemExit):
            cli_module.main()
        assert exits.pop() == 130 and capsys.readouterr().err == message
