"""What every `midle` command shares: the error handler, the store option, printing results and tables.

The error handler is the one place where a MidleError becomes a stderr line and an exit code.
Tables are rich tables on a terminal and plain aligned columns otherwise (pipes, files, cron).
"""

from __future__ import annotations

import functools
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import typer

from midle_cli.artifacts import Store
from midle_cli.errors import EXIT_INTERRUPTED, MidleError, one_line, require

F = TypeVar("F", bound=Callable[..., Any])

StoreOpt = typer.Option(None, "--store", help="Artifact store folder [env: MIDLE_STORE; default: data/store].")
JsonOpt = typer.Option(False, "--json", help="Print one JSON object on stdout.")


def errors(fn: F) -> F:
    """Turn MidleErrors and interrupts into one stderr line and the documented exit code."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except MidleError as exc:
            typer.echo(f"midle: error: {one_line(str(exc))}", err=True)
            raise typer.Exit(exc.exit_code) from None
        except KeyboardInterrupt:
            typer.echo("midle: interrupted; nothing was published", err=True)
            raise typer.Exit(EXIT_INTERRUPTED) from None

    return wrapper  # type: ignore[return-value]


class Commands(typer.Typer):
    """A Typer app whose every command leaves through ``errors``: a MidleError is one stderr line and its exit code."""

    def command(self, *args: Any, **kwargs: Any) -> Callable[[F], F]:
        """Register a command (Typer's arguments), its body wrapped by ``errors``."""
        register = super().command(*args, **kwargs)
        return lambda fn: register(errors(fn))


def open_store(path: Path | None) -> Store:
    """The store named by --store, else MIDLE_STORE, else data/store."""
    return Store(path or Path(os.environ.get("MIDLE_STORE") or "data/store"))


def check_non_negative(option: str, value: float | None) -> None:
    """A negative count or duration is a usage error naming the option."""
    require(value is None or value >= 0, option, ">= 0", value, f"give {option} 0 or more")


def shown(value: Any) -> str:
    """A value as a person reads it: floats to 4 significant digits, None as '-', lists of them likewise."""
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(shown(v) for v in value) + "]"
    return str(value)


def emit(payload: dict[str, Any], as_json: bool, text: str) -> None:
    """Print a command's result: JSON or a human line, on stdout."""
    typer.echo(json.dumps(payload, sort_keys=True) if as_json else text)


def plain_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """Rows as left-aligned columns under a header, two spaces apart, no trailing blanks."""
    widths = [max([len(h)] + [len(r[i]) for r in rows]) for i, h in enumerate(headers)]
    lines = [[h.ljust(w) for h, w in zip(headers, widths)]] + [[c.ljust(w) for c, w in zip(r, widths)] for r in rows]
    return "\n".join("  ".join(cells).rstrip() for cells in lines)


def print_table(headers: Sequence[str], rows: Sequence[Sequence[str]], title: str | None = None) -> None:
    """A table on stdout: rich on a terminal, plain columns otherwise (so scripts can cut and grep it)."""
    if not sys.stdout.isatty():
        if title:
            typer.echo(title)
        typer.echo(plain_table(headers, rows))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(*headers, title=title, title_justify="left", header_style="bold")
    for row in rows:
        table.add_row(*row)
    Console().print(table)
