"""CSV and JSON Lines logs: one file per episode, or an episode column.

CSV cells are read as text (the raw/ copy keeps every cell as written) and parsed as numbers
only for the mapped columns. JSON Lines records are objects; a reference is a key, a dotted
path into nested objects (``pose.position.x``), an entry of a list (``pos[0]``) or a whole list.
"""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from midle_cli.errors import InvalidInputError
from midle_cli.ingest import timebase
from midle_cli.ingest.mapping import SIGNALS, Mapping
from midle_cli.ingest.source import (
    MISSING,
    NON_NUMERIC,
    Clock,
    RawTable,
    ReadContext,
    ReadResult,
    Signal,
    SourceEpisode,
    check_rows,
    constants,
    joined,
    parse_numbers,
    parse_ref,
    select,
)

TIME_DEFAULTS = ("timestamp", "time", "t")
BATCH_ROWS = 65_536  # CSV rows held as Python lists at a time before they become Arrow strings
# one line with its ending, as a file opened with newline="" yields it (\n, \r\n or a lone \r), without copying the text
LINE = re.compile(r"[^\r\n]*(?:\r\n|\r|\n)|[^\r\n]+$")


class Table:
    """Rows of one file as a lookup of references to cell lists."""

    def __init__(self, path: Path, columns: dict[str, pa.ChunkedArray], records: list[Any] | None, bad: np.ndarray):
        self.path, self.columns, self.records, self.bad = path, columns, records, bad
        self.length = len(bad)

    def has(self, ref: str) -> bool:
        """Whether the reference names something in this file."""
        if self.records is None:
            return ref in self.columns
        return any(_lookup(r, ref)[0] for r in self.records if isinstance(r, dict))

    def cells(self, ref: str, rows: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """(N, k) numbers and statuses of one reference over some rows, and the entries' labels."""
        if self.records is None:
            values, status = parse_numbers(self.columns[ref].take(rows).to_pylist())
            return values[:, None], status[:, None], [ref]
        return _json_cells(self.records, rows, ref, where)

    def found(self) -> str:
        """The column or key names found, for messages."""
        if self.records is None:
            return ", ".join(self.columns) or "(none)"
        keys: dict[str, None] = {}
        for r in self.records[:200]:
            if isinstance(r, dict):
                keys.update(dict.fromkeys(_paths(r)))
        return ", ".join(list(keys)[:40]) or "(none)"


def _paths(obj: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for k, v in obj.items():
        out.append(prefix + k)
        if isinstance(v, dict):
            out += _paths(v, prefix + k + ".")
    return out


def _lookup(record: Any, ref: str) -> tuple[bool, Any]:
    if not isinstance(record, dict):
        return False, None
    if ref in record:
        return True, record[ref]
    node: Any = record
    for part in ref.split("."):
        if not isinstance(node, dict) or part not in node:
            return False, None
        node = node[part]
    return True, node


def _json_cells(records: list[Any], rows: np.ndarray, ref: str, where: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    parsed = parse_ref(ref)
    base = ref if any(_lookup(r, ref)[0] for r in records) else parsed.base
    width = next((len(v) for v in (_lookup(r, base)[1] for r in records) if isinstance(v, list)), 0)
    raw = [_lookup(records[i], base)[1] for i in rows]
    if width == 0:
        values, status = parse_numbers([v if not isinstance(v, (dict, list)) else "x" for v in raw])
        return values[:, None], status[:, None], [ref]
    idx = select(parsed if base != ref else parse_ref(base), width, None, where)
    values = np.full((len(raw), len(idx)), np.nan)
    status = np.full((len(raw), len(idx)), MISSING, dtype=np.int8)
    for i, v in enumerate(raw):
        if isinstance(v, list) and len(v) == width:
            row_values, row_status = parse_numbers([v[j] for j in idx])
            values[i], status[i] = row_values, row_status
        elif v is not None:
            status[i] = NON_NUMERIC
    return values, status, [f"{base}[{j}]" for j in idx]


def _read_text(path: Path) -> str:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InvalidInputError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InvalidInputError(f"{path}: not UTF-8 text (bad byte at offset {exc.start}); fix: save the log as UTF-8") from None
    if not text.strip():
        raise InvalidInputError(f"{path}: the file is empty; fix: give a log with a header and rows")
    return text


def _lines(path: Path) -> int:
    """How many lines a log has (a bound on its rows), counted in blocks without holding the file."""
    count, last = 0, b"\n"
    try:
        with open(path, "rb") as f:
            while block := f.read(1 << 20):
                count, last = count + block.count(b"\n"), block[-1:]
    except OSError as exc:
        raise InvalidInputError(f"{path}: cannot be read ({exc.strerror or exc}); fix: make it readable") from None
    return count + (last != b"\n")


def read_csv(path: Path, delimiter: str | None) -> tuple[Table, pa.Table]:
    """A CSV file as a Table and its raw text cells (held as Arrow strings, converted BATCH_ROWS rows at a time)."""
    text = _read_text(path)
    first = text[:1 << 16].splitlines()[0]
    delim = delimiter or max([",", ";", "\t", "|"], key=first.count)
    rows = csv.reader((m.group() for m in LINE.finditer(text)), delimiter=delim)
    try:
        header = next(rows)
        dupes = sorted({h for h in header if header.count(h) > 1})
        if dupes:
            raise InvalidInputError(f"{path}: column '{dupes[0]}' appears more than once in the header; fix: rename one of them")
        cells = _Cells(header)
        batch: list[list[str]] = []
        for row in rows:
            if row:
                batch.append(row)
            if len(batch) == BATCH_ROWS:
                cells.add(batch)
                batch = []
        cells.add(batch)
    except csv.Error as exc:
        raise InvalidInputError(f"{path}: not a readable CSV file ({exc}); fix: check the quoting and the delimiter") from None
    del text, rows  # the cells are Arrow strings now
    if not cells.length:
        raise InvalidInputError(f"{path}: has a header ({', '.join(header[:20])}) but no rows")
    bad = np.concatenate(cells.bad)
    columns = {h: pa.chunked_array(parts, pa.string()) for h, parts in cells.columns.items()}
    arrays = dict(columns)
    if (bad != "").any():
        extra = "_extra_fields"
        while extra in arrays:
            extra += "_"
        arrays[extra] = pa.chunked_array(cells.extra, pa.string())
    return Table(path, columns, None, bad), pa.table(arrays)


class _Cells:
    """A CSV body converted batch by batch: each column's Arrow chunks, the fields past the header's width, a reason per row."""

    def __init__(self, header: list[str]) -> None:
        self.width, self.length = len(header), 0
        self.columns: dict[str, list[pa.Array]] = {h: [] for h in header}
        self.extra: list[pa.Array] = []
        self.bad: list[np.ndarray] = []

    def add(self, batch: list[list[str]]) -> None:
        """Append a batch of rows (a row short of fields gets nulls, a longer one keeps the rest as JSON)."""
        if not batch and self.length:
            return
        for j, cells in enumerate(self.columns.values()):
            cells.append(pa.array([r[j] if j < len(r) else None for r in batch], type=pa.string()))
        self.extra.append(pa.array([json.dumps(r[self.width:]) if len(r) > self.width else None for r in batch], type=pa.string()))
        self.bad.append(np.array(["" if len(r) == self.width else "wrong_field_count" for r in batch], dtype=object))
        self.length += len(batch)


def read_jsonl(path: Path) -> tuple[Table, pa.Table]:
    """A JSON Lines file as a Table and its raw lines."""
    lines = _read_text(path).splitlines()
    records: list[Any] = []
    bad = []
    for line in lines:
        if not line.strip():
            records.append(None)
            bad.append("blank_line")
            continue
        try:
            record = json.loads(line)
        except (ValueError, RecursionError):  # not JSON, nested thousands deep, or an integer of over 4300 digits (as config files)
            record = None
        records.append(record)
        bad.append("" if isinstance(record, dict) else "invalid_json")
    if all(b for b in bad):
        raise InvalidInputError(f"{path}: no line is a JSON object; fix: give one JSON object per line")
    return Table(path, {}, records, np.array(bad, dtype=object)), pa.table({"line": pa.array(lines, type=pa.string())})


def read(paths: list[Path], fmt: str, mapping: Mapping, ctx: ReadContext) -> ReadResult:
    """Read CSV (fmt 'csv') or JSON Lines (fmt 'jsonl') files into source episodes."""
    episodes: list[SourceEpisode] = []
    raw: list[RawTable] = []
    check_rows(sum(_lines(path) for path in paths), ", ".join(str(p) for p in paths), "lines", ctx.max_rows)
    for k, path in enumerate(paths):
        table, raw_table = read_csv(path, mapping.options.get("delimiter")) if fmt == "csv" else read_jsonl(path)
        raw_name = f"{k:03d}-{path.stem}"
        raw.append(RawTable(raw_name, raw_table))
        episodes += _episodes(table, mapping, ctx, f"raw/{raw_name}.parquet")
    return ReadResult(episodes, raw, mapping.rate, [])


def _check_refs(table: Table, mapping: Mapping, time_ref: str | None) -> None:
    wanted = [("time", time_ref)] if time_ref else []
    wanted += [(k, getattr(mapping, k)) for k in ("episode", "participant", "condition") if getattr(mapping, k)]
    wanted += [(name, ref) for name in SIGNALS for ref in mapping.refs(name)]
    nested = table.records is not None
    missing = [f"{ref!r} ({what})" for what, ref in wanted
               if ref and not table.has(ref) and not (nested and table.has(parse_ref(ref).base))]
    if missing:
        kind = "columns" if table.records is None else "keys"
        raise InvalidInputError(
            f"{table.path}: the mapping ({mapping.where}) names {', '.join(missing)}, not in the file; {kind} found: {table.found()}; "
            f"fix: correct [signals]/[source] in the mapping"
        )
    if not mapping.refs("state") or not mapping.refs("command"):
        need = [s for s in ("state", "command") if not mapping.refs(s)]
        raise InvalidInputError(
            f"{table.path}: no mapping for {' and '.join(need)}; {'columns' if table.records is None else 'keys'} found: {table.found()}; "
            "fix: midle ingest --print-mapping-template --format csv > map.toml, edit it, pass --mapping map.toml"
        )


def _time_ref(table: Table, mapping: Mapping) -> str | None:
    if mapping.time or mapping.rate:
        return mapping.time
    found = next((c for c in TIME_DEFAULTS if table.has(c)), None)
    if found is None:
        raise InvalidInputError(
            f"{table.path}: no time column ({', '.join(TIME_DEFAULTS)} are not there; found: {table.found()}); "
            "fix: name it in [source] time, or give [source] rate in rows per second"
        )
    return found


def _episodes(table: Table, mapping: Mapping, ctx: ReadContext, raw_file: str) -> list[SourceEpisode]:
    time_ref = _time_ref(table, mapping)
    _check_refs(table, mapping, time_ref)
    all_rows = np.arange(table.length)
    if mapping.episode:
        keys = np.asarray([str(c) for c in _texts(table, mapping.episode, all_rows)], dtype=object)
        good = np.flatnonzero(table.bad == "")
        if len(good):  # a row the reader rejects stays with the episode of the row before it
            keys = keys[good[np.clip(np.searchsorted(good, all_rows, side="right") - 1, 0, None)]]
        groups = [(str(k), np.flatnonzero(keys == k)) for k in dict.fromkeys(keys.tolist())]
    else:
        groups = [(table.path.stem, all_rows)]
    fixed = constants(mapping, ctx.n, ctx.m)
    out = []
    for key, rows in groups:
        where = f"{table.path} episode {key}"
        if time_ref:
            t, _ = timebase.relative_seconds(_texts(table, time_ref, rows), mapping.time_unit)
        else:
            t = np.arange(len(rows)) / float(mapping.rate or 1.0)
        clock = Clock("", t, raw_file, rows, time_ref or "row", table.bad[rows])
        signals = {name: Signal(0, *joined(name, [table.cells(r, rows, where) for r in refs], mapping, ctx))
                   for name, refs in mapping.mapped()}
        who = _first(table, mapping.participant, rows) or ctx.participant
        cond = _first(table, mapping.condition, rows) or ctx.condition
        out.append(SourceEpisode(str(table.path), key, [clock], signals, fixed, who, cond, {}))
    return out


def _texts(table: Table, ref: str, rows: np.ndarray) -> list[Any]:
    if table.records is None:
        return table.columns[ref].take(rows).to_pylist()
    return [_lookup(table.records[i], ref)[1] for i in rows]


def _first(table: Table, ref: str | None, rows: np.ndarray) -> str:
    if not ref:
        return ""
    return next((str(v) for v in _texts(table, ref, rows) if v not in (None, "")), "")
