"""HDF5 recordings: the robomimic layout and raw robosuite ``demo.hdf5`` files.

robomimic: ``data/demo_N/{actions, states, rewards, dones, obs/*, next_obs/*}`` with the
attribute ``data.env_args`` (JSON; ``env_kwargs.control_freq``) and ``model_file`` per demo.
Raw robosuite: ``data/demo_N/{states, actions}`` (older files: ``joint_velocities``,
``right_dpos``, ...) with ``data.env`` / ``data.env_info`` and ``model_file`` (the MJCF text or a
file in ``models/`` beside the recording). References name datasets relative to a demo group
(``obs/robot0_eef_pos``, ``actions[0:3]``, ``states[0]``); ``site:NAME`` replays ``states``
through ``model_file`` with MuJoCo and gives that site's world position. Defaults: time from
``control_freq`` (else ``states[0]``, the simulator's clock), state ``obs/robot0_eef_pos``,
command ``actions[0:m]``.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from midle_cli.errors import InvalidInputError
from midle_cli.ingest import contain, replay, timebase
from midle_cli.ingest.mapping import Mapping
from midle_cli.ingest.source import (
    Clock,
    RawTable,
    ReadContext,
    ReadResult,
    Signal,
    SourceEpisode,
    check_rows,
    constants,
    parse_ref,
    select,
    shape_signal,
)

SITE = "site:"


def _natural(name: str) -> tuple[Any, ...]:
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name))


def _env(attrs: Any) -> dict[str, Any]:
    for key in ("env_args", "env_info"):
        if key in attrs:
            try:
                value = json.loads(attrs[key])
            except (TypeError, ValueError):
                continue
            if isinstance(value, dict):
                return {**value, **(value.get("env_kwargs") or {})}
    return {}


def _datasets(group: Any, prefix: str = "") -> dict[str, Any]:
    import h5py

    out = {}
    for key in group:
        item = group[key]
        if isinstance(item, h5py.Dataset):
            out[prefix + key] = item
        elif isinstance(item, h5py.Group):
            out.update(_datasets(item, prefix + key + "/"))
    return out


def _load(ds: Any, where: str) -> np.ndarray:
    try:
        return np.asarray(ds[()])
    except (OSError, ValueError, KeyError) as exc:
        raise InvalidInputError(f"{where}: dataset {ds.name} cannot be read ({exc}); the file is truncated or damaged") from None


def _column(values: np.ndarray, length: int) -> pa.Array:
    flat = values.reshape(len(values), -1)
    mask = np.arange(length) >= len(values)
    padded = np.zeros((length, flat.shape[1]), dtype=flat.dtype)
    padded[: len(values)] = flat
    if values.ndim == 1:
        return pa.array(padded[:, 0], mask=mask)
    if flat.shape[1] == 0:  # an empty per-step field (robosuite 0.1 left_dpos of a one-armed robot)
        return pa.array([None if masked else [] for masked in mask], type=pa.list_(pa.from_numpy_dtype(flat.dtype)))
    return pa.FixedSizeListArray.from_arrays(pa.array(padded.reshape(-1)), flat.shape[1], mask=pa.array(mask))


def _raw_tables(f: Any, demos: list[str], where: str) -> tuple[pa.Table, pa.Table, pa.Table | None, dict[str, int]]:
    """Every dataset of every demo (one row per step), every attribute, the dtypes where demos differ; each demo's first row."""
    loaded = {demo: {k: _load(ds, f"{where} {demo}") for k, ds in _datasets(f["data"][demo]).items() if ds.shape} for demo in demos}
    names, dtypes = _unified(loaded)
    tables, offsets, row = [], {}, 0
    for demo in demos:
        data = loaded[demo]
        length = max((len(v) for v in data.values()), default=0)
        cols = {"demo": pa.array([demo] * length, pa.string()), "step": pa.array(np.arange(length))}
        cols.update({names[demo][k]: _column(v.astype(dtypes.get(k, v.dtype), copy=False), length) for k, v in data.items()})
        tables.append(pa.table(cols))
        offsets[demo] = row
        row += length
    attrs: dict[str, list[str]] = {"group": [], "key": [], "value": []}

    def visit(name: str, obj: Any) -> None:
        for key, value in obj.attrs.items():
            attrs["group"].append(name)
            attrs["key"].append(key)
            attrs["value"].append(value if isinstance(value, str) else json.dumps(np.asarray(value).tolist()))

    visit("/", f)
    f.visititems(visit)
    mixed = sorted({k for k in dtypes} | {k for demo in demos for k, n in names[demo].items() if n != k})
    stored = None if not mixed else pa.table({
        "demo": [d for d in demos for k in mixed if k in loaded[d]], "dataset": [k for d in demos for k in mixed if k in loaded[d]],
        "dtype": [str(loaded[d][k].dtype) for d in demos for k in mixed if k in loaded[d]],
        "column": [names[d][k] for d in demos for k in mixed if k in loaded[d]],
    })
    return pa.concat_tables(tables, promote_options="default"), pa.table(attrs), stored, offsets


def _unified(loaded: dict[str, dict[str, np.ndarray]]) -> tuple[dict[str, dict[str, str]], dict[str, np.dtype]]:
    """Column names and common dtypes for datasets whose dtype or width differs between demos, without losing a value.

    A dataset becomes one column of the common dtype when every demo's values survive the round trip (float32 in some
    demos, float64 in others); otherwise each variant gets a column of its own, ``name@dtype(shape)``.
    """
    variants: dict[str, set[tuple[str, tuple[int, ...]]]] = {}
    for data in loaded.values():
        for k, v in data.items():
            variants.setdefault(k, set()).add((v.dtype.str, v.shape[1:]))
    dtypes: dict[str, np.dtype] = {}
    split: set[str] = set()
    for k, kinds in variants.items():
        if len(kinds) == 1:
            continue
        shapes = {shape for _, shape in kinds}
        numeric = all(np.dtype(d).kind in "biuf" for d, _ in kinds)  # text and numbers never share a column
        common = np.result_type(*(np.dtype(d) for d, _ in kinds)) if numeric else None
        values = [data[k] for data in loaded.values() if k in data]
        if len(shapes) == 1 and common is not None and all(_exact(v, common) for v in values):
            dtypes[k] = common
        else:
            split.add(k)
    names = {demo: {k: (f"{k}@{v.dtype}{v.shape[1:]}" if k in split else k) for k, v in data.items()} for demo, data in loaded.items()}
    return names, dtypes


def _exact(values: np.ndarray, dtype: np.dtype) -> bool:
    """Whether ``values`` cast to ``dtype`` and back are the same values (NaN for NaN)."""
    try:
        back = values.astype(dtype).astype(values.dtype)
    except (TypeError, ValueError, OverflowError):
        return False
    return bool(np.array_equal(back, values, equal_nan=values.dtype.kind in "fc"))


def read(paths: list[Path], fmt: str, mapping: Mapping, ctx: ReadContext) -> ReadResult:
    """Read HDF5 recordings into source episodes (one per demo group), refused before reading past ``ctx.max_rows`` steps."""
    episodes: list[SourceEpisode] = []
    raw: list[RawTable] = []
    rates, warnings = [], []
    check_rows(sum(_steps(path) for path in paths), ", ".join(str(p) for p in paths), "steps in data/demo_*", ctx.max_rows)
    for k, path in enumerate(paths):
        with _open(path) as f:
            group, demos = _demos(f, path)
            env = _env(group.attrs)
            rate = mapping.rate or _control_freq(path, env)
            first = _datasets(group[demos[0]])
            m = mapping.with_defaults(
                time=None if rate else ("states[0]" if "states" in first else None),
                state="obs/robot0_eef_pos" if "obs/robot0_eef_pos" in first else None,
                command=f"actions[0:{ctx.m}]" if "actions" in first else None,
            )
            data_t, attrs_t, dtypes_t, offsets = _raw_tables(f, demos, str(path))
            name = f"{k:03d}-{path.stem}"
            raw += [RawTable(name, data_t), RawTable(name + "-attrs", attrs_t)]
            if dtypes_t is not None:  # the dtype each demo stored, where demos differ (the column holds the common one)
                raw.append(RawTable(name + "-dtypes", dtypes_t))
            for demo in demos:
                episode, note = _episode(path, group[demo], demo, m, rate, ctx, f"raw/{name}.parquet", offsets[demo])
                episodes.append(episode)
                if note and note not in warnings:
                    warnings.append(note)
            rates.append(rate)
    rate = rates[0] if rates and all(r == rates[0] for r in rates) else None
    return ReadResult(episodes, raw, rate, warnings)


def _open(path: Path) -> Any:
    import h5py

    try:
        return h5py.File(path, "r")
    except OSError as exc:
        problem = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InvalidInputError(f"{path}: not a readable HDF5 file ({problem}); the file is truncated or damaged") from None


def _demos(f: Any, path: Path) -> tuple[Any, list[str]]:
    """The file's data group and its demo groups in natural order (demo_2 before demo_10)."""
    import h5py

    group = f.get("data")
    demos = sorted((d for d in group if isinstance(group[d], h5py.Group)), key=_natural) if isinstance(group, h5py.Group) else []
    if not demos:
        raise InvalidInputError(f"{path}: no data/demo_N groups; fix: give a robomimic or robosuite recording (data/demo_1/...)")
    return group, demos


def _steps(path: Path) -> int:
    """A recording's rows from its datasets' shapes alone (no data read): each demo's longest dataset, summed."""
    with _open(path) as f:
        group, demos = _demos(f, path)
        try:
            return sum(max((ds.shape[0] for ds in _datasets(group[d]).values() if ds.shape), default=0) for d in demos)
        except (OSError, KeyError, ValueError) as exc:
            raise InvalidInputError(f"{path}: its datasets cannot be listed ({exc}); the file is truncated or damaged") from None


def _control_freq(path: Path, env: dict[str, Any]) -> float | None:
    """The recording's control rate from ``env_args`` (Hz), or None when it declares none."""
    value = env.get("control_freq")
    if value is None or value == "":
        return None
    try:
        rate = float(value)
    except (TypeError, ValueError):
        rate = math.nan
    if not (math.isfinite(rate) and rate > 0):
        raise InvalidInputError(f"{path}: env_args control_freq must be a positive number of Hz, got {value!r}; "
                                "fix: give the rate in the mapping, e.g. [source] rate = 20")
    return rate


def _values(path: Path, g: Any, demo: str, ref: str, ctx: ReadContext, where: str) -> tuple[np.ndarray, list[str]]:
    if ref.startswith(SITE):
        return _replay(path, g, demo, ref[len(SITE):], ctx, where), [f"{ref}.{a}" for a in "xyz"]
    datasets = _datasets(g)
    parsed = parse_ref(ref)
    base = ref if ref in datasets else parsed.base
    if base not in datasets:
        hint = "" if "obs/robot0_eef_pos" in datasets or "states" not in datasets else \
            "; the end-effector position is not stored: map state = 'site:NAME' to replay states"
        raise InvalidInputError(f"{where}: the mapping names '{ref}', not a dataset of {demo}; datasets: {', '.join(datasets)}{hint}")
    loaded = _load(datasets[base], where)
    try:
        values = loaded.astype(np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{where}: dataset {base} of {demo} is not numeric ({loaded.dtype}); "
                                "fix: map a numeric dataset in the mapping's [signals] / [source] time") from None
    values = values.reshape(len(values), -1)
    idx = select(parsed if base != ref else parse_ref(base), values.shape[1], None, where)
    return values[:, idx], [f"{base}[{i}]" for i in idx]


def _model_xml(path: Path, g: Any, demo: str, where: str) -> str:
    """The demo's MJCF text: the model_file attribute itself, or the file it names in models/ beside the recording."""
    xml = g.attrs["model_file"]
    xml = xml.decode() if isinstance(xml, bytes) else str(xml)
    if xml.lstrip().startswith("<"):
        return xml
    found = model_path(path, xml)
    if found is None:
        raise InvalidInputError(f"{where}: model_file '{xml}' of {demo} names a path outside {path.parent / 'models'} "
                                "(absolute, '..' or a symlink out); nothing was read; fix: put the file in models/ and name it relative to it")
    if not found.is_file():
        raise InvalidInputError(f"{where}: model_file '{xml}' of {demo} is not at {found}; fix: put it there")
    return found.read_text(encoding="utf-8")


def model_path(path: Path, name: str) -> Path | None:
    """Where a recording's model_file name points: in ``models/`` beside it (a bare name also beside it); None when it leaves."""
    in_models = contain.safe_join(path.parent / "models", name)
    if in_models is not None and in_models.is_file():
        return in_models
    if Path(name).name == name:  # a bare file name may also sit beside the recording
        beside = contain.safe_join(path.parent, name)
        if beside is not None and beside.is_file():
            return beside
    return in_models


def _replay(path: Path, g: Any, demo: str, site: str, ctx: ReadContext, where: str) -> np.ndarray:
    if "states" not in g or "model_file" not in g.attrs:
        raise InvalidInputError(f"{where}: replaying site '{site}' needs the demo's states and its model_file attribute; "
                                f"{demo} lacks them")
    model = replay.model(_model_xml(path, g, demo, where), Path(ctx.assets) if ctx.assets else None, f"{where} {demo}")
    return replay.site_positions(model, _load(g["states"], where).astype(np.float64), site, f"{where} {demo}")


def _site_hint(path: Path, g: Any, demo: str, ctx: ReadContext, where: str) -> str:
    if "states" not in g or "model_file" not in g.attrs:
        return ""
    try:
        model = replay.model(_model_xml(path, g, demo, where), Path(ctx.assets) if ctx.assets else None, where)
    except InvalidInputError:
        return "; the end-effector position is not stored: map state = 'site:NAME' to replay states"
    sites = ", ".join(n for n in replay.site_names(model) if n)[:300]
    return f"; the end-effector position is not stored: map state = 'site:NAME' to replay states (sites: {sites})"


def _episode(
    path: Path, g: Any, demo: str, m: Mapping, rate: float | None, ctx: ReadContext, raw_file: str, offset: int
) -> tuple[SourceEpisode, str | None]:
    """One demo group as a source episode: a clock per time reference, each signal on its own; and a note on alignment."""
    where = f"{path} (mapping {m.where})"
    signals: dict[str, tuple[np.ndarray, list[str], str]] = {}
    for name, refs in m.mapped():
        parts = [_values(path, g, demo, r, ctx, where) for r in refs]
        _same_length(where, demo, f"the references of {name}", {r: len(p[0]) for r, p in zip(refs, parts)}, name)
        values = np.concatenate([p[0] for p in parts], 1)
        signals[name] = (values, [label for p in parts for label in p[1]], refs[0])
    for need in ("state", "command"):
        if need not in signals:
            hint = _site_hint(path, g, demo, ctx, where) if need == "state" else ""
            raise InvalidInputError(f"{where}: no {need} for {demo}; fix: map [signals] {need} (datasets: {', '.join(_datasets(g))}){hint}")
    times: list[str | None] = [None, *sorted({t for t in (m.spec(name).time for name in signals) if t})]
    raw_times: dict[str | None, np.ndarray] = {ref: _time_values(g, demo, ref, where) for ref in times if ref}
    if m.time:
        raw_times[None] = _time_values(g, demo, m.time, where)
    steps_clock = not m.time and any(m.spec(name).time is None for name in signals)
    origins = [timebase.relative_seconds(v, m.time_unit)[1] for v in raw_times.values() if len(v)]
    origin = min((o for o in origins if o is not None), default=None)
    clocks: list[Clock] = []
    index: dict[str | None, int] = {}
    note: str | None = None
    for ref in times:
        members = {name: v for name, v in signals.items() if m.spec(name).time == ref}
        if not members and ref is None:
            continue
        lengths = {f"{name} {v[2].split('[')[0]}": len(v[0]) for name, v in members.items()}
        if ref is None and not m.time:
            _same_length(where, demo, "the signals without a time of their own", lengths, next(iter(members)))
            t = np.arange(len(next(iter(members.values()))[0])) / float(rate or 1.0)
        else:
            label = f"time {ref}" if ref else f"[source] time {m.time}"
            _same_length(where, demo, f"the signals on {label}", {**lengths, label: len(raw_times[ref])}, next(iter(members)))
            own = None if not steps_clock else timebase.relative_seconds(raw_times[ref], m.time_unit)[1]
            t, _ = timebase.relative_seconds(raw_times[ref], m.time_unit, own if own is not None else origin)
            if own is not None:
                note = (f"{path}: the signals without [time] run on the step count (no [source] time), so the ones with [time] "
                        f"are taken to start with them; fix: give [source] time for a common clock")
        index[ref] = len(clocks)
        clocks.append(Clock(ref or "", t, raw_file, offset + np.arange(len(t)), ref or m.time or "step"))
    out = {}
    for name, (values, labels, _) in signals.items():
        values, status, labels = shape_signal(name, values, np.zeros(values.shape, dtype=np.int8), m.spec(name), ctx.dims()[name],
                                              labels, m.where)
        out[name] = Signal(index[m.spec(name).time], values, status, labels)
    return SourceEpisode(str(path), demo, clocks, out, constants(m, ctx.n, ctx.m), ctx.participant, ctx.condition, {}), note


def _time_values(g: Any, demo: str, ref: str, where: str) -> np.ndarray:
    """A time reference's values as stored (integer times stay integers, so epoch nanoseconds keep their precision)."""
    datasets = _datasets(g)
    parsed = parse_ref(ref)
    base = ref if ref in datasets else parsed.base
    if base not in datasets:
        raise InvalidInputError(f"{where}: the mapping's time '{ref}' is not a dataset of {demo}; datasets: {', '.join(datasets)}")
    values = _load(datasets[base], where)
    if values.dtype.kind not in "iuf":
        raise InvalidInputError(f"{where}: time dataset {base} of {demo} is not numeric ({values.dtype}); fix: map a numeric time")
    values = values.reshape(len(values), -1)
    idx = select(parsed if base != ref else parse_ref(base), values.shape[1], None, where)
    if len(idx) != 1:
        raise InvalidInputError(f"{where}: time '{ref}' of {demo} has {len(idx)} entries; fix: pick one, e.g. {base}[0]")
    return values[:, idx[0]]


def _same_length(where: str, demo: str, what: str, lengths: dict[str, int], signal: str) -> None:
    """Datasets read on one clock must have one row per time; unequal lengths are an error, never a truncation."""
    if len(set(lengths.values())) <= 1:
        return
    counts = ", ".join(f"{k} {v}" for k, v in lengths.items())
    raise InvalidInputError(f"{where}: {demo}: {what} differ in length ({counts}), so their rows cannot be matched; "
                            f"fix: give the longer stream its own timestamps in the mapping, e.g. [time] {signal} = \"DATASET\"")


def referenced_files(path: Path, assets: Path | None) -> list[Path]:
    """The files a recording's demos name (model files in models/, meshes and textures in ``assets``), which shape the replay.

    An unreadable recording or a reference that leaves its folder names nothing here: reading it reports the problem.
    """
    import h5py

    out: set[Path] = set()
    with contextlib.suppress(OSError, KeyError, ValueError), h5py.File(path, "r") as f:
        group = f.get("data")
        demos = [group[d] for d in group if isinstance(group[d], h5py.Group)] if isinstance(group, h5py.Group) else []
        for g in demos:
            if "model_file" not in g.attrs:
                continue
            text = g.attrs["model_file"]
            text = text.decode() if isinstance(text, bytes) else str(text)
            if not text.lstrip().startswith("<"):
                file = model_path(path, text)
                if file is None or not file.is_file():
                    continue
                out.add(file)
                text = file.read_text(encoding="utf-8", errors="replace")
            out.update(replay.referenced_files(text, assets))
    return sorted(out)


def operators(path: Path) -> tuple[list[str], list[str], Any]:
    """A multi-operator recording's operator keys (its first demo's user_info/N groups, as robosuite's num_users files keep
    them), the datasets each holds, and the num_users it declares (None where it declares none)."""
    import h5py

    with _open(path) as f:
        group, demos = _demos(f, path)
        demo = group[demos[0]]
        info = demo.get("user_info")
        keys = sorted((k for k in info if isinstance(info[k], h5py.Group)), key=_natural) if isinstance(info, h5py.Group) else []
        fields = sorted(_datasets(info[keys[0]])) if keys else []
        declared = next((node.attrs["num_users"] for node in (group, f, demo) if "num_users" in node.attrs), None)
    return keys, fields, np.asarray(declared).tolist() if declared is not None else None
