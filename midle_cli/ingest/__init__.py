"""Readers of teleoperation logs, one module per format, and the format of a set of paths.

Formats: ``csv`` and ``jsonl`` (``tabular``), ``lerobot`` (datasets v2.0, v2.1, v3.0), ``hdf5``
(robomimic and raw robosuite recordings, with kinematic replay in ``replay``), ``rosbag``
(ROS 1 bags, ROS 2 bags with sqlite3 or mcap storage) and ``mcap`` (ROS 2, ROS 1 and JSON
messages). The ROS and MCAP readers need optional extras; a missing one is a one-line error
naming the ``pip install`` that adds it.
"""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path
from types import ModuleType

from midle_cli.errors import InvalidInputError, UsageError, install_extra
from midle_cli.ingest import contain
from midle_cli.ingest.mapping import OPERATOR, Mapping
from midle_cli.ingest.source import ReadContext, ReadResult

FORMATS = ("csv", "jsonl", "lerobot", "hdf5", "rosbag", "mcap")
SUFFIXES = {".csv": "csv", ".tsv": "csv", ".txt": "csv", ".jsonl": "jsonl", ".ndjson": "jsonl", ".hdf5": "hdf5", ".h5": "hdf5",
            ".hdf": "hdf5", ".bag": "rosbag", ".db3": "rosbag", ".mcap": "mcap"}
MODULES = {"csv": "tabular", "jsonl": "tabular", "lerobot": "lerobot", "hdf5": "hdf5", "rosbag": "rosbag", "mcap": "mcapfile"}
EXTRAS = {"hdf5": (("h5py",), "hdf5"), "rosbag": (("rosbags",), "ros"), "mcap": (("mcap", "mcap_ros2", "mcap_ros1"), "mcap")}


def format_of(path: Path) -> str | None:
    """The format a single path looks like, or None; a plain folder has the one format of the log files in it."""
    if path.is_dir():
        if (path / "meta" / "info.json").is_file():
            return "lerobot"
        if (path / "metadata.yaml").is_file():
            return "rosbag"
        kinds = {SUFFIXES.get(f.suffix.lower()) for f in contain.folder_files(path)} - {None}
        return kinds.pop() if len(kinds) == 1 else None
    return SUFFIXES.get(path.suffix.lower())


def expand(fmt: str, paths: list[Path]) -> list[Path]:
    """The paths a reader of ``fmt`` opens: a plain folder (not a LeRobot dataset or ROS 2 bag) becomes its ``fmt`` files."""
    out: list[Path] = []
    for path in paths:
        if not path.is_dir() or fmt == "lerobot" or fmt == "rosbag" and (path / "metadata.yaml").is_file():
            out.append(path)
            continue
        files = [f for f in contain.folder_files(path) if SUFFIXES.get(f.suffix.lower()) == fmt]
        if not files:
            suffixes = ", ".join(f"*{k}" for k, v in SUFFIXES.items() if v == fmt)
            raise UsageError(f"{path}: a folder without {fmt} files ({suffixes}); fix: give the log files, or the folder that holds them")
        out += files
    return out


def detect(paths: list[Path]) -> str:
    """The one format of all paths (usage error when they differ or none is recognised)."""
    found = {p: format_of(p) for p in paths}
    unknown = [str(p) for p, f in found.items() if f is None]
    if unknown:
        raise UsageError(f"cannot tell the format of {unknown[0]} from its name; fix: give --format ({', '.join(FORMATS)})")
    kinds = sorted(set(f for f in found.values() if f))
    if len(kinds) > 1:
        raise UsageError(f"the paths mix formats ({', '.join(kinds)}); fix: ingest one format per run")
    return kinds[0]


def input_files(paths: list[Path]) -> list[Path]:
    """Every file whose bytes a run reads (folders expand to their files), in a stable order."""
    out: list[Path] = []
    for path in paths:
        if path.is_dir():
            out += contain.folder_files(path)
        elif path.is_file():
            out.append(path)
        elif path.exists():
            raise InvalidInputError(f"input {path} is not a regular file or folder (a FIFO, socket or device); "
                                    "fix: give the log files themselves")
        else:
            raise UsageError(f"input {path} does not exist; fix: give existing log files or folders")
    return out


def referenced_files(fmt: str, files: list[Path], assets: Path | None) -> list[Path]:
    """Files outside ``files`` that a read of them opens (a recording's model and asset files), sorted, without repeats."""
    if fmt != "hdf5" or importlib.util.find_spec("h5py") is None:
        return []
    from midle_cli.ingest import hdf5

    return sorted({ref for file in files for ref in hdf5.referenced_files(file, assets)} - set(files))


def require(modules: tuple[str, ...], extra: str, what: str) -> None:
    """Import optional dependencies or raise a one-line error naming the pip install."""
    for module in modules:
        try:
            importlib.import_module(module)
        except ImportError:
            raise UsageError(f"reading {what} needs the optional package '{module}'; fix: {install_extra(extra)}") from None


def read(fmt: str, paths: list[Path], mapping: Mapping, ctx: ReadContext) -> ReadResult:
    """Read paths of one format into source episodes and raw tables (one pass per operator of [source] participants)."""
    if fmt in EXTRAS:
        require(*EXTRAS[fmt], {"hdf5": "HDF5 files", "rosbag": "ROS bags", "mcap": "MCAP files"}[fmt])
    timed = [name for name, spec in mapping.signals.items() if spec.time]
    if timed and fmt != "hdf5":
        raise UsageError(f"mapping file {mapping.where}: [time] {timed[0]} gives a signal its own time, which the hdf5 format reads; "
                         f"{fmt} signals keep their source's clock; fix: remove [time]")
    module = importlib.import_module(f"midle_cli.ingest.{MODULES[fmt]}")
    files = expand(fmt, paths)
    if not mapping.participants:
        result: ReadResult = module.read(files, fmt, mapping, ctx)
        result.warnings.extend(_unread_operators(fmt, files))
    else:
        result = _per_operator(module, files, fmt, mapping, ctx)
    if not result.episodes:
        raise InvalidInputError(f"{', '.join(str(p) for p in paths)}: no episode found; fix: check the paths and the mapping")
    return result


def _unread_operators(fmt: str, files: list[Path]) -> list[str]:
    """A warning per recording that holds several operators (user_info/N) of which a mapping without participants reads one."""
    if fmt != "hdf5":
        return []
    from midle_cli.ingest import hdf5

    out = []
    for path in files:
        keys, _, declared = hdf5.operators(path)
        if len(keys) > 1:
            out.append(f"{path}: {len(keys)} operators (num_users {declared}, user_info/{', user_info/'.join(keys)}), and the mapping "
                       f"reads the signals it names for all of them as one; fix: [source] participants = {{ 0 = \"p01\", 1 = \"p02\" }} "
                       f"with {OPERATOR} in the references (midle ingest {path.name} --print-mapping-template writes them)")
    return out


def _per_operator(module: ModuleType, files: list[Path], fmt: str, mapping: Mapping, ctx: ReadContext) -> ReadResult:
    """One read per operator of a multi-operator source, each episode its operator's participant; raw tables kept once."""
    if not any(OPERATOR in r for spec in mapping.signals.values() for r in (*spec.refs, spec.time or "")):
        raise UsageError(f"mapping file {mapping.where}: [source] participants names operators, but no reference holds {OPERATOR}; "
                         f"fix: write it where the operators' fields differ, e.g. command = \"user_info/{OPERATOR}/dpos\"")
    episodes, raw, warnings, rates = [], {}, [], []
    for key, who in mapping.participants.items():
        part: ReadResult = module.read(files, fmt, mapping.for_operator(key), ctx._replace(participant=who))
        episodes += [ep._replace(participant=who, extra={**ep.extra, "operator": key}) for ep in part.episodes]
        raw.update({table.name: table for table in part.raw})
        warnings += [w for w in part.warnings if w not in warnings]
        rates.append(part.rate)
    rate = rates[0] if all(r == rates[0] for r in rates) else None
    return ReadResult(episodes, list(raw.values()), rate, warnings, part.robot)
