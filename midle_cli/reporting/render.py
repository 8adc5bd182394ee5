"""report.md, a self-contained report.html (figures inlined as base64 PNG), and the terminal table."""

from __future__ import annotations

import base64
import html
from pathlib import Path
from typing import Any

from rich.table import Table

from midle_cli.reporting.document import Block, blocks, effect_text, fmt, spread_text

STYLE = """body{font-family:system-ui,-apple-system,Segoe UI,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:0.8em 0;font-size:0.9em}th,td{border:1px solid #ccc;padding:0.25em 0.6em;text-align:left}
th{background:#f3f3f3}figure{margin:1.2em 0}img{max-width:100%}figcaption{font-size:0.9em;color:#444;max-width:900px}
.supported{color:#1a7f37;font-weight:600}.not-supported{color:#b42318;font-weight:600}.not-testable{color:#6e6e6e}"""


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _md_block(b: Block) -> str:
    if b.kind == "heading":
        return f"{'#' * b.level} {b.text}"
    if b.kind == "text":
        return b.text
    if b.kind == "list":
        return "\n".join(f"- {row[0]}" for row in b.rows)
    if b.kind == "table":
        head, *body = b.rows
        lines = ["| " + " | ".join(_md_cell(c) for c in head) + " |", "|" + "---|" * len(head)]
        return "\n".join(lines + ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in body])
    assert b.figure is not None
    return f"![{b.figure.title}]({b.figure.file})\n\n*{b.figure.title}.* {b.figure.caption}"


def markdown(stats: dict[str, Any]) -> str:
    """report.md: the document with figures linked from figures/."""
    return "\n\n".join(_md_block(b) for b in blocks(stats)) + "\n"


def _inline(text: str) -> str:
    """Escape, then turn **bold** pairs into <strong>."""
    parts = html.escape(text).split("**")
    return "".join(f"<strong>{p}</strong>" if i % 2 else p for i, p in enumerate(parts))


def _verdict_cell(text: str) -> str:
    if text in ("supported", "not supported", "not testable"):
        return f'<span class="{text.replace(" ", "-")}">{html.escape(text)}</span>'
    return _inline(text)


def _html_block(b: Block, folder: Path) -> str:
    if b.kind == "heading":
        return f"<h{b.level}>{html.escape(b.text)}</h{b.level}>"
    if b.kind == "text":
        return f"<p>{_inline(b.text)}</p>"
    if b.kind == "list":
        return "<ul>" + "".join(f"<li>{_inline(row[0])}</li>" for row in b.rows) + "</ul>"
    if b.kind == "table":
        head, *body = b.rows
        rows = "".join("<tr>" + "".join(f"<td>{_verdict_cell(c)}</td>" for c in row) + "</tr>" for row in body)
        return "<table><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in head) + f"</tr>{rows}</table>"
    assert b.figure is not None
    data = base64.b64encode((folder / b.figure.file).read_bytes()).decode("ascii")
    return (f'<figure><img alt="{html.escape(b.figure.title)}" src="data:image/png;base64,{data}">'
            f"<figcaption><strong>{html.escape(b.figure.title)}.</strong> {html.escape(b.figure.caption)}</figcaption></figure>")


def html_page(stats: dict[str, Any], folder: Path) -> str:
    """report.html: one file, figures embedded, no external resources."""
    body = "\n".join(_html_block(b, folder) for b in blocks(stats))
    title = html.escape(f"midle report {stats['id']}")
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{title}</title><style>{STYLE}</style></head>'
            f"<body>\n{body}\n</body></html>\n")


def terminal_table(stats: dict[str, Any]) -> Table:
    """A compact table of the verdicts and key numbers for the terminal."""
    table = Table(title=f"midle report {stats['id']}", show_lines=False)
    for column in ("", "verdict", "met", "first test (or why not testable)", "effect [95% CI]", "p", "n"):
        table.add_column(column, overflow="fold")
    styles = {"supported": "green", "not supported": "red", "not testable": "dim"}
    for h in stats["hypotheses"]:
        met = f"{sum(bool(c['passed']) for c in h['checks'])}/{len(h['checks'])}" if h["checks"] else "—"
        test = h["tests"][0]["name"] if h["tests"] else _short(h["reason"])
        each = h.get("per_evaluation")
        alone = f" (alone: {sum(e['verdict'] == 'supported' for e in each)}/{len(each)} supported)" if each else ""
        table.add_row(h["id"], f"[{styles[h['verdict']]}]{h['verdict']}[/]{alone}", met, test, effect_text(h["effect"]), fmt(h["p_value"], 3),
                      fmt(h["n"]))
        ratio = next((c for c in h["checks"] if c["name"].endswith("/ mean(oracle) of theta_error_auc")), None)
        if ratio is not None and h.get("oracle_spread"):  # a ratio to the Oracle, and how much the Oracle moves on its own
            table.caption = f"{h['id']}: {ratio['name']} = {fmt(ratio['value'], 3)}; the Oracle's own {spread_text(h['oracle_spread'])}"
    return table


def _short(text: str, width: int = 56) -> str:
    first = text.split(";")[0]
    return first if len(first) <= width else first[: width - 1].rstrip() + "…"
