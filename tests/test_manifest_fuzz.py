"""Random manifests, mapping files and study files: each is read or refused with a MidleError, never anything else.

A manifest is fuzzed both as bytes (any edit is caught by the seal) and as a resealed object (an
attacker who recomputes the seal): a path that leaves the artifact is never opened, and a
manifest is either refused or lists files whose checks give a list of problems.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from midle_cli.artifacts import Store, inspect
from midle_cli.artifacts import manifest as mf
from midle_cli.errors import ArtifactError, MidleError, UsageError
from midle_cli.ingest import mapping as mapping_io
from midle_cli.pipeline import study as study_io

FUZZ = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(allow_nan=False, allow_infinity=False),
                    st.text(max_size=12))
VALUES = st.recursive(SCALARS, lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
                      max_leaves=12)
PATHS = st.one_of(st.sampled_from(["data/x.bin", "/etc/hostname", "../outside.bin", "data/../../outside.bin", "data//x.bin", ".",
                                   "manifest.json", "data\\x.bin", "C:/x", "data/x.bin\0", ""]), st.text(max_size=20))


def _store(root: Path) -> tuple[Store, Path, dict]:
    store = Store(root / "s")
    with store.writer("demos", "aaaa000000000001") as folder:
        (folder / "data").mkdir()
        (folder / "data/x.bin").write_bytes(b"hello")
        art, _ = store.publish(folder, kind="demos", id="aaaa000000000001", stage="t", config={}, inputs=[])
    (root / "outside.bin").write_bytes(b"outside")
    return store, art.path, art.manifest


def _checked(store: Store) -> None:
    """Every reading command's path: resolve, verify the store, gc's plan; only MidleErrors may come out."""
    try:
        art = store.resolve("demos", "aaaa000000000001")
        problems = store.verify(art)
        assert all(isinstance(p, str) and p for p in problems)
    except MidleError as exc:
        assert isinstance(exc, (ArtifactError, UsageError)) and str(exc)
    checked, problems = inspect.verify(store, None, None)
    assert all(isinstance(p, str) for p in problems)


@FUZZ
@given(key=st.sampled_from(["kind", "id", "files", "inputs", "raw_inputs", "config", "seed", "summary", "created", "extra"]),
       value=VALUES, path=PATHS)
def test_a_resealed_manifest_with_any_field_is_read_or_refused_and_leaves_nothing_opened_outside(key: str, value: object,
                                                                                                path: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        store, folder, manifest = _store(Path(tmp))
        edited = dict(manifest)
        edited[key] = value
        if key == "files":
            edited[key] = [{"path": path, "sha256": mf.sha256_file(Path(tmp) / "outside.bin"), "size": 7}]
        edited["seal"] = mf.seal(edited) if _serialisable(edited) else "0" * 64
        try:
            (folder / mf.MANIFEST).write_text(mf.canonical_json(edited))
        except (ValueError, TypeError):
            return
        _checked(store)
        if key == "files" and mf.bad_path(path) is not None:
            try:
                store.resolve("demos", "aaaa000000000001")
                raise AssertionError(f"a manifest listing {path!r} was accepted")
            except ArtifactError as exc:
                assert "lists files outside the artifact" in str(exc) or "does not follow" in str(exc)


def _serialisable(obj: object) -> bool:
    try:
        mf.canonical_json(obj)
    except (ValueError, TypeError):
        return False
    return True


@FUZZ
@given(data=st.binary(max_size=300), keep=st.integers(0, 400))
def test_manifest_bytes_cut_or_garbled_are_refused_with_an_artifact_error(data: bytes, keep: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        store, folder, _ = _store(Path(tmp))
        text = (folder / mf.MANIFEST).read_bytes()
        (folder / mf.MANIFEST).write_bytes(text[:keep] + data)
        try:
            mf.read(folder)
        except ArtifactError as exc:
            assert str(exc)
        _checked(store)


TOML_KEYS = st.sampled_from(["source", "signals", "limits", "units", "resample", "format", "time", "state", "command", "study", "chain",
                             "name", "stages", "task", "seed", "paths", "x"])
TOML_VALUES = st.one_of(st.integers(-(10**30), 10**30).map(str), st.floats(allow_nan=False).map(repr),
                        st.text(alphabet="abcxyz_.[]0123", max_size=10).map(json.dumps), st.sampled_from(
                            ["[1, 2]", '["t"]', "{ name = \"lunar-lander\" }", "true", "inf", "nan", '"site:ee"', "[[1], [2]]",
                             "[" * 60 + "]" * 60, "9" * 5000]))


@st.composite
def toml_texts(draw: st.DrawFn) -> str:
    lines = []
    for _ in range(draw(st.integers(0, 6))):
        kind = draw(st.sampled_from(["table", "array", "pair", "junk"]))
        if kind == "table":
            lines.append(f"[{draw(TOML_KEYS)}]")
        elif kind == "array":
            lines.append(f"[[{draw(TOML_KEYS)}]]")
        elif kind == "pair":
            lines.append(f"{draw(TOML_KEYS)} = {draw(TOML_VALUES)}")
        else:
            lines.append(draw(st.text(max_size=15)))
    return "\n".join(lines) + "\n"


@FUZZ
@given(text=toml_texts())
def test_random_mapping_files_are_read_or_refused_with_a_usage_error(text: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "map.toml"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        try:
            mapping_io.load(path)
        except MidleError as exc:
            assert exc.exit_code in (2, 3) and str(exc) and "\n" not in str(exc).strip()


@FUZZ
@given(text=toml_texts(), head=st.booleans())
def test_random_study_files_are_read_or_refused_with_a_usage_error(text: str, head: bool) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "study.toml"
        # raw text, not tests/studies.py: an unfinished chain table (no task yet) that the random text goes on inside
        prefix = '[study]\nname = "s"\n[[chain]]\nname = "c"\nstages = ["simulate"]\n' if head else ""
        path.write_text(prefix + text, encoding="utf-8", errors="surrogatepass")
        try:
            study_io.load(path)
        except MidleError as exc:
            assert exc.exit_code in (2, 3) and str(exc)
