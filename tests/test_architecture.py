"""The dependency arrows point one way and modules stay small: the rules docs/architecture.md states, checked."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "midle_cli"
CORE = ["lq", "tasks", "learners", "rollout.py", "corrections.py", "model", "physics", "teaching", "planning"]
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


SHARED_BY_STAGES = {"common", "baseline_robots"}
"""Modules of stages/ that are not a stage: what stages share (the baselines' robots: evaluate and simulate --policy)."""
STAGE_MODULES = sorted(p.stem for p in modules("stages") if p.stem not in SHARED_BY_STAGES | {"__init__"})


def stage_modules_named(names: set[str]) -> set[str]:
    """The stage modules among imported names (`midle_cli.stages.fit`, or `midle_cli.stages` with the name of one)."""
    return {n for n in names if n.removeprefix("midle_cli.stages.") in STAGE_MODULES}


def imported_from(path: Path, module: str) -> set[str]:
    """Names imported with `from <module> import ...`."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module == module:
            names |= {a.name for a in node.names}
    return names


@pytest.mark.parametrize("path", modules("stages"), ids=lambda p: p.name)
def test_stages_never_import_a_sibling_stage(path: Path) -> None:
    """A stage reads another stage's output through artifacts/, so no stage module imports another one."""
    siblings = stage_modules_named(imported(path)) | (imported_from(path, "midle_cli.stages") & set(STAGE_MODULES))
    assert not siblings - {path.stem}, f"{path.name} imports the stage module(s) {siblings - {path.stem}}"


def test_the_sibling_rule_sees_both_import_forms(tmp_path: Path) -> None:
    source = tmp_path / "probe.py"
    source.write_text("from midle_cli.stages.teach import run\nfrom midle_cli.stages import fit, common\n")
    assert stage_modules_named(imported(source)) == {"midle_cli.stages.teach"}
    assert imported_from(source, "midle_cli.stages") & set(STAGE_MODULES) == {"fit"}


def stage_config_classes() -> set[str]:
    """Names of the stage config classes defined in config.py (read from its source)."""
    tree = ast.parse((PACKAGE / "config.py").read_text())
    return {n.name for n in tree.body if isinstance(n, ast.ClassDef) and n.name.endswith("Config")} | {"STAGE_CONFIGS"}


@pytest.mark.parametrize("path", modules("reporting"), ids=lambda p: p.name)
def test_reporting_never_imports_the_stage_configs(path: Path) -> None:
    """reporting/ takes what it draws as arguments, so a stage's settings can change without touching it."""
    assert "ReportConfig" in stage_config_classes()
    bad = imported_from(path, "midle_cli.config") & stage_config_classes()
    assert not bad, f"{path.name} imports {bad} from config.py"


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


def annotations(path: Path) -> list[ast.expr]:
    """Every parameter and return annotation of the functions in a module."""
    out: list[ast.expr] = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            args = node.args.posonlyargs + node.args.args + node.args.kwonlyargs
            out += [a.annotation for a in args if a.annotation is not None] + ([node.returns] if node.returns else [])
    return out


def settings_typed_loosely(path: Path) -> list[str]:
    """Annotations that leave a stage's settings untyped: a bare `Resolved`, `Resolved[Any]`, or a `cfg` parameter typed Any."""
    bad = [ast.unparse(a) for a in annotations(path) for n in ast.walk(a)
           if isinstance(n, ast.Name) and n.id == "Resolved" and not any(isinstance(s, ast.Subscript) and s.value is n for s in ast.walk(a))]
    bad += [ast.unparse(a) for a in annotations(path) if isinstance(a, ast.Subscript) and ast.unparse(a.value) == "Resolved"
            and ast.unparse(a.slice) == "Any"]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            bad += [f"{a.arg}: Any" for a in node.args.args + node.args.kwonlyargs
                    if a.arg == "cfg" and a.annotation is not None and ast.unparse(a.annotation) == "Any"]
    return bad


@pytest.mark.parametrize("path", modules("stages", "pipeline"), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_a_stages_settings_are_typed_by_its_config_class(path: Path) -> None:
    assert not settings_typed_loosely(path), f"{path.name}: {settings_typed_loosely(path)}"


def test_the_settings_check_sees_loose_types(tmp_path: Path) -> None:
    probe = tmp_path / "probe.py"
    probe.write_text("def a(r: Resolved) -> None: ...\ndef b(r: Resolved[Any]) -> None: ...\ndef c(cfg: Any) -> None: ...\n"
                     "def d(r: Resolved[FitConfig], cfg: FitConfig) -> Resolved[FitConfig]: ...\n")
    assert settings_typed_loosely(probe) == ["Resolved", "Resolved[Any]", "cfg: Any"]


STAGE_NAMES = ("simulate", "ingest", "fit", "teach", "evaluate", "report")
"""The stages with a config class of their own (config.STAGE_CONFIGS)."""


def test_the_stage_names_are_the_config_classes_stages() -> None:
    from midle_cli.config import STAGE_CONFIGS

    assert tuple(STAGE_CONFIGS) == STAGE_NAMES


@pytest.mark.parametrize("name", STAGE_MODULES)
def test_each_stage_resolves_its_settings_in_one_place(name: str) -> None:
    """Every stage with settings has one `resolve_settings`; the CLI and the pipeline call it instead of resolving themselves."""
    tree = ast.parse((PACKAGE / "stages" / f"{name}.py").read_text())
    defined = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    stage = [n.value.value for n in tree.body if isinstance(n, ast.Assign) and isinstance(n.value, ast.Constant)
             for t in n.targets if isinstance(t, ast.Name) and t.id == "STAGE"]
    has_settings = bool(stage) and stage[0] in STAGE_NAMES
    assert ("resolve_settings" in defined) == has_settings, name
    for caller in ("cli.py", "pipeline/steps.py"):
        called = {n.func.id for n in ast.walk(ast.parse((PACKAGE / caller).read_text()))
                  if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
        assert "resolve_stage" not in called, caller
    assert "resolve" not in imported_from(PACKAGE / "pipeline" / "steps.py", "midle_cli.config")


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


@pytest.mark.slow  # a whole study or a process of its own: seconds each, `make test-slow`
def test_an_up_to_date_pipeline_loads_no_training_or_reporting_library() -> None:
    # planning a study and finding its steps up to date needs the tasks (torch) and manifests, not SB3, matplotlib or scipy
    assert loaded_after("midle_cli.pipeline") <= {"torch", "numpy", "pyarrow"}


def test_the_documented_layout_names_every_folder_and_module() -> None:
    """docs/architecture.md's 'Code layout' names every package folder and top-level module, so a new one gets its place on the map."""
    page = (PACKAGE.parent / "docs" / "architecture.md").read_text()
    layout = page.split("## Code layout", 1)[1].split("\n## ", 1)[0]
    places = [f"{p.name}/" for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()]
    places += [p.name for p in PACKAGE.glob("*.py") if p.stem not in ("__init__", "__main__")]
    missing = sorted(p for p in places if f"`{p}`" not in layout)
    assert not missing, f"docs/architecture.md 'Code layout' does not name {missing}"


def module_name(path: Path, root: Path = PACKAGE) -> str:
    """The dotted name of a file of the package at ``root`` (a package's __init__.py is the package)."""
    parts = path.relative_to(root.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(root: Path = PACKAGE) -> dict[str, set[str]]:
    """{module: the package's modules it imports}, from every import statement wherever it stands (lazy and TYPE_CHECKING ones
    too). ``from pkg import name`` counts as importing ``pkg.name`` where that is a module, else ``pkg``; a module importing
    its own package's __init__ (which runs anyway) does not count."""
    files = {module_name(p, root): p for p in sorted(root.rglob("*.py"))}

    def owner(name: str) -> str | None:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    head = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(head + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names]
            else:
                continue
            found |= {t for t in map(owner, targets) if t and t != name and not name.startswith(t + ".")}
        graph[name] = found
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected groups of more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on.add(root)
        while work:
            v, edges = work[-1]
            w = next(edges, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                group = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    group.append(w)
                    if w == v:
                        break
                if len(group) > 1:
                    out.append(sorted(group))
    return out


def test_no_two_files_of_the_package_import_each_other_even_indirectly() -> None:
    cycles = import_cycles(import_graph())
    assert not cycles, f"import loops: {cycles}"


def test_the_loop_check_sees_a_lazy_loop(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg import b\n")
    (pkg / "b.py").write_text("def f():\n    from pkg.c import g\n")
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.a import x\n")
    (pkg / "d.py").write_text("import pkg\nfrom . import a\n")
    assert import_cycles(import_graph(pkg)) == [["pkg.a", "pkg.b", "pkg.c"]]
