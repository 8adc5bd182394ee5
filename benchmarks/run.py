"""Speed benchmarks: each measured against a baseline in the same run, on the same inputs.

Run with `make bench`; prints a table and writes benchmarks/results.json. Ratios, not absolute
times, are the numbers to compare across machines.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

# scipy's baseline at its best: a 2x2 LAPACK call gains nothing from BLAS threads, and their hand-offs cost it 10x on a busy machine
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import baselines  # noqa: E402

from midle_cli.learners import Learner, learner_config  # noqa: E402
from midle_cli.lq import solve_dare  # noqa: E402
from midle_cli.rollout import RandomCorrection, rollout  # noqa: E402
from midle_cli.tasks.lunar_lander import LunarLander  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results.json"
BENCHES: dict[str, Callable[[], dict[str, Any]]] = {}


def bench(fn: Callable[[], dict[str, Any]]) -> Callable[[], dict[str, Any]]:
    BENCHES[fn.__name__] = fn
    return fn


def best_of(fn: Callable[[], object], repeats: int = 5) -> float:
    """Smallest wall time of several calls after one warm-up call (seconds)."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def _dare_vs_scipy(name: str, systems: tuple[torch.Tensor, ...], scipy_systems: int = 300) -> dict[str, Any]:
    """Our batched solve of all systems against scipy one system at a time on the first few, per system, best of several."""
    N = systems[0].shape[0]
    ours = best_of(lambda: solve_dare(*systems), repeats=7) / N
    subset = tuple(x[:scipy_systems] for x in systems)
    scipy = best_of(lambda: baselines.scipy_dare_loop(*subset), repeats=5) / scipy_systems
    return {f"{name}_us_per_system": ours * 1e6, f"{name}_scipy_us_per_system": scipy * 1e6,
            f"{name}_systems_per_s": 1 / ours, f"{name}_speedup_vs_scipy": scipy / ours}


@bench
def dare() -> dict[str, Any]:
    """DARE forward: 20,000 random 2x2 one-input systems (the pair path), the lander's models, diagonal 3x3 systems.

    The 2-state paths on one thread, as the stages run them: on 2 cores with one other busy process, 2
    threads solved the lander's models at 0.80 us per system against 0.165 us on one (437x scipy against
    2,733x). The closed form on 2: memory-bound, it gains from the second core (14 against 8.6 M/s there).
    """
    torch.set_num_threads(1)
    results = _dare_vs_scipy("dare_forward", baselines.random_lander_like_systems(20_000, seed=0))
    results |= _dare_vs_scipy("dare_lander", baselines.lander_models(20_000, seed=0))
    torch.set_num_threads(2)
    results |= _dare_vs_scipy("dare_diagonal", baselines.diagonal_systems(200_000, 3, seed=0))
    general = baselines.random_systems(20_000, 3, 2, seed=0)
    results["dare_general_3x2_systems_per_s"] = 20_000 / best_of(lambda: solve_dare(*general, return_mask=True))
    return results


@bench
def loglik() -> dict[str, Any]:
    task = LunarLander()
    g = torch.Generator().manual_seed(0)
    steps = 50 * 20
    state, _ = task.initial(steps, g, demo=True)
    theta = 0.25 + torch.rand(steps, 1, generator=g, dtype=torch.float64)
    u = 0.3 * torch.randn(steps, 1, generator=g, dtype=torch.float64)

    def fwd_bwd() -> None:
        th = theta.clone().requires_grad_(True)
        task.log_likelihood(th, state, u).sum().backward()

    seconds = best_of(fwd_bwd, repeats=20)  # a call is about a millisecond: enough repeats to find a quiet one
    return {"loglik_fwd_bwd_s": seconds, "loglik_fwd_bwd_steps_per_s": steps / seconds}


@bench
def simulate() -> dict[str, Any]:
    task = LunarLander()
    episodes = 1000
    cfg = learner_config(task, "prediction-error")

    def vectorised() -> None:
        g = torch.Generator().manual_seed(0)
        state, theta0 = task.initial(episodes, g, demo=True)
        rollout(task, Learner(task, cfg), RandomCorrection(task, task.assist_scale, g), state, theta0, task.steps, 0.5, g)

    ours = best_of(vectorised, repeats=3)
    start = time.perf_counter()
    baselines.simulate_loop(task, cfg.eta, episodes, seed=0)
    loop_s = time.perf_counter() - start
    steps = episodes * task.steps
    return {
        "simulate_s": ours,
        "simulate_loop_s": loop_s,
        "simulate_steps_per_s": steps / ours,
        "simulate_loop_steps_per_s": steps / loop_s,
        "simulate_speedup_vs_loop": loop_s / ours,
    }


@bench
def mujoco_control() -> dict[str, Any]:
    """The arm's batched control loop (50 episodes) against the same loop one episode at a time, and raw physics."""
    from midle_cli.physics.control import MujocoArm
    from midle_cli.tasks.base import TaskState
    from midle_cli.tasks.robot_arm import RobotArm

    task, steps = RobotArm(), 20
    g = torch.Generator().manual_seed(0)
    u = 0.2 * torch.randn(steps, 50, 3, generator=g, dtype=torch.float64)

    def loop(episodes: int) -> float:
        arm = MujocoArm(task, episodes)
        x0 = task.goals()[:1].expand(episodes, -1).clone()
        state = arm.reset(TaskState(x0, torch.zeros(episodes, dtype=torch.int64), x0.clone()))
        start = time.perf_counter()
        for t in range(steps):
            state = state._replace(x=arm.next_state(state, u[t, :episodes]))
        return time.perf_counter() - start

    batched = min(loop(50) for _ in range(2))
    single = min(loop(1) for _ in range(2)) * 50
    arm = MujocoArm(task, 1)
    physics_steps = 20_000
    start = time.perf_counter()
    arm.mjstep(physics_steps)
    raw = physics_steps / (time.perf_counter() - start)
    control_steps = 50 * steps
    return {
        "mujoco_control_steps_per_s": control_steps / batched,
        "mujoco_control_one_episode_at_a_time_steps_per_s": control_steps / single,
        "mujoco_control_speedup_vs_one_at_a_time": single / batched,
        "mujoco_physics_steps_per_s": raw,
        "mujoco_physics_steps_per_control_step": task.dt / arm.spec.timestep,
    }


def _lander_demos(episodes: int = 50) -> tuple[LunarLander, Any]:
    from midle_cli.model import Sequences

    task = LunarLander()
    g = torch.Generator().manual_seed(0)
    state, theta0 = task.initial(episodes, g, demo=True)
    traj = rollout(task, Learner(task, learner_config(task, None)), RandomCorrection(task, task.assist_scale, g), state, theta0,
                   task.steps, 0.5, g)
    mask = torch.ones(episodes, task.steps, dtype=torch.bool)
    return task, Sequences(traj.x, traj.u_h, traj.x_next, traj.goal, mask, traj.theta)


def _lander_model(task: LunarLander) -> Any:
    from midle_cli.model import ModelConfig
    from midle_cli.model.forms.transformer import TransformerForm

    layout = task.layout
    torch.manual_seed(0)
    return TransformerForm(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex))


@bench
def fit() -> dict[str, Any]:
    """One epoch of the default fit on 50 x 20-step lunar-lander demos (40 train, 10 validation)."""
    from midle_cli.model import TrainConfig, train

    task, seq = _lander_demos()
    train_seq, val_seq = seq.select(torch.arange(40)), seq.select(torch.arange(40, 50))
    model = _lander_model(task)
    model.set_feature_scale(train_seq)
    torch.set_num_threads(1)
    seconds = best_of(lambda: train(model, task, train_seq, val_seq, TrainConfig(epochs=1)), repeats=3)
    torch.set_num_threads(2)
    # one epoch = a pass of training steps (likelihood + gradient) plus the epoch's evaluations
    return {"fit_epoch_s": seconds, "fit_steps_per_s": 40 * task.steps / seconds}


@bench
def fit_g1() -> dict[str, Any]:
    """One epoch of the default fit on G1-sized demos: 100 simulated arm episodes of 360 frames (80 train, 20 validation)."""
    from midle_cli.model import ModelConfig, TrainConfig, train
    from midle_cli.model.forms.transformer import TransformerForm

    task, seq = _g1_demos()
    steps = seq.mask.shape[1]
    train_seq, val_seq = seq.select(torch.arange(80)), seq.select(torch.arange(80, 100))
    layout = task.layout
    torch.manual_seed(0)
    model = TransformerForm(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex))
    model.set_feature_scale(train_seq)
    torch.set_num_threads(1)
    seconds = best_of(lambda: train(model, task, train_seq, val_seq, TrainConfig(epochs=1)), repeats=2)
    torch.set_num_threads(2)
    # an epoch: the training steps on 80 episodes plus the epoch's evaluation of all 100
    return {"fit_g1_epoch_s": seconds, "fit_frames_per_s": 80 * steps / seconds}


def _g1_demos() -> tuple[Any, Any]:
    from midle_cli.model import Sequences
    from midle_cli.tasks.robot_arm import RobotArm

    task, episodes, steps = RobotArm(), 100, 360
    g = torch.Generator().manual_seed(0)
    state, theta0 = task.initial(episodes, g, demo=True)
    traj = rollout(task, Learner(task, learner_config(task, None)), RandomCorrection(task, task.assist_scale, g), state, theta0,
                   steps, 0.5, g)
    return task, Sequences(traj.x, traj.u_h, traj.x_next, traj.goal, torch.ones(episodes, steps, dtype=torch.bool), traj.theta)


def _auto_epoch(task: Any, seq: Any, held: int, repeats: int) -> dict[str, float]:
    """Seconds of one training epoch of each default auto candidate (at its start), and of its held-out score, on ``seq``;
    each first trained an epoch on two episodes, so that no first-call cost (compiled kernels, caches) is timed."""
    from midle_cli.model import FORMS, ModelConfig, TrainConfig, build_model, train
    from midle_cli.model.belief import command_filter
    from midle_cli.model.selection import CANDIDATES, heldout_score

    train_seq, val_seq = seq.select(torch.arange(seq.episodes - held)), seq.select(torch.arange(seq.episodes - held, seq.episodes))
    layout = task.layout
    out: dict[str, float] = {}
    torch.set_num_threads(1)
    for name in CANDIDATES:
        torch.manual_seed(0)
        model = build_model(ModelConfig(task.n, task.m, layout.low, layout.high, layout.simplex, arch=name), task)
        model.set_feature_scale(train_seq)
        tcfg = TrainConfig(epochs=1, start="episode" if FORMS[name].recurrent else "shared")
        two = seq.select(torch.arange(2))
        train(model, task, two, two, tcfg)
        out[name] = best_of(lambda m=model, c=tcfg: train(m, task, train_seq, val_seq, c), repeats=repeats)
        std = {"std": dict.fromkeys(layout.names, 0.1)}
        belief = command_filter(task, model, {"start": std}) if FORMS[name].filterable else None
        out[name + "_score"] = best_of(lambda m=model, b=belief: heldout_score(m, task, val_seq, b), repeats=repeats)
    torch.set_num_threads(2)
    return out


@bench
def fit_auto() -> dict[str, Any]:
    """fit.arch=auto against the default fit (the transformer): an epoch of every candidate, plus the scores of the held-out
    people, over an epoch of the transformer alone; on the default lander demos and on 25 of the G1-sized arm demos' episodes
    (360 frames each: both forms' epochs grow in proportion to the episodes, the recurrent ones also with their length)."""
    out: dict[str, Any] = {}
    g1_task, g1 = _g1_demos()
    for key, (task, seq), held, repeats in (("lander", _lander_demos(), 10, 3), ("g1", (g1_task, g1.select(torch.arange(25))), 5, 1)):
        t = _auto_epoch(task, seq, held, repeats)
        epochs = sum(v for k, v in t.items() if not k.endswith("_score"))
        scores = sum(v for k, v in t.items() if k.endswith("_score"))
        out.update({f"fit_auto_{key}_{k.replace('-', '_')}_s": v for k, v in t.items()})
        # epochs dominate: a fit of E epochs costs E x the epoch sum, plus one score per candidate
        out[f"fit_auto_{key}_vs_transformer"] = (epochs + scores / 50) / t["transformer"]
    return out


@bench
def teach_env() -> dict[str, Any]:
    """The batched teaching env with f_phi in the loop (64 envs) against the same env one environment at a time."""
    import numpy as np

    from midle_cli.teaching import TeachingEnv, TeachingVecEnv, human_model

    task = LunarLander()
    human = human_model("fitted", task, f_phi=_lander_model(task))
    torch.set_num_threads(1)
    vec = TeachingVecEnv(task, human, 0.5, 64, seed=0)
    vec.reset()
    zeros = np.zeros((64, 1), np.float32)
    batched = best_of(lambda: [vec.step(zeros) for _ in range(40)], repeats=3) / (40 * 64)
    env = TeachingEnv(task, human, 0.5, seed=0)
    env.reset()
    one = np.zeros(1, np.float32)
    single = best_of(lambda: [env.step(one) if not env.step(one)[2] else env.reset() for _ in range(20)], repeats=3) / 40
    torch.set_num_threads(2)
    return {"teach_env_steps_per_s": 1 / batched, "teach_env_single_steps_per_s": 1 / single, "teach_env_speedup_vs_single": single / batched}


@bench
def ppo() -> dict[str, Any]:
    """Environment steps per second of PPO training in the batched env (the default teach settings)."""
    from midle_cli.config import TeachConfig
    from midle_cli.stages.teach import _train
    from midle_cli.teaching import human_model

    task = LunarLander()
    model = _lander_model(task)
    cfg = TeachConfig(timesteps=20_480)
    torch.set_num_threads(1)
    start = time.perf_counter()
    _train(cfg, task, human_model("fitted", task, f_phi=model, members=True), model, None)
    seconds = time.perf_counter() - start
    torch.set_num_threads(2)
    return {"ppo_steps_per_s": cfg.timesteps / seconds}


@bench
def mpc() -> dict[str, Any]:
    """One re-planning step of the default MPC Oracle on the arm for 64 episodes at once, against the same plans one episode at a time."""
    from midle_cli.planning import Planner, PlannerSettings
    from midle_cli.tasks.base import TaskState
    from midle_cli.tasks.robot_arm import RobotArm
    from midle_cli.teaching.human import TrueModel

    task, episodes, alone = RobotArm(), 64, 4
    learner = Learner(task, learner_config(task, None))
    g = torch.Generator().manual_seed(0)
    state, theta0 = task.initial(episodes, g, demo=False)
    ls = learner.init(theta0)
    u_h = learner.act(ls, state, g)
    settings = PlannerSettings()
    planner = Planner(task, TrueModel(task, learner), settings, 0.5)
    start = torch.zeros(episodes, settings.horizon, task.m, dtype=torch.float64)
    torch.set_num_threads(1)
    batched = best_of(lambda: planner.plan(ls, state, u_h, start), repeats=2) / episodes

    def one_at_a_time() -> None:
        for e in range(alone):
            pick = slice(e, e + 1)
            planner.plan(type(ls)(ls.theta[pick], None), TaskState(*(v[pick] for v in state)), u_h[pick], start[pick])

    single = best_of(one_at_a_time, repeats=1) / alone
    dare_share = _dare_share(lambda: planner.plan(ls, state, u_h, start))
    torch.set_num_threads(2)
    return {"mpc_plan_ms_per_episode_step": 1000 * batched, "mpc_plan_one_at_a_time_ms_per_episode_step": 1000 * single,
            "mpc_plan_speedup_vs_one_at_a_time": single / batched, "mpc_plan_dare_share": dare_share}


@bench
def live() -> dict[str, Any]:
    """`midle serve` over loopback (benchmarks/live.py): compute per step with PPO + filter, eight people at once, the planner."""
    import live as serving

    return serving.live()


@bench
def live_auc() -> dict[str, Any]:
    """Active Teach's theta-error AUC in evaluate with today's planner and the served one (benchmarks/live.py; slow)."""
    import live as serving

    return serving.live_auc()


def _dare_share(step: Callable[[], object], repeats: int = 3) -> float:
    """Share of one call's wall time spent in the DARE's autograd function, forward and backward (the fastest of several calls)."""
    import functools

    from midle_cli.lq import dare

    fn, spent = dare._DareFunction, [0.0]
    originals = {name: getattr(fn, name) for name in ("forward", "backward")}

    def clocked(f: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(f)
        def run(*args: Any) -> Any:
            start = time.perf_counter()
            try:
                return f(*args)
            finally:
                spent[0] += time.perf_counter() - start
        return run

    for name, f in originals.items():
        setattr(fn, name, staticmethod(clocked(f)))
    try:
        shares = []
        for _ in range(repeats):
            spent[0], start = 0.0, time.perf_counter()
            step()
            shares.append((spent[0], time.perf_counter() - start))
    finally:
        for name, f in originals.items():
            setattr(fn, name, staticmethod(f))
    core, total = min(shares, key=lambda s: s[1])
    return core / total


def _median_process(argv: list[str], runs: int = 5) -> tuple[float, float]:
    """Median wall and CPU (user + system) seconds of a whole process, start-up included, over ``runs`` runs after a warm-up.

    CPU seconds are what the wall time would be on idle cores for a one-threaded start; on a loaded machine they are the
    figure to read.
    """
    import resource
    import statistics
    import subprocess

    if runs == 0:  # one run, timed: a first run that builds a store cannot be repeated
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        subprocess.run(argv, capture_output=True, check=True)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        return time.perf_counter() - start, after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime
    subprocess.run(argv, capture_output=True, check=True)
    walls, cpus = [], []
    for _ in range(runs):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        subprocess.run(argv, capture_output=True, check=True)
        walls.append(time.perf_counter() - start)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    return statistics.median(walls), statistics.median(cpus)


def _small_study(folder: Path) -> Path:
    """Write the default study's shape at tiny sizes into ``folder``: the lander to a report, the example logs to a fit.

    The builder lives with the tests (tests/studies.py); it is loaded by its path, so neither tests/ nor the package
    is put on sys.path for it.
    """
    import importlib.util

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("studies", root / "tests" / "studies.py")
    assert spec is not None and spec.loader is not None
    studies = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = studies  # dataclasses looks its module up there
    spec.loader.exec_module(studies)
    csv = root / "data/examples/csv"
    sizes = studies.tiny("simulate", "fit", "teach", "evaluate")
    lander = studies.Chain("lander", studies.FULL, task={"name": "lunar-lander", "steps": 8},
                           baselines=["active-teach", "oracle"], settings=sizes)
    lander = lander.set(simulate={"episodes": 10}, fit={"epochs": 2}, teach={"timesteps": 512})
    lander = lander.unset(evaluate=["workers"])
    logs = studies.Chain("example-logs", ("ingest", "fit", "report"), task="robot-arm", paths=[csv / "arm_study.csv"],
                         settings={"ingest": {"mapping": csv / "mapping.toml", "fps": 5}, "fit": {"epochs": 2}})
    path: Path = studies.write_study(folder, [lander, logs], name="bench")
    return path


@bench
def startup() -> dict[str, Any]:
    """Whole-process time of commands with nothing to do, against a bare Python start in the same run."""
    import tempfile

    midle = [sys.executable, "-m", "midle_cli"]
    with tempfile.TemporaryDirectory() as tmp:
        study = _small_study(Path(tmp))
        store = ["--store", str(Path(tmp) / "store")]
        python_s, python_cpu = _median_process([sys.executable, "-c", "pass"])
        ls_s, ls_cpu = _median_process(midle + ["ls", "--store", str(Path(tmp) / "empty")])
        help_s, help_cpu = _median_process(midle + ["--help"])
        # the warm-up run builds the study (the default study's shape, tiny sizes); the timed runs find every step up to date
        pipeline_s, pipeline_cpu = _median_process(midle + ["pipeline", "--config", str(study)] + store, runs=3)
    return {"python_start_s": python_s, "cli_noop_start_s": ls_s, "cli_help_start_s": help_s, "pipeline_up_to_date_s": pipeline_s,
            "python_start_cpu_s": python_cpu, "cli_noop_start_cpu_s": ls_cpu, "cli_help_start_cpu_s": help_cpu,
            "pipeline_up_to_date_cpu_s": pipeline_cpu, "cli_noop_start_vs_python": ls_s / python_s,
            "pipeline_up_to_date_vs_python": pipeline_s / python_s}


@bench
def pipeline_backends() -> dict[str, Any]:
    """A small study of the default study's shape from an empty store: here, step after step, and on a 2-worker LocalCluster."""
    import importlib.util
    import tempfile

    if importlib.util.find_spec("distributed") is None:
        print("pipeline_backends: the dask extra is not installed; skipped", file=sys.stderr)
        return {}
    midle = [sys.executable, "-m", "midle_cli", "pipeline"]
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        study = _small_study(Path(tmp))
        for backend in ("local", "dask"):
            argv = midle + ["--config", str(study), "--store", str(Path(tmp) / backend), "--backend", backend]
            out[f"pipeline_{backend}_first_run_s"] = _median_process(argv, runs=0)[0]
    out["pipeline_dask_vs_local"] = out["pipeline_dask_first_run_s"] / out["pipeline_local_first_run_s"]
    return out


# Fits run all 50 epochs (fit.patience=50): the learners have changed since older code, so its demos differ and early
# stopping would end its fits at other epochs (3764dd6's G1-sized fit at 26, today's at 50; the lander's at 32 and 21).
STAGES = (  # (key, argv after `midle`): the default study's lander chain up to teach, then a G1-sized simulate and fit
    ("default_simulate", ["simulate", "--task", "lunar-lander", "--learner", "prediction-error", "--episodes", "50"]),
    ("default_fit", ["fit", "--epochs", "50", "--set", "fit.patience=50", "--json"]),
    ("default_teach", ["teach", "--baseline", "active-teach", "--timesteps", "150000"]),
    ("g1_simulate", ["simulate", "--task", "robot-arm", "--episodes", "100", "--steps", "360"]),
    ("g1_fit", ["fit", "--epochs", "50", "--set", "fit.patience=50", "--json"]),
)


def _probed_stage(argv: list[str], tmp: Path, key: str) -> dict[str, Any]:
    """One command in a fresh process under benchmarks/stage_probe.py: its wall and CPU seconds, the math core's, epochs run."""
    import resource
    import subprocess

    clock = tmp / f"{key}.mathcore.json"
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run([sys.executable, str(Path(__file__).resolve().parent / "stage_probe.py"), str(clock), "--", *argv],
                          capture_output=True, check=True, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    core = json.loads(clock.read_text())
    out = {f"stage_{key}_s": wall, f"stage_{key}_cpu_s": after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime,
           f"stage_{key}_mathcore_s": core["forward"] + core["backward"],
           f"stage_{key}_mathcore_cpu_s": core["forward_cpu"] + core["backward_cpu"]}
    if "--json" in argv and "epochs" in (summary := json.loads(done.stdout)):
        out[f"stage_{key}_epochs"] = summary["epochs"]
    return out


@bench
def stages() -> dict[str, Any]:
    """Whole-command times of the stages the math core serves, from an empty store, and the seconds each spends in the core.

    The default study's fit and teach, a G1-sized fit. Each command reads the artifact the one
    before it made (``latest``). The math core's seconds are its public functions' forward and
    backward (benchmarks/stage_probe.py), so a run on an older checkout's code gives the seconds
    that its kernels' speed-up alone would save. The load average of the machine is recorded
    beside the times: on a shared machine they are only comparable with numbers measured right
    before or after.
    """
    import tempfile

    out: dict[str, Any] = {"stages_load_avg_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as tmp:
        for key, argv in STAGES:
            out |= _probed_stage(argv + ["--store", str(Path(tmp) / key.split("_")[0])], Path(tmp), key)
    out["stages_load_avg_end"] = os.getloadavg()[0]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("names", nargs="*", help=f"benchmarks to run (default: all of {', '.join(BENCHES)})")
    parser.add_argument("--prefix", default="", help="put before each result's key: `PYTHONPATH=OLD_CHECKOUT python benchmarks/run.py "
                        "--prefix before_ loglik` records older code's numbers beside this code's")
    args = parser.parse_args()
    torch.set_num_threads(2)
    results: dict[str, Any] = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    for name in args.names or list(BENCHES):
        print(f"running {name} ...", file=sys.stderr, flush=True)
        results.update({args.prefix + key: value for key, value in BENCHES[name]().items()})
    results["machine"] = {"python": platform.python_version(), "torch": torch.__version__, "threads": torch.get_num_threads(),
                          "processor": platform.processor() or platform.machine()}
    RESULTS.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    width = max(len(k) for k in results)
    for key in sorted(results):
        if key != "machine":
            print(f"{key:<{width}}  {results[key]:.4g}")
    print(f"written {RESULTS}")


if __name__ == "__main__":
    main()
