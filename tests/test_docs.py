"""README.md and docs/: every relative link resolves, command pages hold no measured number, the README stays a front page.

The README's command blocks parse as midle commands (the slow test runs them); what the generated tables
hold is tests/test_readme_tables.py's.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import typer

from midle_cli.cli import app

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").rglob("*.md"))]
COMMAND_PAGES = sorted((ROOT / "docs" / "commands").glob("*.md"))
FENCE = re.compile(r"^(```|~~~)")
LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(([^()\s]+)(?:\s+\"[^\"]*\")?\)")
CODE_SPAN = re.compile(r"(`+)(?:(?!\n\s*\n).)+?\1", re.S)
GENERATED = re.compile(r"<!-- table (?P<name>[\w-]+) -->\n.*?<!-- /table (?P=name) -->", re.S)


def unfenced(text: str) -> list[str]:
    """A Markdown text's lines, those of fenced code blocks and generated tables blanked (so line numbers hold)."""
    text = GENERATED.sub(lambda m: "\n" * m.group(0).count("\n"), text)
    out, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line.lstrip()):
            fenced = not fenced
            out.append("")
        else:
            out.append("" if fenced else line)
    return out


def prose_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) of a Markdown text's prose: outside code blocks, generated tables and code spans (which may wrap)."""
    joined = CODE_SPAN.sub(lambda m: "\n" * m.group(0).count("\n"), "\n".join(unfenced(text)))
    return list(enumerate(joined.split("\n"), 1))


def slug(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped (not '-' or '_'), spaces as '-'."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a page, a repeated heading numbered on as GitHub does (x, x-1, x-2)."""
    seen: dict[str, int] = {}
    out = set()
    for line in unfenced(path.read_text(encoding="utf-8")):
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            base = slug(m.group(1))
            count = seen.get(base, 0)
            seen[base] = count + 1
            out.add(base if count == 0 else f"{base}-{count}")
    return out


def links(path: Path) -> list[tuple[int, str]]:
    """(line number, target) of every link and image of a page outside code."""
    return [(number, m.group(1)) for number, line in prose_lines(path.read_text(encoding="utf-8"))
            for m in LINK.finditer(line)]


def broken(path: Path, root: Path = ROOT) -> list[str]:
    """The page's relative links whose file does not exist or whose anchor is no heading of the target (paths shown from root)."""
    bad = []
    for number, target in links(path):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        file, _, anchor = target.partition("#")
        where = (path.parent / file).resolve() if file else path
        if not where.exists():
            bad.append(f"{path.relative_to(root)}:{number}: {target} (no such file)")
        elif anchor and where.suffix == ".md" and anchor not in anchors(where):
            bad.append(f"{path.relative_to(root)}:{number}: {target} (no heading '{anchor}' in {where.relative_to(root)})")
    return bad


@pytest.mark.parametrize("path", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(path: Path) -> None:
    assert not broken(path)


def test_the_link_check_sees_a_missing_file_and_a_missing_anchor(tmp_path: Path) -> None:
    (tmp_path / "a.md").write_text("# Top\n\n## The `x.y` setting: *here*\n\nsee [b](b.md), [c](c.md#nope), "
                                   "[here](#the-xy-setting-here), [web](https://example.org) and `[not](a link)`\n"
                                   "```\n[inside](code.md)\n```\n")
    (tmp_path / "c.md").write_text("# C\n## C\n")
    assert broken(tmp_path / "a.md", tmp_path) == ["a.md:5: b.md (no such file)", "a.md:5: c.md#nope (no heading 'nope' in c.md)"]
    assert anchors(tmp_path / "c.md") == {"c", "c-1"}


MEASURED = [
    (r"(?<![\w.])\d+\.\d+(?![\w.])", "a decimal"),
    (r"(?<![\w.])\d+(?:\.\d+)?\s*%", "a percentage"),
    (r"(?<![\w.])\d+(?:\.\d+)?(?:[x×](?!\w)|\s×(?!\s*\d))", "a ratio"),
    (r"(?<![\w.])\d+(?:\.\d+)?\s?(?:ns|µs|us|ms|s|sec|seconds?|min|minutes?|h|hours?|KB|MB|GB|KiB|MiB|GiB)\b", "a time or a size"),
]
"""What a measured number looks like in prose: a decimal, a percentage, a ratio ('1.05x'), a time or a size.

Counts ('50 epochs'), exit codes and names ('H1', 'v2.1') are not; values in code (fenced blocks, code spans:
settings, their defaults, commands) and rows of a settings table (a table whose first header cell is
'setting') are not prose.
"""


def measured_numbers(text: str) -> list[str]:
    """'line N: what, in "..."' for each measured-looking number of a page's prose."""
    found, settings_table = [], False
    for number, line in prose_lines(text):
        if line.startswith("|"):
            settings_table = settings_table or bool(re.match(r"^\|\s*setting\b", line))
            if settings_table:
                continue
        else:
            settings_table = False
        found += [f"line {number}: {what} in {line.strip()!r}" for pattern, what in MEASURED if re.search(pattern, line)]
    return found


@pytest.mark.parametrize("path", COMMAND_PAGES, ids=lambda p: p.name)
def test_no_command_page_holds_a_measured_number(path: Path) -> None:
    """Command pages say what a command does; what it achieves is measured in reproduction.md and performance.md."""
    assert not measured_numbers(path.read_text(encoding="utf-8"))


def test_the_measured_number_rule_on_probes() -> None:
    for sentence in ("the planner reached 1.05x the Oracle", "a fit took 3.5 s", "Active Teach falls 23 % below", "it peaked at 0.70 GB",
                     "402× faster than a loop", "an AUC of 6.17", "one epoch takes 36 s", "2.3 × faster"):
        assert measured_numbers(sentence), sentence
    for sentence in ("exit 3 names the file", "`--alpha 0.5` sets alpha", "50 epochs of 10 episodes", "the 2 × 2 design", "x_{t+1} and H1–H7",
                     "LeRobot v2.0, v2.1", "```\nreached 1.05x\n```", "| setting | default |\n|---|---|\n| `teach.mpc.step_size` | 0.1 |",
                     "<!-- table speed -->\n| a | 1.5 s |\n<!-- /table speed -->", "the sha256s of the files", "the `midle fit\n--epochs 0.5` run"):
        assert not measured_numbers(sentence), sentence
    assert measured_numbers("| setting | meaning |\n|---|---|\n| `a` | 1 |\n\n| b | 0.5 |") == ["line 5: a decimal in '| b | 0.5 |'"]


def test_the_readme_is_a_front_page() -> None:
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines; fix: move detail into docs/"
    long = [f"{n}: {len(line)}" for n, line in enumerate(lines, 1) if len(line) > 120]
    assert not long, f"README.md lines over 120 characters: {long}"


@pytest.mark.parametrize("path", PAGES[1:], ids=lambda p: str(p.relative_to(ROOT)))
def test_no_prose_line_of_the_docs_is_over_120_characters(path: Path) -> None:
    """Tables and code keep their lines; prose wraps, so that a page reads in a terminal and diffs stay small."""
    long = [n for n, line in enumerate(unfenced(path.read_text(encoding="utf-8")), 1) if len(line) > 120 and not line.startswith("|")]
    assert not long, f"{path.relative_to(ROOT)}: lines {long} are over 120 characters; fix: wrap them"


def block(name: str) -> list[list[str]]:
    """The commands of the README's ``<!-- name -->`` sh block, each split as a shell would (comments dropped)."""
    m = re.search(rf"<!-- {name} -->\n```sh\n(.*?)```\n<!-- /{name} -->", README.read_text(encoding="utf-8"), re.S)
    assert m is not None, f"README.md has no {name} block"
    return [shlex.split(line, comments=True) for line in m.group(1).splitlines() if line.strip()]


def parse(argv: list[str]) -> dict[str, object]:
    """The options a midle command line gives its command, as the CLI parses them (nothing runs)."""
    group = typer.main.get_command(app)
    ctx = group.make_context("midle", list(argv))
    command, rest = group, list(argv)
    while hasattr(command, "resolve_command"):
        name, command, rest = command.resolve_command(ctx, rest)
        ctx = command.make_context(name, rest, parent=ctx)
    return ctx.params


@pytest.mark.parametrize("name, count", [("quick-start", 6), ("own-data", 3)])
def test_the_readmes_command_blocks_are_midle_commands(name: str, count: int) -> None:
    commands = block(name)
    assert len(commands) == count and all(c[0] == "midle" for c in commands)
    for command in commands:
        parse(command[1:])  # an unknown command or option raises


@pytest.mark.slow
def test_the_readmes_command_blocks_run_in_order(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Both blocks, as a user types them, on a fresh store; the environment only shrinks sizes the commands leave unset."""
    from typer.testing import CliRunner

    monkeypatch.chdir(tmp_path)
    (tmp_path / "data").symlink_to(ROOT / "data")  # the README's paths are relative to a checkout
    env = {"MIDLE_STORE": str(tmp_path / "store"), "MIDLE_FIT__EPOCHS": "2", "MIDLE_FIT__RESPONSE_EPISODES": "2",
           "MIDLE_TEACH__TIMESTEPS": "256", "MIDLE_EVALUATE__SEEDS": "2", "MIDLE_EVALUATE__EPISODES": "1"}
    for command in block("quick-start") + block("own-data"):
        result = CliRunner().invoke(app, command[1:], env=env, catch_exceptions=False)
        assert result.exit_code == 0, (command, result.stderr)
    assert len(list((tmp_path / "store" / "report").glob("*/report.md"))) == 2
