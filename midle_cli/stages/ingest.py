"""`midle ingest`: real teleoperation logs -> a demos artifact on a fixed grid, losing nothing.

The artifact's id is a hash of the resolved settings, the mapping's content and the sha256 of
every input file and of every file a recording names (its MJCF in ``models/``, the meshes and
textures it finds in ``--assets``), so ingesting the same files again finds it up to date. Beside the demos
files it holds ``raw/`` (the untouched source streams) and ``meta/quarantine.parquet`` (every
dropped or altered row and why).
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow.parquet as pq

from midle_cli import ingest
from midle_cli.artifacts import Store
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.demos import DemosData
from midle_cli.artifacts.demos_stream import DemosStream
from midle_cli.artifacts.manifest import artifact_id, sha256_file
from midle_cli.config import IngestConfig, resolve_stage
from midle_cli.errors import InvalidInputError, UsageError, one_of
from midle_cli.ingest import mapping as mapping_io
from midle_cli.ingest.assemble import Assembler, Reading
from midle_cli.ingest.clean import QuarantineLog, Rules
from midle_cli.ingest.resample import normalise
from midle_cli.ingest.source import ReadContext, ReadResult, dims, episode_selection, limits_of, selected
from midle_cli.settings import Layers, Resolved
from midle_cli.stages.common import Progress, StageResult, existing, holds_inputs
from midle_cli.tasks import TASKS, Task, checks
from midle_cli.tasks.linear import LinearTask

STAGE = "ingest"
KIND = "demos"
QUARANTINE = "meta/quarantine.parquet"
CHECK_FRAMES = 262_144  # frames the task checks (state scale, identified B) look at: the first ones, so memory stays bounded
CHECKED = ("observation.state", "action.executed", "observation.next_state")


class IngestPlan(NamedTuple):
    """What an ingest of some paths would be: its id and what the id is made of."""

    id: str
    format: str
    mapping: mapping_io.Mapping
    config: dict[str, Any]
    raw_inputs: list[dict[str, Any]]


def input_digest(path: Path) -> str:
    """The sha256 of an input log, or an InvalidInputError naming it when it cannot be read."""
    try:
        return sha256_file(path)
    except OSError as exc:
        raise InvalidInputError(f"{path}: cannot be read ({exc.strerror or exc}); fix: check that the file exists and is readable") from None


def resolve_settings(layers: Layers) -> Resolved[IngestConfig]:
    """The stage's settings from these layers (the logs' task is the ingest.task setting)."""
    return resolve_stage(IngestConfig, layers)


def plan(resolved: Resolved[IngestConfig], paths: list[Path]) -> IngestPlan:
    """The demos id of ingesting ``paths`` under these settings: from the settings, the mapping and every file's sha256."""
    cfg = resolved.stage
    if cfg.task is None:
        raise UsageError(f"ingest needs the task the logs demonstrate (its n, m and theta); fix: --task NAME, one of "
                         f"{', '.join(t for t in TASKS if t != LinearTask.name)}, or --task-file FILE for your own robot")
    if not paths:
        raise UsageError("no input: give the logs to ingest, e.g. midle ingest logs/*.csv --task robot-arm --mapping map.toml")
    episode_selection(cfg.episodes)  # a bad --episodes is a usage error before anything is read
    mapping = mapping_io.load(Path(cfg.mapping) if cfg.mapping else None)
    fmt = _format(cfg.format, mapping.format, paths)
    files = ingest.input_files(paths)
    raw_inputs = [{"path": str(p.resolve()), "sha256": input_digest(p), "size": p.stat().st_size} for p in files]
    raw_inputs += [{"path": str(p.resolve()), "sha256": input_digest(p), "size": p.stat().st_size, "role": "referenced"}
                   for p in ingest.referenced_files(fmt, files, Path(cfg.assets) if cfg.assets else None)]
    config = resolved.as_dict(STAGE)
    config[STAGE].update(format=fmt, mapping=mapping.as_dict())
    identity = {**resolved.identity(STAGE)}
    identity[STAGE] = {**identity[STAGE], "format": fmt, "mapping": mapping.as_dict()}
    return IngestPlan(artifact_id(KIND, STAGE, identity, inputs=[], raw_inputs=raw_inputs), fmt, mapping, config, raw_inputs)


@holds_inputs
def run(resolved: Resolved[IngestConfig], store: Store, *, paths: list[Path], force: bool = False, progress: Progress | None = None) -> StageResult:
    """Read, clean and resample the logs at ``paths`` and publish a demos artifact (or find it up to date)."""
    cfg, task = resolved.stage, resolved.task
    aid, fmt, mapping, config, raw_inputs = plan(resolved, paths)
    found = existing(store, KIND, aid, force)
    if found is not None:
        return found
    result = ingest.read(fmt, paths, mapping, ReadContext(task.n, task.m, cfg.participant, cfg.condition, cfg.assets,
                                                                cfg.max_rows))
    fps, why = _fps(cfg.fps, task, result)
    task_dt, task = task.dt, task.replace(dt=1.0 / fps)
    rules = _rules(cfg, mapping, task, fps)
    with store.writer(KIND, aid) as folder:
        stream = DemosStream(folder, str(paths[0]))
        asm, labels, steps = _stream(result, rules, Assembler(task, cfg.alpha, _reading(mapping, task)), stream, progress,
                                     episode_selection(cfg.episodes))
        if not asm.lengths:
            s = asm.summary(rules)
            raise InvalidInputError(
                f"{paths[0]}{' ...' if len(paths) > 1 else ''}: no episode is left after cleaning ({s['rows_in']} rows; "
                f"quarantine {s['quarantine']}); fix: check the time column and units, or relax max_gap / min_frames"
            )
        counts = asm.summary(rules)
        info = demos_io.midle_info(task, config, cfg.alpha)
        info["ingest"] = {"format": fmt, "fps": fps, "source_fields": labels, "derived": counts["derived"],
                          **_described(result, mapping, paths, cfg.episodes)}
        names = _names(task, labels)
        summary = stream.close(DemosData({}, asm.episodes(), names, fps, info))
        _write_extra(folder, asm.log, result)
        task_warnings = _task_checks(task, steps, fps, task_dt)
        summary.update(task=task.name, format=fmt, fps_reason=why, **counts, source=info["ingest"]["source"],
                       warnings=result.warnings + _warnings(counts) + task_warnings)
        if info["ingest"].get("robot_type"):
            summary["robot_type"] = info["ingest"]["robot_type"]
        if cfg.episodes is not None:
            summary["selected"] = f"source episodes {cfg.episodes} of {len(result.episodes)}"
        art, _ = store.publish(folder, kind=KIND, id=aid, stage=STAGE, config=config, inputs=[], raw_inputs=raw_inputs,
                               seed=None, summary=summary, force=force)
    return StageResult(art, False, summary)


def _stream(result: ReadResult, rules: Rules, asm: Assembler, stream: DemosStream, progress: Progress | None,
            keep: list[tuple[int, int | None]] | None = None) -> tuple[Assembler, dict[str, list[str]], dict[str, np.ndarray]]:
    """Every source episode (those at the positions ``keep`` names) onto the grid and into the demos file, one at a time: its
    source values are freed once placed.

    Returns the assembler (episodes, quarantine, counts), the source fields of each signal (first episode's), and the first
    CHECK_FRAMES frames of the states and executed commands, which the task checks look at.
    """
    labels: dict[str, list[str]] | None = None
    steps: dict[str, list[np.ndarray]] = {name: [] for name in CHECKED}
    kept, total = 0, len(result.episodes)
    for i, ep in enumerate(result.episodes):
        if not selected(keep, i):
            continue
        if labels is None:
            labels = {name: sig.names for name, sig in ep.signals.items()}
        if isinstance(result.episodes, list):
            result.episodes[i] = ep._replace(signals={}, clocks=[])  # the list's copy; ep itself goes once placed
        for block in asm.add(ep, normalise(ep, rules)):
            stream.add(block)
            take = min(len(block["observation.state"]), CHECK_FRAMES - kept)
            for name in CHECKED[: 3 if take else 0]:
                steps[name].append(block[name][:take].copy())  # a copy: a view would keep the whole block alive
            kept += take
        if progress:
            progress(i + 1, total)
    return asm, labels or {}, {name: np.concatenate(parts) if parts else np.zeros((0, 0)) for name, parts in steps.items()}


def _reading(mapping: mapping_io.Mapping, task: Task) -> Reading:
    """How the mapping reads the command and the goal; a position target needs a command entry per state entry."""
    if mapping.command_type == "target" and task.n != task.m:
        raise UsageError(f"mapping file {mapping.where}: [source] command_type = \"target\" reads each command entry as a target of its "
                         f"state entry, but task {task.name} has {task.n} states and {task.m} commands; fix: command_type = \"velocity\"")
    return Reading(mapping.command_type, mapping.spec("goal").derive, mapping.spec("segment").threshold)


SI_UNIT = {"m": "m", "cm": "m", "mm": "m", "um": "m", "in": "m", "ft": "m", "rad": "rad", "deg": "rad", "m/s": "m/s", "cm/s": "m/s",
           "mm/s": "m/s", "rad/s": "rad/s", "deg/s": "rad/s", "1": "1"}


def _described(result: ReadResult, mapping: mapping_io.Mapping, paths: list[Path], episodes: str | None) -> dict[str, Any]:
    """What info.json's ingest block says of the source beside its fields: the robot it names, where it is, the units the
    mapping gave (in SI, as stored), how the command was read, which source episodes were kept."""
    units = {name: SI_UNIT[mapping.spec(name).unit or ""] for name in ("state", "command") if mapping.spec(name).unit}
    if mapping.command_type == "target" and "state" in units:
        units["command"] = units["state"]  # target - state is in the state's units
    out: dict[str, Any] = {"source": str(paths[0]) + (f" (+{len(paths) - 1} more)" if len(paths) > 1 else ""), "units": units}
    if result.robot:
        out["robot_type"] = result.robot
    if mapping.command_type != "velocity":
        out["command_type"] = mapping.command_type
    if episodes is not None:
        out["episodes"] = episodes
    return out


def _names(task: Task, labels: dict[str, list[str]]) -> dict[str, list[str]]:
    """Each vector feature's entry names: the source's own fields where the mapping read them, else the task's."""
    names = {k: v for k, v in demos_io.feature_names(task).items() if k != "learner.theta"}
    state, command = labels.get("state"), labels.get("command")
    if state and len(state) == task.n:
        goal = labels["goal"] if len(labels.get("goal") or []) == task.n else state
        names.update({"observation.state": state, "observation.next_state": state, "observation.goal": goal})
    if command and len(command) == task.m:
        own = {k: v for k, v in labels.items() if len(v) == task.m}
        names.update({"action": command, "assist.action": own.get("assist") or command, "action.executed": own.get("executed") or command})
    return names


def _format(flag: str, from_mapping: str | None, paths: list[Path]) -> str:
    if flag != "auto":
        if from_mapping and from_mapping != flag:
            raise UsageError(f"--format {flag} disagrees with the mapping's [source] format = '{from_mapping}'; fix: give only one")
        return flag
    if from_mapping:
        one_of("[source] format", from_mapping, ingest.FORMATS)
        return from_mapping
    return ingest.detect(paths)


def _fps(flag: float | None, task: Task, result: ReadResult) -> tuple[float, str]:
    """The grid rate and why: --fps, else 1/task.dt when task.dt was set, else the source's declared or measured rate (3 digits)."""
    default_dt = type(task)().dt
    given = task.dt != default_dt or task.name == LinearTask.name  # a task file's dt is always the user's
    if flag is not None:
        if given and abs(task.dt * flag - 1.0) > 1e-9:
            raise UsageError(f"--fps {flag} disagrees with task.dt = {task.dt} (1/dt = {1 / task.dt:.6g}); fix: give only one of them")
        return float(flag), "--fps"
    if given:
        return 1.0 / task.dt, f"1/task.dt, task.dt = {task.dt:g} s"
    if result.rate:
        return float(result.rate), f"the rate the source declares; --fps {1 / default_dt:g} would match {task.name}'s dt {default_dt:g} s"
    rates = [r for r in (_median_rate(ep.clocks[0].time) for ep in result.episodes) if np.isfinite(r)]
    if not rates:  # no two distinct times: the cleaning rules will say why
        return 1.0 / task.dt, f"1/task.dt: the source gives no rate, task.dt = {task.dt:g} s"
    return float(f"{np.median(rates):.3g}"), (f"the source's median rate; --fps {1 / default_dt:g} would match {task.name}'s "
                                              f"dt {default_dt:g} s")


def _median_rate(t: np.ndarray) -> float:
    dt = np.diff(np.sort(t[np.isfinite(t)]))
    dt = dt[dt > 0]
    with np.errstate(over="ignore", divide="ignore"):
        return float(1.0 / np.median(dt)) if len(dt) else float("nan")


def _rules(cfg: IngestConfig, mapping: mapping_io.Mapping, task: Task, fps: float) -> Rules:
    need = dims(task.n, task.m)
    limits = {name: limits_of(mapping.spec(name), dim, name, mapping.where) for name, dim in need.items()}
    resample = {name: mapping.spec(name).resample for name in need}
    max_gap = cfg.max_gap if cfg.max_gap is not None else 5.0 / fps
    return Rules(fps, max_gap, cfg.on_gap, cfg.time_order, cfg.out_of_range, cfg.min_frames, limits, resample)


def _write_extra(folder: Path, log: QuarantineLog, result: ReadResult) -> None:
    pq.write_table(log.table(), folder / QUARANTINE)
    raw_dir = folder / "raw"
    raw_dir.mkdir(exist_ok=True)
    for raw in result.raw:
        target = raw_dir / f"{re.sub(r'[^A-Za-z0-9._-]+', '_', raw.name)}.parquet"
        if isinstance(raw.table, Path):
            shutil.copyfile(raw.table, target)
        else:
            pq.write_table(raw.table, target)


def _warnings(summary: dict[str, Any]) -> list[str]:
    out = []
    rate = summary.get("rate_before_hz")
    if rate is not None and not 0.05 <= rate <= 10_000:
        out.append(f"the source runs at {rate:.4g} samples per second: is [source] time_unit right?")
    if "observation.goal" in summary["derived"]:
        out.append('no goal in the mapping: observation.goal is zero; fix: [signals] goal = "final" (each episode\'s last state, '
                   'where a reach or pick ends), the target\'s fields, or a constant')
    return out


def _task_checks(task: Task, f: dict[str, np.ndarray], fps: float, task_dt: float) -> list[str]:
    """Warnings when the logs do not look like the task: the state's scale, and B identified from the steps (the first frames)."""
    found = [checks.scale_warning(task, f["observation.state"]),
             checks.dynamics_warning(task, f["observation.state"], f["action.executed"], f["observation.next_state"], fps, task_dt)]
    return [w for w in found if w]


def summary_text(result: StageResult) -> str:
    """The lines `midle ingest` prints without --json."""
    art, s = result.artifact, result.summary
    if result.up_to_date:
        return f"{art.kind} {art.id} is up to date ({art.path})"
    rate = f"{s['rate_before_hz']:.4g} Hz" if s.get("rate_before_hz") else "unknown rate"
    chosen = f" ({s['selected']})" if s.get("selected") else ""
    robot = f", robot {s['robot_type']}" if s.get("robot_type") else ""
    lines = [
        f"wrote {art.kind} {art.id} at {art.path}",
        f"  {s['episodes']} episodes from {s['source_episodes']} source episodes{chosen}, {s['frames']} frames, {s['duration_s']:.6g} s "
        f"({s['format']}, task {s['task']}{robot})",
        f"  rows: {s['rows_in']} read, {s['rows_used']} used, {s['rows_dropped']} dropped; rate {rate} -> {s['rate_after_hz']:.6g} Hz "
        f"({s.get('fps_reason', '')})",
        "  quarantine: " + (", ".join(f"{k} {v}" for k, v in sorted(s["quarantine"].items())) or "nothing"),
    ]
    if s["derived"]:
        lines.append("  derived: " + ", ".join(s["derived"]))
    lines += [f"  warning: {w}" for w in s["warnings"]]
    return "\n".join(lines)
