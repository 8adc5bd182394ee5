"""The dependency arrows point one way and modules stay small (DESIGN.md section 6)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "midle_cli"
CORE = ["lq", "tasks", "learners.py", "rollout.py", "corrections.py", "model", "physics", "teaching", "planning"]
FORBIDDEN_IN_CORE = {"midle_cli.stages", "midle_cli.cli", "midle_cli.artifacts", "midle_cli.config", "midle_cli.pipeline", "typer", "rich",
                     "pyarrow", "pandas"}


def modules(*parts: str) -> list[Path]:
    out: list[Path] = []
    for part in parts:
        path = PACKAGE / part
        out += sorted(path.rglob("*.py")) if path.is_dir() else [path] if path.exists() else []
    return out


def imported(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


@pytest.mark.parametrize("path", modules(*CORE), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_core_imports_no_io_or_interface_layer(path: Path) -> None:
    bad = {n for n in imported(path) for f in FORBIDDEN_IN_CORE if n == f or n.startswith(f + ".")}
    assert not bad, f"{path.name} imports {bad}"
    tree = ast.parse(path.read_text())
    opens = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", None) == "open"]
    assert not opens, f"{path.name} opens files"


@pytest.mark.parametrize("path", modules("stages"), ids=lambda p: p.name)
def test_stages_never_import_the_cli(path: Path) -> None:
    assert not {n for n in imported(path) if n.startswith(("midle_cli.cli", "midle_cli.pipeline")) or n == "typer"}


@pytest.mark.parametrize("path", modules("pipeline", "artifacts"), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_the_pipeline_and_the_store_never_import_the_cli(path: Path) -> None:
    assert not {n for n in imported(path) if n.startswith("midle_cli.cli") or n in ("typer", "rich")}


@pytest.mark.parametrize("path", modules(""), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_modules_and_functions_stay_small(path: Path) -> None:
    lines = path.read_text().splitlines()
    assert len(lines) <= 600, f"{path.name} has {len(lines)} lines"
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            length = (node.end_lineno or node.lineno) - node.lineno + 1
            assert length <= 100, f"{path.name}:{node.lineno} {node.name} has {length} lines"


def test_no_grab_bag_modules() -> None:
    assert not [p for p in PACKAGE.rglob("*.py") if p.stem in {"utils", "helpers", "misc", "common_utils"}]


HEAVY = {"torch", "numpy", "pyarrow", "pandas", "scipy", "matplotlib", "stable_baselines3", "gymnasium", "mujoco", "statsmodels",
         "distributed", "dask", "numba"}
"""Libraries that take from a tenth of a second to seconds to import."""


def loaded_after(module: str) -> set[str]:
    """The heavy top-level packages a fresh interpreter holds after importing ``module``."""
    import subprocess
    import sys

    code = f"import sys, {module}; print(' '.join(sorted({{m.split('.')[0] for m in sys.modules}})))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return set(out.split()) & HEAVY


def test_the_cli_starts_without_the_numerical_libraries() -> None:
    # `midle --help`, `ls`, `show`, `config show` must start fast: none of them needs tensors or Parquet writers
    assert loaded_after("midle_cli.cli") == set()


def test_an_up_to_date_pipeline_loads_no_training_or_reporting_library() -> None:
    # planning a study and finding its steps up to date needs the tasks (torch) and manifests, not SB3, matplotlib or scipy
    assert loaded_after("midle_cli.pipeline") <= {"torch", "numpy", "pyarrow"}
