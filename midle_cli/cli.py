"""The `midle` command line: one thin command per stage, plus artifact commands.

Commands parse options, resolve the stage's config, call ``stages.<stage>.run`` and print;
every error a user can cause arrives as a MidleError and leaves through ``cli_common.errors``
(a ``Commands`` app wraps every command in it) as one line on stderr with its exit code.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from midle_cli import __version__
from midle_cli.cli_artifacts import artifacts_app
from midle_cli.cli_common import Commands, JsonOpt, StoreOpt, check_non_negative, emit, open_store, shown
from midle_cli.cli_help import SettingsHelp
from midle_cli.cli_serve import live_app
from midle_cli.errors import EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_USAGE, UsageError, one_line

if TYPE_CHECKING:
    from midle_cli.settings import Layers
    from midle_cli.stages.common import Progress as StageProgress
    from midle_cli.stages.common import StageResult

app = Commands(
    name="midle",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    pretty_exceptions_show_locals=False,
    add_completion=False,
    rich_markup_mode=None,
)
config_app = Commands(help="Inspect resolved configuration.", no_args_is_help=True)
app.add_typer(config_app, name="config")
app.add_typer(artifacts_app)  # ls, show, verify, gc, tag, untag, compare: commands at the top level
app.add_typer(live_app)  # serve, drive
task_app = Commands(help="Your own robot's task: identify its dynamics from demos into a task file.",
                    no_args_is_help=True)
app.add_typer(task_app, name="task")

err_console = Console(stderr=True)

# ---- shared options -------------------------------------------------------------------
ConfigOpt = typer.Option(None, "--config", readable=False, help="TOML file of settings ([simulate], [task], [learner] tables).")
SetOpt = typer.Option(None, "--set", help="Override any setting: KEY=VALUE, value as JSON (repeatable).")
TaskFileOpt = typer.Option(None, "--task-file", readable=False,
                           help="Task file (TOML) of your own robot: the linear task's constants, instead of --task.")
ForceOpt = typer.Option(False, "--force", help="Recompute even when an identical artifact exists.")


def check_task(name: str | None) -> None:
    """A --task that names no task is a usage error before any artifact is looked up for it."""
    if name is not None:
        from midle_cli.tasks import task_class

        task_class(name)



@contextmanager
def progress_bar(label: str, lines: bool = True) -> Iterator[Callable[..., None] | None]:
    """A stderr progress bar on a terminal; off one, a line per epoch / PPO update on stderr (none when ``lines`` is off)."""
    from midle_cli.pipeline.log import ProgressLines

    if not sys.stderr.isatty():
        yield ProgressLines(label, lambda line: print(line, file=sys.stderr, flush=True)) if lines else None
        return
    columns = (TextColumn(label), BarColumn(), TextColumn("{task.fields[count]}"), TimeElapsedColumn())
    with Progress(*columns, console=err_console, transient=True) as bar:
        task_id = bar.add_task(label, total=None, count="")

        def update(done: int, total: int | None, info: str = "") -> None:
            count = f"{done}/{total}" if total else ""  # the total once a stage knows it, never "None"
            bar.update(task_id, completed=done, total=total, description=f"{label} {info}", count=count)

        yield update


def layers(flags: dict[str, Any], sets: list[str] | None, config: Path | None, task_file: Path | None = None) -> Layers:
    """The settings a stage command was given: its named options, --set items, --config file and --task-file."""
    from midle_cli.settings import Layers

    return Layers(flags, tuple(sets or ()), config, task_file=task_file)


def run_stage(label: str, verb: str, as_json: bool, call: Callable[[StageProgress | None], StageResult]) -> None:
    """The tail every stage command shares: run the stage under a progress bar, then print its result."""
    with progress_bar(label) as bar:
        result = call(bar)
    emit(result.as_json(), as_json, _stage_text(result, verb))


def _stage_text(result: StageResult, verb: str) -> str:
    art = result.artifact
    trust = result.summary.get("trust")
    verdict = f"\n  trust: {trust}" if isinstance(trust, str) else ""  # a model's or predictions' verdict on theta^
    if result.up_to_date:
        return f"{art.kind} {art.id} is up to date ({art.path}){verdict}"
    details = ", ".join(f"{k} {shown(v)}" for k, v in result.summary.items() if k not in ("trust", "trusted"))
    return f"{verb} {art.kind} {art.id} at {art.path} ({details}){verdict}"


# ---- version --------------------------------------------------------------------------
def _version(value: bool) -> None:
    if value:
        typer.echo(f"midle {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
) -> None:
    """Model how people learn while they operate a robot, and train robots that help them learn.

    Example: midle simulate --task lunar-lander --episodes 50 && midle ls
    """


# ---- stages ---------------------------------------------------------------------------
@app.command(cls=SettingsHelp)
def simulate(
    task: str = typer.Option(None, "--task", help="lunar-lander, robot-arm, goal-influence or preference-influence."),
    task_file: Path = TaskFileOpt,
    learner: str = typer.Option(None, "--learner", help="A learner family (docs/learners.md), e.g. kalman (default: the task's)."),
    episodes: int = typer.Option(None, "--episodes", help="Number of demonstrations [default: {simulate.episodes}]."),
    steps: int = typer.Option(None, "--steps", help="Steps per episode [default: the task's]."),
    seed: int = typer.Option(None, "--seed", help="Seed of every random draw [default: {simulate.seed}]."),
    alpha: float = typer.Option(None, "--alpha", help="Robot weight in u = alpha uR + (1 - alpha) uH [default: {simulate.alpha}]."),
    physics: str = typer.Option(None, "--physics", help="True physics: linear or mujoco (the 7-DOF arm; robot-arm) [default: {simulate.physics}]."),
    robot: str = typer.Option(None, "--robot", help="Demos' robot: structured, noise or switching [default: {simulate.robot}]."),
    policy: list[str] = typer.Option(None, "--policy", help="Corrections of a policy artifact (or passive-learn, random), from the task's theta_0. "
                                     "Repeatable for a user study: one per dynamics."),
    condition: list[str] = typer.Option(None, "--condition", help="User study: a condition such as active-teaching/bias-x (repeatable)."),
    participants: int = typer.Option(None, "--participants", help="User study: simulated participants [default: {simulate.participants}]."),
    trials: int = typer.Option(None, "--trials", help="User study: episodes per participant and condition [default: {simulate.trials}]."),
    config: Path = ConfigOpt,
    set_: list[str] = SetOpt,
    store: Path = StoreOpt,
    force: bool = ForceOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Simulate human learners teleoperating with a randomised robot; writes a demos artifact.

    Example: midle simulate --task robot-arm --learner threshold --episodes 50 --seed 1
    User study: midle simulate --policy P --condition active-teaching/bias-x --condition no-teaching/bias-x --participants 20
    """
    from midle_cli.stages import simulate as stage

    flags = {"simulate.task": task, "learner.name": learner, "simulate.episodes": episodes, "task.steps": steps,
             "simulate.seed": seed, "simulate.alpha": alpha, "simulate.physics": physics, "simulate.robot": robot,
             "simulate.conditions": condition or None, "simulate.participants": participants, "simulate.trials": trials}
    if not condition and (participants is not None or trials is not None):
        raise UsageError("--participants and --trials set up a user study, which needs its conditions; "
                         "fix: add --condition active-teaching/... --condition no-teaching/..., or drop them")
    st = open_store(store)
    resolved = stage.resolve_settings(layers(flags, set_, config, task_file), st, policy)
    run_stage("simulate", "wrote", as_json, lambda bar: stage.run(resolved, st, policy=policy, force=force, progress=bar))


@app.command(cls=SettingsHelp)
def fit(
    demos: list[str] = typer.Option(
        None, "--demos", help="demos artifact: id, unique prefix, folder or 'latest' [default: latest]; repeat to pool several of one task."
    ),
    task: str = typer.Option(None, "--task", help="Expected task of the demos (an error if they are another)."),
    task_file: Path = TaskFileOpt,
    epochs: int = typer.Option(None, "--epochs", help="Training epochs [default: {fit.epochs}]."),
    ensemble: int = typer.Option(None, "--ensemble", help="Members K of the model, each fitted to a bootstrap resample [default: {fit.ensemble}]."),
    seed: int = typer.Option(None, "--seed", help="Seed of weights, split and shuffling [default: {fit.seed}]."),
    device: str = typer.Option(None, "--device", help="cpu or cuda [default: {fit.device}]."),
    init_from: str = typer.Option(None, "--init-from", help="Fine-tune this model artifact (e.g. 'latest') instead of starting afresh."),
    episodes_where: list[str] = typer.Option(None, "--episodes-where", help="Keep episodes with COLUMN=VALUE (repeatable)."),
    score_only: bool = typer.Option(False, "--score-only", help="Score --demos under --model and flag out-of-distribution episodes."),
    model: str = typer.Option(None, "--model", help="With --score-only: the model artifact [default: latest]."),
    config: Path = ConfigOpt,
    set_: list[str] = SetOpt,
    store: Path = StoreOpt,
    force: bool = ForceOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Fit f_phi, the transformer model of how the human learns, to demos; writes a model artifact.

    Example: midle fit --demos latest --epochs 50   |   midle fit --demos 3f9a --demos 7c21 --ensemble 5
    """
    from midle_cli.stages import fit as stage

    st, first, more = open_store(store), (demos[0] if demos else None), (demos or [])[1:]
    if score_only:
        if more:
            raise UsageError(f"--score-only scores one demos artifact, got {len(demos)} --demos; fix: give --demos once")
        out = stage.score_only(st, model, first)
        text = f"{out['flagged']} of {len(out['episodes'])} episodes below the {out['quantile']} quantile ({out['threshold']:.3f})"
        emit(out, as_json, text)
        return
    flags = {"fit.task": task, "fit.epochs": epochs, "fit.seed": seed, "fit.device": device, "fit.episodes_where": episodes_where or None,
             "fit.ensemble": ensemble}
    resolved, art = stage.resolve_settings(st, layers(flags, set_, config, task_file), first)
    pooled = [art, *more]
    run_stage("fit", "fitted", as_json, lambda bar: stage.run(resolved, st, demos=pooled, init_from=init_from, force=force, progress=bar))


@app.command()
def predict(
    model: str = typer.Option(None, "--model", help="model artifact: id, unique prefix, folder or 'latest' [default: latest]."),
    demos: str = typer.Option(None, "--demos", help="demos artifact (simulated or ingested) [default: latest]."),
    store: Path = StoreOpt,
    force: bool = ForceOpt,
    as_json: bool = JsonOpt,
) -> None:
    """f_phi's theta^_t and log P(uH_t) for every frame of demos; writes a predictions artifact (predictions.parquet).

    Example: midle predict --model latest --demos 3f9a && duckdb -c "select * from 'data/store/predictions/*/predictions.parquet'"
    """
    from midle_cli.stages import predict as stage

    result = stage.run(open_store(store), model=model, demos=demos, force=force)
    emit(result.as_json(), as_json, _stage_text(result, "predicted"))


@app.command(cls=SettingsHelp)
def teach(
    model: str = typer.Option(None, "--model", help="model artifact f_phi: id, prefix, folder or 'latest' [default: latest]."),
    task: str = typer.Option(None, "--task", help="Expected task of the model (an error if it is another)."),
    task_file: Path = TaskFileOpt,
    baseline: str = typer.Option(None, "--baseline", help="active-teach, learning-assist, oracle or static-assist."),
    timesteps: int = typer.Option(None, "--timesteps", help="PPO environment steps [default: {teach.timesteps}]."),
    n_envs: int = typer.Option(None, "--n-envs", help="Environments stepped together [default: {teach.n_envs}]."),
    seed: int = typer.Option(None, "--seed", help="Seed of environments and PPO [default: {teach.seed}]."),
    planner: str = typer.Option(None, "--planner",
                                help="ppo (train a policy network) or mpc (plan at run time; teach.mpc.*) [default: {teach.planner}]."),
    config: Path = ConfigOpt,
    set_: list[str] = SetOpt,
    store: Path = StoreOpt,
    force: bool = ForceOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Train a PPO robot policy in the MDP whose state holds the human's internal model (or record a planner); writes a policy artifact.

    Example: midle teach --model latest --baseline active-teach --timesteps 150000
    Example: midle teach --baseline oracle --planner mpc --set teach.mpc.horizon=10
    """
    from midle_cli.stages import teach as stage

    check_task(task)
    st = open_store(store)
    flags = {"teach.task": task, "teach.baseline": baseline, "teach.timesteps": timesteps, "teach.n_envs": n_envs, "teach.seed": seed,
             "teach.planner": planner}
    resolved, art = stage.resolve_settings(st, layers(flags, set_, config, task_file), model)
    run_stage("teach", "trained", as_json, lambda bar: stage.run(resolved, st, model=art, force=force, progress=bar))


@app.command(cls=SettingsHelp)
def evaluate(
    policy: list[str] = typer.Option(None, "--policy", help="Policy artifacts to evaluate (repeatable) [default: the newest per baseline]."),
    task: str = typer.Option(None, "--task", help="Task whose policies to evaluate [default: the newest policy's]."),
    task_file: Path = TaskFileOpt,
    learner: str = typer.Option(None, "--learner", help="Evaluate against another learner family (robustness)."),
    seeds: int = typer.Option(None, "--seeds", help="Seeds per baseline [default: {evaluate.seeds}]."),
    seed: int = typer.Option(None, "--seed", help="First seed [default: {evaluate.seed}]."),
    episodes: int = typer.Option(None, "--episodes", help="Episodes per seed [default: {evaluate.episodes}]."),
    physics: str = typer.Option(None, "--physics", help="linear or mujoco (robot-arm) [default: {evaluate.physics}]."),
    backend: str = typer.Option(None, "--backend", help="local (process pool) or dask [default: {evaluate.backend}]."),
    scheduler: str = typer.Option(None, "--scheduler", help="Dask scheduler address, tcp://host:port."),
    workers: int = typer.Option(None, "--workers", help="Processes or Dask workers [default: {evaluate.workers}]."),
    config: Path = ConfigOpt,
    set_: list[str] = SetOpt,
    store: Path = StoreOpt,
    force: bool = ForceOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Run every baseline against the true simulated learner over many seeds; writes an evaluation artifact.

    Example: midle evaluate --seeds 20 --episodes 10 --backend dask
    """
    from midle_cli.stages import evaluate as stage

    check_task(task)
    st = open_store(store)
    flags = {"evaluate.task": task, "evaluate.learner": learner, "evaluate.seeds": seeds, "evaluate.seed": seed, "evaluate.episodes": episodes,
             "evaluate.physics": physics, "evaluate.backend": backend, "evaluate.scheduler": scheduler, "evaluate.workers": workers}
    resolved, arts = stage.resolve_settings(st, layers(flags, set_, config, task_file), policy, task)
    run_stage("evaluate", "evaluated", as_json, lambda bar: stage.run(resolved, st, policies=arts, force=force, progress=bar))


@app.command(cls=SettingsHelp)
def ingest(
    paths: list[Path] = typer.Argument(None, readable=False, help="Log files or folders (CSV, JSONL, LeRobot, HDF5, ROS bag, MCAP)."),
    task: str = typer.Option(None, "--task", help="Task the logs demonstrate (sets n, m and the theta layout)."),
    task_file: Path = TaskFileOpt,
    format_: str = typer.Option(None, "--format", help="auto, csv, jsonl, lerobot, hdf5, rosbag or mcap [default: {ingest.format}]."),
    mapping: Path = typer.Option(None, "--mapping", readable=False, help="Mapping file (TOML) naming the source's fields and units."),
    fps: float = typer.Option(None, "--fps", help="Grid rate in frames/s [default: 1/task.dt if set, else the source's]."),
    participant: str = typer.Option(None, "--participant", help="Participant of episodes whose source names none."),
    condition: str = typer.Option(None, "--condition", help="Study condition of episodes whose source names none."),
    assets: Path = typer.Option(None, "--assets", readable=False, help="Mesh folder for HDF5 kinematic replay [default: no meshes]."),
    print_template: bool = typer.Option(False, "--print-mapping-template",
                                        help="Print a starting mapping file for --format (or for the logs given: operators found)."),
    episodes: str = typer.Option(None, "--episodes", help="Source episodes to keep by position from 0: 0:20, 3, 0:10,40:50 [default: all]."),
    watch_dir: Path = typer.Option(None, "--watch-dir", readable=False,
                                   help="Ingest only the logs in this folder whose content no demos artifact holds yet."),
    config: Path = ConfigOpt,
    set_: list[str] = SetOpt,
    store: Path = StoreOpt,
    force: bool = ForceOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Normalise real teleoperation logs into a demos artifact on a fixed grid, keeping the raw stream.

    Example: midle ingest logs/*.csv --task robot-arm --mapping map.toml --fps 5   |   midle ingest --watch-dir incoming --mapping map.toml
    """
    from midle_cli.ingest import templates
    from midle_cli.pipeline import watch
    from midle_cli.stages import ingest as stage

    if print_template:
        typer.echo(templates.template(format_ or "auto", list(paths or [])), nl=False)
        return
    flags = {"ingest.task": task, "ingest.format": format_, "ingest.mapping": mapping and str(mapping), "ingest.fps": fps,
             "ingest.participant": participant, "ingest.condition": condition, "ingest.assets": assets and str(assets),
             "ingest.episodes": episodes}
    resolved = stage.resolve_settings(layers(flags, set_, config, task_file))
    with progress_bar("ingest") as bar:
        if watch_dir is not None:
            watched = watch.run(resolved, open_store(store), watch_dir, paths=list(paths or []), force=force, progress=bar)
            emit(watched.as_json(), as_json, watched.text())
            return
        result = stage.run(resolved, open_store(store), paths=list(paths or []), force=force, progress=bar)
    emit(result.as_json(), as_json, stage.summary_text(result))


@app.command(cls=SettingsHelp)
def report(
    evaluation: list[str] = typer.Option(None, "--evaluation", help="evaluation artifact: id, unique prefix, folder or 'latest'; "
                                         "repeat it to pool evaluations of several pipeline seeds (H2-H5 per evaluation and pooled)."),
    model: str = typer.Option(None, "--model", help="model artifact (fit curve, H1, theta predictions): id, prefix, folder or 'latest'."),
    demos: str = typer.Option(None, "--demos", help="demos artifact (true vs predicted theta, user-study analysis)."),
    format_: str = typer.Option(None, "--format", help="Documents, comma-separated: md, html, json [default: {report.formats}]."),
    config: Path = ConfigOpt,
    set_: list[str] = SetOpt,
    store: Path = StoreOpt,
    force: bool = ForceOpt,
    as_json: bool = typer.Option(False, "--json", help="Print the stats object (stats.json) on stdout."),
) -> None:
    """Statistics, figures and verdicts of the paper's hypotheses; writes a report artifact (no input named: the latest of each kind).

    Example: midle report --evaluation latest --model latest   |   midle report --evaluation 3f9a --evaluation 77c0 --evaluation 9e21
    """
    from midle_cli.artifacts import report_io
    from midle_cli.reporting.render import terminal_table
    from midle_cli.stages import report as stage

    formats = [f.strip() for f in format_.split(",") if f.strip()] if format_ is not None else None
    resolved = stage.resolve_settings(layers({"report.formats": formats}, set_, config))
    result = stage.run(resolved.stage, open_store(store), evaluation=evaluation or None, model=model, demos=demos, force=force)
    stats = report_io.read_stats(result.artifact.path)
    if not as_json:
        Console(width=max(140, Console().width)).print(terminal_table(stats))
        for line in stage.planning_lines(result.artifact):
            typer.echo(line)
    state = "is up to date" if result.up_to_date else "written"
    emit(stats, as_json, f"report {result.artifact.id} {state}: {report_io.main_file(result.artifact.path)}")


@app.command()
def render(
    ref: str = typer.Argument(..., help="demos or evaluation artifact: id, unique prefix or folder."),
    episode: int = typer.Option(0, "--episode", show_default=True, help="Episode to draw."),
    out: Path = typer.Option(None, "--out", readable=False, help="FILE.png (a strip of frames) or FILE.gif (one frame per step)."),
    baseline: str = typer.Option(None, "--baseline", help="Evaluation only: the baseline whose episode to draw."),
    seed: int = typer.Option(None, "--seed", help="Evaluation only: the evaluation seed."),
    frames: int = typer.Option(6, "--frames", show_default=True, help="Pictures in a PNG strip."),
    width: int = typer.Option(320, "--width", show_default=True, help="Pixels per picture, across."),
    height: int = typer.Option(240, "--height", show_default=True, help="Pixels per picture, down."),
    kind: str = typer.Option(None, "--kind", help="Kind to look in (demos or evaluation)."),
    store: Path = StoreOpt,
    force: bool = typer.Option(False, "--force", help="Overwrite an existing --out file."),
    as_json: bool = JsonOpt,
) -> None:
    """Draw a robot-arm episode offscreen with the MuJoCo arm (needs MUJOCO_GL=egl or osmesa).

    Example: midle render 3f9a2c --episode 2 --out arm.gif
    """
    from midle_cli.stages import render as stage

    request = stage.RenderRequest(ref, episode, out, kind, baseline, seed, frames, width, height, force)
    result = stage.run(request, open_store(store))
    emit(result, as_json, f"wrote {result['out']} ({result['images']} image(s), episode {episode} of {result['artifact']['id']})")


@app.command()
def pipeline(
    config: Path = typer.Option(None, "--config", readable=False,
                                help="Study file (TOML) of chains and budgets [default: data/examples/study.toml]."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print the plan (what would run, what is up to date) and write nothing."),
    wait: float = typer.Option(None, "--wait", help="Seconds to wait while another pipeline or gc holds the store; then exit 4 [default: 0]."),
    log_file: Path = typer.Option(None, "--log-file", readable=False,
                                  help="Append the timestamped log here [default: <store>/logs/pipeline.log off a terminal]."),
    backend: str = typer.Option("local", "--backend", help="local (here; teach steps side by side) or dask (ready steps as Dask tasks)."),
    scheduler: str = typer.Option(None, "--scheduler", help="With --backend dask: the scheduler, tcp://HOST:PORT [default: a LocalCluster]."),
    workers: int = typer.Option(2, "--workers", help="Local: processes a chain's teach steps run side by side in (1: one after "
                                "another); with --backend dask and no --scheduler: LocalCluster worker processes [default: 2]."),
    store: Path = StoreOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Run a whole study, every chain of stages fed by artifact id, here or on a Dask cluster; a failed stage stops it with that stage's exit code.

    Example: midle pipeline --config data/examples/study.toml   |   midle pipeline --dry-run   |   midle pipeline --backend dask
    """
    from midle_cli import pipeline as runner

    check_non_negative("--wait", wait)
    study = runner.load(config or runner.DEFAULT_STUDY)
    result = runner.run(study, open_store(runner.store_path(store, study)), dry_run=dry_run, wait=wait or 0.0, log_file=log_file,
                        bar=functools.partial(progress_bar, lines=False), backend=runner.Backend(backend, scheduler, workers))
    emit(result.as_json(), as_json, result.text())
    if result.error is not None:
        raise result.error


@task_app.command("identify")
def task_identify(
    demos: str = typer.Option("latest", "--demos", help="demos artifact: id, unique prefix, folder or 'latest'."),
    out: Path = typer.Option(Path("task.toml"), "--out", readable=False, help="Task file to write."),
    bias: bool = typer.Option(None, "--bias/--no-bias", help="Fit a motor bias w [default: when n = m and the demos have goals]."),
    bias_form: str = typer.Option("auto", "--bias-form", help="The bias's sign: goal (-sign(x - x_g)), command (sign(u)) or auto (the better fit)."),
    theta: str = typer.Option("diag", "--theta", help="theta = diag (the diagonal of B) or full (every entry of B, for turned axes)."),
    store: Path = StoreOpt,
    force: bool = typer.Option(False, "--force", help="Replace --out if it exists."),
    as_json: bool = JsonOpt,
) -> None:
    """Estimate A, B (and bias) of the demos' robot by least squares, with standard errors, and write a task file.

    Example: midle task identify --demos latest --out robot.toml && midle fit --demos latest --task-file robot.toml
    """
    from midle_cli.stages import identify as stage

    out_ = stage.run(open_store(store), demos=demos, out=out, bias=bias, bias_form=bias_form, force=force, theta=theta)
    emit(out_, as_json, stage.summary_text(out_))


@config_app.command("show")
def config_show(
    stage: str = typer.Option("simulate", "--stage", help="Stage whose settings to show."),
    task: str = typer.Option(None, "--task", help="Task whose constants to show."),
    task_file: Path = TaskFileOpt,
    learner: str = typer.Option(None, "--learner", help="Learner whose constants to show."),
    config: Path = ConfigOpt,
    set_: list[str] = SetOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Print the resolved settings (defaults < --config < MIDLE_* env < --set < flags), each with where its default comes from.

    Example: midle config show --task robot-arm --set task.condition=bias-y --json
    """
    import dataclasses

    from midle_cli import provenance
    from midle_cli.artifacts.task_record import TaskRecord
    from midle_cli.config import STAGE_CONFIGS, resolve
    from midle_cli.config_toml import render_toml

    if task is not None and stage in STAGE_CONFIGS and "task" not in {f.name for f in dataclasses.fields(STAGE_CONFIGS[stage])}:
        raise UsageError(f"--task does not apply to --stage {stage} (it reads the task from its input artifacts); fix: drop --task")
    resolved = resolve(stage, flags={f"{stage}.task": task, "learner.name": learner}, sets=set_, config_file=config, task_file=task_file)
    values = resolved.as_dict(stage, every_key=True)
    learner_name = resolved.learner.name if resolved.learner is not None else None
    if as_json:
        typer.echo(json.dumps({**values, "provenance": provenance.of(values, resolved.task.name, learner_name)}, indent=2))
        return
    defaults = resolve(stage, env={}, task_base=TaskRecord(resolved.task.name, {}), flags={"learner.name": learner_name})
    defaults_values = defaults.as_dict(stage, every_key=True)
    typer.echo(render_toml(values, provenance.notes(values, defaults_values, resolved.task.name, learner_name)))


def main() -> None:
    """Console entry point: run the app; a closed pipe or an unexpected error ends cleanly."""
    try:
        app()
    except SystemExit as exc:
        if exc.code == EXIT_INTERRUPTED:  # the message is out and every `finally` has run: skip the second of teardown
            _exit_now(EXIT_INTERRUPTED)
        raise
    except KeyboardInterrupt:  # Ctrl-C outside a command (while the options are parsed)
        typer.echo("midle: interrupted; nothing was published", err=True)
        _exit_now(EXIT_INTERRUPTED)
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        sys.exit(0)
    except Exception as exc:  # noqa: BLE001 - the last line of defence: no traceback for users
        if os.environ.get("MIDLE_DEBUG"):
            raise
        if out_of_memory(exc):
            typer.echo(f"midle: error: out of memory ({str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__}): the "
                       "settings ask for more memory than this machine has; fix: smaller sizes (fit.d_model, batch sizes, "
                       "episodes x steps, or a task of fewer states: n and m)", err=True)
            sys.exit(EXIT_USAGE)
        typer.echo(f"midle: internal error: {type(exc).__name__}: {one_line(str(exc))} (set MIDLE_DEBUG=1 for a traceback)", err=True)
        sys.exit(EXIT_INTERNAL)


def _exit_now(code: int) -> None:
    """Leave at once with ``code``, output flushed (the interpreter's teardown of torch and numba takes a second or more)."""
    for stream in (sys.stdout, sys.stderr):
        with suppress(OSError, ValueError):
            stream.flush()
    os._exit(code)


def out_of_memory(exc: BaseException) -> bool:
    """Whether an error is an allocation that failed (Python's MemoryError, torch's CPU or CUDA allocator)."""
    text = str(exc)
    return isinstance(exc, MemoryError) or isinstance(exc, RuntimeError) and (
        "can't allocate memory" in text or "out of memory" in text.lower())
