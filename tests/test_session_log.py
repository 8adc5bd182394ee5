"""The live sessions' logs: append-only, fsynced, torn tails dropped, runs told apart by their lock."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from midle_cli.artifacts import session_log
from midle_cli.artifacts.session_log import LogWriter, RunFolder, ended_runs, mark_published, published, read_session
from midle_cli.errors import InvalidInputError


def test_a_log_holds_its_records_in_order_and_is_fsynced_before_close_returns(tmp_path: Path,
                                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    synced: list[int] = []
    real = os.fsync
    monkeypatch.setattr(session_log.os, "fsync", lambda fd: (synced.append(fd), real(fd))[1])
    log = LogWriter(tmp_path / "s.jsonl")
    records = [{"e": "hello", "participant": "p"}] + [{"e": "step", "t": t, "x": [t / 3.0, -1e-300]} for t in range(50)]
    for record in records:
        log.append(record)
    log.close()
    assert synced  # close makes the log durable
    assert read_session(tmp_path / "s.jsonl").records == records  # floats come back bit for bit
    with pytest.raises(FileExistsError):
        LogWriter(tmp_path / "s.jsonl")  # a log is never overwritten


def test_a_torn_tail_is_dropped_and_a_changed_log_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "s.jsonl"
    path.write_text('{"e":"hello","participant":"p"}\n{"e":"step","t":0}\n{"e":"step","t"')
    found = read_session(path)
    assert [r["e"] for r in found.records] == ["hello", "step"] and found.torn == 1
    path.write_text('{"e":"hello","participant":"p"}\n\x00\x00\x00\n')  # a page lost with the power: zeros at the end
    assert read_session(path).torn == 1
    path.write_text('{"e":"hello","participant":"p"}\nnot json\n{"e":"step","t":0}\n')
    with pytest.raises(InvalidInputError, match=r"s.jsonl: line 2 is not a session record, and records follow it"):
        read_session(path)
    path.write_text('{"e":"step","t":0}\n')
    with pytest.raises(InvalidInputError, match="does not start with the session's hello record"):
        read_session(path)
    path.write_text("")
    assert read_session(path).records == []  # a session killed as it began: nothing to publish


def test_a_run_is_ended_once_its_lock_is_free_and_until_it_is_published(tmp_path: Path) -> None:
    run = RunFolder(tmp_path)
    sid, log = run.new_log()
    log.append({"e": "hello", "participant": "p"})
    log.close()
    assert sid == f"{run.path.name}-s001" and (run.path / f"{sid}.jsonl").exists()
    assert ended_runs(tmp_path) == []  # its server holds the lock
    run.release()
    assert ended_runs(tmp_path) == [run.path]
    mark_published(run.path, "0123456789abcdef")
    assert published(run.path) == "0123456789abcdef" and ended_runs(tmp_path) == []
