"""Random CSV content: ingest either publishes a consistent artifact or raises a MidleError, nothing else."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from midle_cli.artifacts import Store
from midle_cli.artifacts import demos as demos_io
from midle_cli.config import resolve
from midle_cli.errors import MidleError
from midle_cli.stages import ingest as stage

MAPPING = """
[source]
time = "t"
episode = "ep"
[signals]
state = ["x", "y"]
command = ["u"]
[limits]
command = [-5, 5]
"""

NAMES = st.sampled_from(["t", "ep", "x", "y", "u", "other", ""])
CELLS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-5, 5).map(str),
    st.sampled_from(["", "nan", "inf", "-inf", "abc", "1e400", " 0.5 ", '"1,2"', "a", "b"]),
    st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=4),
)


@st.composite
def csv_texts(draw: st.DrawFn) -> str:
    sensible = draw(st.booleans())
    header = draw(st.lists(NAMES, min_size=1, max_size=6, unique=True))
    if sensible:
        header = ["t", "ep", "x", "y", "u"]
    rows = draw(st.lists(st.lists(CELLS, min_size=0, max_size=len(header) + 1), max_size=25))
    if sensible:  # mostly sensible rows with a few bad cells
        n = draw(st.integers(2, 20))
        base = [[f"{0.1 * k + draw(st.sampled_from([0, 0, 0.05, -0.1]))}", draw(st.sampled_from(["a", "b"])),
                 str(k), "0", draw(st.sampled_from(["1", "1", "-2", "0.5", "nan", "9", ""]))] for k in range(n)]
        rows = base + rows[:3]
    sep = draw(st.sampled_from([",", ";", "\t"]))
    return "\n".join(sep.join(r) for r in [header, *rows]) + draw(st.sampled_from(["", "\n", "\r\n"]))


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(text=csv_texts(), fps=st.sampled_from([None, 5.0, 10.0, 33.0]))
def test_random_csv_either_publishes_a_consistent_artifact_or_raises_a_midle_error(text: str, fps: float | None) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "log.csv").write_text(text, encoding="utf-8", errors="surrogatepass")
        (root / "map.toml").write_text(MAPPING)
        flags = {"ingest.task": "lunar-lander", "ingest.mapping": str(root / "map.toml"), "ingest.fps": fps}
        try:
            result = stage.run(resolve("ingest", flags=flags, uses_learner=False, env={}), Store(root / "store"), paths=[root / "log.csv"])
        except MidleError:
            assert not (root / "store" / "demos").exists() or not any((root / "store" / "demos").iterdir())
            return
        folder = result.artifact.path
        data = demos_io.read(folder)
        s = result.summary
        assert s["rows_in"] == s["rows_used"] + s["rows_dropped"] and s["frames"] == data.num_frames == sum(data.episodes["length"])
        assert all(np.isfinite(data.frames[c]).all() for c in ("observation.state", "action", "action.executed"))
        assert np.abs(data.frames["action"]).max() <= 5
        quarantine = pq.read_table(folder / "meta/quarantine.parquet").to_pandas()
        assert len(quarantine) == sum(s["quarantine"].values())
        assert (quarantine.action == "dropped").sum() == s["rows_dropped"]
        assert not Store(root / "store").verify(result.artifact)
