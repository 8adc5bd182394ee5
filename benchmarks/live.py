"""Live serving's speed: the server's compute per step, measured by loopback clients of a `midle serve` process.

The figures of issue 33 on the robot arm (task.dt 0.2 s): one person at a time with a PPO
policy that tracks theta with the command filter, a step per task.dt as a person sends them
(target p99 <= 5 ms; the server's work that waits for no reply runs between steps), eight people at once
at 5 Hz (target p99 <= 50 ms on 2 cores), and one person with the planner through f_phi
(target p99 <= 50 ms), as served (its warm-started steps run ``midle serve``'s default
--warm-iterations) and with every step running the policy's teach.mpc iterations (today's
planner, --warm-iterations 0). The price of the served planner in teaching: Active Teach's
theta-error AUC in `midle evaluate` with the policy's settings and with the serving
warm_iterations, on the same model and seeds (target: within 1.05x). ``compute_ms`` is what
the server reports per step: from the step's arrival at the server to its reply, the belief
update and the correction (under load, the wait for the worker and the interpreter too);
``round_trip_ms`` is the client's, loopback and encoding included; every step counts (the
server pays its first calls before it serves). The machine's load average is recorded beside
them: on shared cores the figures are only comparable with numbers measured right before or after.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
ARM_POLICIES = [  # (key, argv after `midle`): demos, the command filter's f_phi, a PPO robot and a planner on it
    ("demos", ["simulate", "--task", "robot-arm", "--episodes", "20"]),
    ("model", ["fit", "--epochs", "3", "--set", "fit.arch=gradient-step", "--set", "fit.start=episode", "--set", "fit.response_episodes=0"]),
    ("ppo", ["teach", "--baseline", "active-teach", "--timesteps", "2048", "--n-envs", "8", "--set", "teach.n_steps=64",
             "--set", "teach.batch_size=64"]),
    ("mpc", ["teach", "--baseline", "active-teach", "--planner", "mpc"]),
]


def _midle(argv: list[str], store: Path) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-m", "midle_cli", *argv, "--store", str(store), "--json"], capture_output=True, text=True,
                          check=True, env=env)
    return dict(json.loads(done.stdout))


AUC_SEEDS = 4  # evaluate's seeds (of 10 episodes) for the planners' AUC: today's planner costs seconds a step


@contextmanager
def _server(store: Path, policy: str, *options: str) -> Iterator[str]:
    """A `midle serve` process on a free loopback port (its own interpreter, as a lab runs it); yields its URL."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "midle_cli", "serve", "--policy", policy, "--port", "0", "--store", str(store), *options],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    assert proc.stderr is not None
    line = proc.stderr.readline()
    if "serving ws://" not in line:
        proc.kill()
        raise RuntimeError(f"midle serve did not start: {line}{proc.stderr.read()}")
    try:
        yield line.split("serving ", 1)[1].strip()
    finally:
        proc.terminate()
        proc.wait(timeout=120)


def _sessions(url: str, count: int, seed: int, realtime: bool, steps: int | None = None,
              opened: Callable[[], object] | None = None) -> list[Any]:
    from midle_cli.serve.drive import drive

    return drive(url, sessions=count, seed=seed, realtime=realtime, steps=steps, timeout=600.0, opened=opened)


def _percentiles(prefix: str, values: np.ndarray) -> dict[str, float]:
    return {f"{prefix}_p50": float(np.percentile(values, 50)), f"{prefix}_p99": float(np.percentile(values, 99)),
            f"{prefix}_max": float(values.max())}


def _cpu(prefix: str, values: np.ndarray) -> dict[str, float]:
    """The mean of the server's per-step CPU times: each is counted in scheduler ticks, so only their mean is a cost per step."""
    return {f"{prefix}_mean": float(values.mean())}


def _together(url: str, people: int, seed: int, dt: float) -> tuple[list[Any], float]:
    """``people`` participants at once, each in real time (one step per task.dt), once every session is open (a hello
    builds its robot: it is not timed), participant i's steps a share i / people of dt after the first's, as people who
    started apart; returns their sessions and the steps' wall time."""
    out: list[Any] = [None] * people
    errors: list[BaseException] = []
    barrier = threading.Barrier(people + 1)

    def one(i: int) -> None:
        try:
            out[i] = _sessions(url, 1, seed + i, True, opened=lambda: (barrier.wait(), time.sleep(i * dt / people)))[0]
        except BaseException as exc:  # noqa: BLE001 - raised in the main thread below
            errors.append(exc)
            barrier.abort()

    threads = [threading.Thread(target=one, args=(i,)) for i in range(people)]
    for thread in threads:
        thread.start()
    barrier.wait()
    start = time.perf_counter()
    for thread in threads:
        thread.join()
    if errors:
        raise errors[0]
    return out, time.perf_counter() - start


def _breakdown(store: Path, policy: str, steps: int = 160) -> dict[str, float]:
    """In this process, one session's robot with its belief update (observe) and its correction (act) timed apart (CPU)."""
    import torch

    from midle_cli.artifacts import Store
    from midle_cli.serve.protocol import Hello
    from midle_cli.serve.robot import load_policy
    from midle_cli.serve.session import Session

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the server runs its sessions
    try:
        return _timed_session(Session(load_policy(Store(store), policy), Hello("bench"), "bench"), steps)
    finally:
        torch.set_num_threads(threads)


def _timed_session(session: Any, steps: int) -> dict[str, float]:
    """A session played in this process by the task's default learner, its robot's observe, act and heed (the settle between
    steps) timed apart."""
    import torch

    from midle_cli.learners import Learner, learner_config
    from midle_cli.serve.protocol import Step
    from midle_cli.serve.session import thread_cpu_s

    spent: dict[str, list[float]] = {"observe": [], "act": [], "heed": []}
    for name in spent:
        original = getattr(session.robot, name)

        def timed(*args: Any, _f: Callable[..., Any] = original, _n: str = name) -> Any:
            began = thread_cpu_s()  # CPU time: what the part costs, however busy the cores are
            try:
                return _f(*args)
            finally:
                spent[_n].append(1000.0 * (thread_cpu_s() - began))

        setattr(session.robot, name, timed)
    task = session.task
    generator = torch.Generator().manual_seed(0)
    state, theta0 = task.initial(1, generator, demo=False)
    learner = Learner(task, learner_config(task, None))
    ls = learner.init(theta0)
    for t in range(steps):
        u_h = learner.act(ls, state, generator)
        reply = session.step(Step(t, state.x[0].numpy(), u_h[0].numpy()))
        session.settle()  # as the server does between steps
        u = torch.as_tensor(reply["u"])[None]
        next_state = task.advance(state, task.next_state(state, u))
        ls = learner.update(ls, state, u_h, u, next_state.x)
        state = next_state
    return {f"live_ppo_filter_{name}_cpu_ms_mean": float(np.mean(times[1:])) for name, times in spent.items()}  # the first
    # call of each, in this process, pays for first calls


def _planners(store: Path, policy: str) -> dict[str, Any]:
    """One person with the planner as served (its warm-started steps' default iterations), then with the policy's own."""
    out: dict[str, Any] = {}
    for key, options, steps in (("live_planner", (), 40), ("live_planner_full", ("--warm-iterations", "0"), 6)):
        with _server(store, policy, *options) as url:
            planned = _sessions(url, 1, seed=0, realtime=True, steps=steps)  # its search for the next step runs between steps
        out |= _percentiles(f"{key}_compute_ms", planned[0].compute_ms)
        out |= _cpu(f"{key}_cpu_ms", planned[0].cpu_ms)
        out |= _percentiles(f"{key}_warm_compute_ms", planned[0].compute_ms[1:])  # a session's first step has no plan to start from
        out |= _cpu(f"{key}_warm_cpu_ms", planned[0].cpu_ms[1:])
        out[f"{key}_steps"] = len(planned[0].compute_ms)
        out[f"{key}_ready_ms"] = planned[0].ready_ms  # hello to ready: the first plan is searched there where the planner searches ahead
        print(f"live: {key}: {out}", file=sys.stderr, flush=True)
    return out


def _planner_auc(store: Path, policy: str) -> dict[str, Any]:
    """Active Teach's theta-error AUC in evaluate (same model and seeds) with today's planner and with the served one."""
    from midle_cli.serve.robot import SERVE_WARM_ITERATIONS

    served = _midle(["teach", "--baseline", "active-teach", "--planner", "mpc", "--set",
                     f"teach.mpc.warm_iterations={SERVE_WARM_ITERATIONS}", "--set", "teach.mpc.ahead=true"], store)["artifact"]["id"]
    out: dict[str, Any] = {"live_planner_auc_seeds": AUC_SEEDS, "live_planner_auc_warm_iterations": SERVE_WARM_ITERATIONS}
    per_seed = {}
    for key, ref in (("full", policy), ("served", served)):
        began = time.perf_counter()
        done = _midle(["evaluate", "--policy", ref, "--seeds", str(AUC_SEEDS), "--episodes", "10"], store)
        out[f"live_planner_auc_{key}"] = done["active-teach"]["theta_error_auc"]
        out[f"live_planner_evaluate_{key}_s"] = time.perf_counter() - began
        out["live_planner_auc_passive"] = done["passive-learn"]["theta_error_auc"]
        episodes = pd.read_parquet(Path(done["artifact"]["path"]) / "episodes.parquet")
        per_seed[key] = episodes[episodes["baseline"] == "active-teach"].groupby("seed")["theta_error_auc"].mean()
    out["live_planner_auc_ratio"] = out["live_planner_auc_served"] / out["live_planner_auc_full"]
    ratio = (per_seed["served"] / per_seed["full"]).to_numpy()  # the same seeds' people: the reference's spread is in it
    out |= {"live_planner_auc_ratio_seed_min": float(ratio.min()), "live_planner_auc_ratio_seed_max": float(ratio.max()),
            "live_planner_auc_ratio_seed_se": float(ratio.std(ddof=1) / np.sqrt(len(ratio)))}
    print(f"live: planners' AUC: {out}", file=sys.stderr, flush=True)
    return out


def _policies(store: Path) -> dict[str, str]:
    ids = {key: _midle(argv, store)["artifact"]["id"] for key, argv in ARM_POLICIES}
    print(f"live: store built ({', '.join(f'{k} {v}' for k, v in ids.items())})", file=sys.stderr, flush=True)
    return ids


def live_auc() -> dict[str, Any]:
    """The planners' AUC, on a store of its own built as live's."""
    with tempfile.TemporaryDirectory() as tmp:
        store = Path(tmp) / "store"
        return _planner_auc(store, _policies(store)["mpc"])


def live() -> dict[str, Any]:
    """The figures, each from a fresh server process on the same store."""
    from midle_cli.tasks.robot_arm import RobotArm

    out: dict[str, Any] = {"live_load_avg_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as tmp:
        store = Path(tmp) / "store"
        ids = _policies(store)
        with _server(store, ids["ppo"]) as url:
            one = _sessions(url, 5, seed=0, realtime=True)
        out |= _percentiles("live_ppo_filter_compute_ms", np.concatenate([s.compute_ms for s in one]))
        out |= _percentiles("live_ppo_filter_round_trip_ms", np.concatenate([s.round_trip_ms for s in one]))
        out |= _cpu("live_ppo_filter_cpu_ms", np.concatenate([s.cpu_ms for s in one]))
        out["live_ppo_filter_steps"] = sum(len(s.compute_ms) for s in one)
        out |= _breakdown(store, ids["ppo"])
        print(f"live: one person, PPO + filter: {out}", file=sys.stderr, flush=True)
        with _server(store, ids["ppo"]) as url:
            eight, wall = _together(url, 8, seed=100, dt=RobotArm().dt)
        out |= _percentiles("live_eight_ppo_compute_ms", np.concatenate([s.compute_ms for s in eight]))
        out |= _percentiles("live_eight_ppo_round_trip_ms", np.concatenate([s.round_trip_ms for s in eight]))
        out |= _cpu("live_eight_ppo_cpu_ms", np.concatenate([s.cpu_ms for s in eight]))
        out["live_eight_ppo_steps_per_s"] = sum(len(s.compute_ms) for s in eight) / wall
        print(f"live: eight at once: {out}", file=sys.stderr, flush=True)
        out |= _planners(store, ids["mpc"])
    out["live_load_avg_end"] = os.getloadavg()[0]
    out["live_cores"] = os.cpu_count() or 0
    return out
