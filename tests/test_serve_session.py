"""One live session: the robot and its belief as evaluate runs them, the safety clamp, the watchdog, pause/resume/stop, bad steps."""

from __future__ import annotations

import json
import threading
from typing import Any

import numpy as np
import pytest
import torch
from live_data import LiveStore

from midle_cli.artifacts import Store
from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.errors import ArtifactError, UsageError
from midle_cli.learners import learner_config
from midle_cli.serve.drive import play
from midle_cli.serve.protocol import Hello, ProtocolError, Step, encode
from midle_cli.serve.robot import LivePolicy, load_policy
from midle_cli.serve.server import Conversation, Hub
from midle_cli.serve.session import WATCHDOG_DTS, Session, Turns
from midle_cli.stages.evaluate import run_job


class LocalClient:
    """The client's methods over a Conversation in this process (JSON text, as a debugging client sends)."""

    def __init__(self, hub: Hub):
        self.talk, self.t = Conversation(hub), 0

    def request(self, message: dict[str, Any]) -> dict[str, Any]:
        text = json.dumps({k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in message.items()})
        reply = json.loads(encode(self.talk.answer(text), binary=False))
        assert reply["type"] != "error", reply
        return {k: np.asarray(v) if isinstance(v, list) and v and isinstance(v[0], float) else v for k, v in reply.items()}

    def hello(self, participant: str, condition: str = "", **fields: Any) -> dict[str, Any]:
        self.t = 0
        return self.request({"type": "hello", "participant": participant, "condition": condition, **fields})

    def step(self, x: Any, u_h: Any, *, theta: Any = None) -> Any:
        from midle_cli.client import Action

        r = self.request({"type": "step", "t": self.t, "x": x, "u_h": u_h, "theta": theta})
        self.talk.settle()  # as a transport does once the reply is out
        self.t += 1
        return Action(r["t"], r["u_r"], r["u"], r["a"], r["theta_hat"], r["theta_std"], r["compute_ms"], r["watchdog"], r["paused"], r["cpu_ms"])

    def end(self, x: Any = None) -> dict[str, Any]:
        return self.request({"type": "end", "x": x})


def reference(policy: LivePolicy, seed: int) -> dict[str, np.ndarray]:
    """Evaluate's own rollout of this policy's baseline for one episode of ``seed``: its per-step columns."""
    task = policy.task
    spec = {"baseline": policy.info["baseline"], "seed": seed, "seeds": [seed], "episodes": 1, "task": TaskRecord.of(task).to_json(),
            "learner": learner_config(task, None).to_json(), "alpha": policy.alpha, "physics": "linear", "random_scale": None,
            "policy": str(policy.artifact.path), "info": policy.info, "model": str(policy.model),
            "people": "prior", "streams": "shared"}  # as `midle drive` draws a session: theta_0 the task's, from Generator(seed)
    return run_job(spec)


@pytest.mark.parametrize("kind", ["ppo", "mpc", "mpc-served"])
def test_a_live_session_runs_the_robot_and_its_belief_exactly_as_evaluate_does(live_store: LiveStore, kind: str) -> None:
    from midle_cli.serve.robot import serving

    store = Store(live_store.root)
    policy = load_policy(store, getattr(live_store, kind.split("-")[0]))
    policy = serving(policy, None) if kind == "mpc-served" else policy  # its plans searched between steps (teach.mpc.ahead)
    hub = Hub(store, policy)
    task = hub.policy.task
    played = play(LocalClient(hub), task, learner_config(task, None), "p1", "", seed=4)  # type: ignore[arg-type]
    rows = reference(policy, seed=4)
    assert np.abs(played.theta - rows["theta"]).max() <= 1e-6
    assert np.abs(played.theta_hat - rows["theta_hat"]).max() <= 1e-6
    assert np.abs(played.u - rows["u"]).max() <= 1e-12
    assert played.frames == task.steps
    # the belief moved with the person's commands: theta^ is not the robot's prior at every step
    assert np.abs(played.theta_hat[-1] - played.theta_hat[0]).max() > 1e-4


def session(live_store: LiveStore, clock: list[float] | None = None, policy: str | None = None, **hello: Any) -> Session:
    store = Store(live_store.root)
    now = clock if clock is not None else [0.0]
    return Session(load_policy(store, policy or live_store.ppo), Hello("p1", **hello), "test", clock=lambda: now[0])


def step(s: Session, t: int, x: float = 0.4, u: float = 0.1) -> dict[str, Any]:
    return s.step(Step(t, np.array([x, 0.0]), np.array([u])))


class LoudRobot:
    """A robot that asks for five times the bound, to test the clamp."""

    def __init__(self, sign: float):
        self.sign = sign

    def act(self, t: int, state: Any, u_h: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        assert bool(torch.isnan(theta).all())  # a live robot is never given a true theta
        return torch.full_like(u_h, 5.0 * self.sign)

    def observe(self, *args: Any) -> None:
        return None

    def belief(self) -> None:
        return None


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_corrections_are_clamped_to_the_bound_and_the_persons_command_passes_through(live_store: LiveStore, sign: float) -> None:
    s = session(live_store)
    s.robot = LoudRobot(sign)  # type: ignore[assignment]
    bound, alpha = s.task.action_bound, s.policy.alpha
    reply = step(s, 0, u=0.3)
    assert reply["a"].tolist() == [sign * bound] and reply["u_r"].tolist() == [0.3 + sign * bound]
    assert reply["u"].tolist() == [0.3 + alpha * sign * bound]  # u = uH + alpha a: the robot only adds to the person's command
    assert reply["theta_hat"] is None and reply["theta_std"] is None


def test_the_watchdog_zeroes_a_late_steps_correction_and_marks_it(live_store: LiveStore) -> None:
    clock = [0.0]
    s, on_time = session(live_store, clock), session(live_store)
    dt = s.task.dt
    first, _ = step(s, 0), step(on_time, 0)
    assert not first["watchdog"] and s.watchdog_due() == pytest.approx(WATCHDOG_DTS * dt)
    clock[0] += WATCHDOG_DTS * dt * 0.99
    assert not step(s, 1)["watchdog"] and not step(on_time, 1)["watchdog"]
    clock[0] += WATCHDOG_DTS * dt * 1.01
    notice = s.watchdog()
    assert notice["type"] == "watchdog" and notice["a"].tolist() == [0.0] and s.watchdog_due() is None  # one notice per wait
    late, reference_reply = step(s, 2, x=0.3, u=-0.2), step(on_time, 2, x=0.3, u=-0.2)
    assert late["watchdog"] and late["a"].tolist() == [0.0] and late["u"].tolist() == [-0.2]
    assert np.abs(reference_reply["a"]).max() > 0  # the robot would have corrected
    assert late["theta_hat"].tolist() == reference_reply["theta_hat"].tolist()  # the belief still saw every step
    assert not step(s, 3)["watchdog"]  # the next on-time step is corrected again


def test_pause_resume_and_stop(live_store: LiveStore) -> None:
    clock = [0.0]
    s = session(live_store, clock)
    step(s, 0)
    assert s.control("pause") == {"type": "paused", "t": 1}
    clock[0] += 100.0  # a long pause is no watchdog
    paused = step(s, 1, u=0.25)
    assert paused["paused"] and not paused["watchdog"] and paused["a"].tolist() == [0.0] and paused["u"].tolist() == [0.25]
    assert s.watchdog_due() is None
    clock[0] += 100.0
    assert s.control("resume") == {"type": "resumed", "t": 2}
    resumed = step(s, 2)
    assert not resumed["paused"] and not resumed["watchdog"] and np.abs(resumed["a"]).max() > 0
    assert s.control("stop") == {"type": "stopped", "session": "test", "frames": 2}  # the last step's frame has no next state
    with pytest.raises(ProtocolError, match="session test is over; fix: send hello") as caught:
        s.handle(Step(3, np.array([0.4, 0.0]), np.array([0.1])))
    assert caught.value.code == "bad_state"


def test_a_bad_step_is_answered_and_the_session_goes_on_unchanged(live_store: LiveStore) -> None:
    clean, noisy = session(live_store), session(live_store)
    hub = Hub(Store(live_store.root), noisy.policy)
    talk = Conversation(hub)
    assert talk.answer('{"type": "hello", "participant": "p1"}')["type"] == "ready"
    answers = [talk.answer(text) for text in (
        '{"type": "step", "t": 0, "x": [0.4, NaN], "u_h": [0.1]}', '{"type": "step", "t": 0, "x": [0.4], "u_h": [0.1]}',
        '{"type": "step", "t": 1, "x": [0.4, 0.0], "u_h": [0.1]}', '{"type": "hello", "participant": "p2"}', "{{")]
    assert [a["code"] for a in answers] == ["non_finite", "bad_shape", "bad_state", "bad_state", "bad_encoding"]
    assert "expects t=0" in answers[2]["message"] and not any(a["fatal"] for a in answers)
    for t, x in enumerate((0.4, 0.35, 0.3)):
        good = talk.answer(json.dumps({"type": "step", "t": t, "x": [x, 0.0], "u_h": [0.1]}))
        assert good["theta_hat"].tolist() == step(clean, t, x=x)["theta_hat"].tolist()
    assert talk.answer('{"type": "end", "x": [0.3, 0.0]}') == {"type": "ended", "session": talk.hub.run.path.name + "-s001", "frames": 3}


def test_a_robot_that_fails_ends_its_session_and_the_server_goes_on(live_store: LiveStore) -> None:
    hub = Hub(Store(live_store.root), load_policy(Store(live_store.root), live_store.ppo))
    talk = Conversation(hub)
    talk.answer('{"type": "hello", "participant": "p1"}')
    assert talk.session is not None
    talk.session.robot.act = lambda *a: (_ for _ in ()).throw(RuntimeError("singular"))  # type: ignore[method-assign]
    failed = talk.answer('{"type": "step", "t": 0, "x": [0.4, 0.0], "u_h": [0.1]}')
    assert failed["code"] == "robot_failed" and failed["fatal"] and "RuntimeError: singular" in failed["message"]
    assert talk.session is None and hub.ended == 1
    assert talk.answer('{"type": "hello", "participant": "p2"}')["type"] == "ready"
    assert talk.session is not None and talk.session.log is not None
    talk.session.log.append = lambda record: (_ for _ in ()).throw(ArtifactError("cannot write the session log: disk full"))  # type: ignore[method-assign]
    lost = talk.answer('{"type": "step", "t": 0, "x": [0.4, 0.0], "u_h": [0.1]}')
    assert lost["code"] == "server_failed" and lost["fatal"] and "disk full" in lost["message"]
    assert talk.session is None and hub.ended == 2
    assert talk.answer('{"type": "hello", "participant": "p3"}')["type"] == "ready"  # the server goes on


def test_the_belief_std_is_the_command_filters_and_the_prior_is_checked(live_store: LiveStore) -> None:
    for policy in (live_store.ppo, live_store.mpc):
        s = session(live_store, policy=policy)
        first = step(s, 0)
        assert first["theta_std"] is not None and (first["theta_std"] > 0).all()
        later = [step(s, t)["theta_std"] for t in range(1, 6)][-1]
        assert (later <= first["theta_std"] + 1e-12).all()  # commands only ever narrow the filter's belief
    with pytest.raises(ProtocolError, match=r"hello.theta_0 \[5.0\] is outside the task's bounds") as caught:
        session(live_store, theta_0=np.array([5.0]))
    assert caught.value.code == "bad_value"


def test_an_oracle_cannot_be_served(live_store: LiveStore, cli: Any) -> None:
    with pytest.raises(UsageError, match=r"is an oracle: its robot reads the person's true theta"):
        load_policy(Store(live_store.root), live_store.oracle)
    result = cli("serve", "--policy", live_store.oracle, "--store", str(live_store.root))
    assert result.exit_code == 2 and "is an oracle" in result.stderr and "Traceback" not in result.stderr


def test_a_served_planner_searches_ahead_with_the_serving_iterations_unless_its_policy_or_the_request_says_otherwise(live_store: LiveStore) -> None:
    import dataclasses

    from midle_cli.serve.robot import SERVE_WARM_ITERATIONS, serving

    store = Store(live_store.root)
    mpc, ppo = load_policy(store, live_store.mpc), load_policy(store, live_store.ppo)
    assert "warm_iterations" not in mpc.info["mpc"]  # the policy sets none
    served = serving(mpc, None)
    assert Session(served, Hello("p"), "s").robot.planner.settings.warm_iterations == SERVE_WARM_ITERATIONS  # type: ignore[attr-defined]
    assert served.info["mpc"] == {**mpc.info["mpc"], "warm_iterations": SERVE_WARM_ITERATIONS, "ahead": True}
    assert serving(mpc, 3).info["mpc"]["warm_iterations"] == 3
    assert serving(mpc, 0) is mpc and serving(ppo, None) is ppo and serving(ppo, 3) is ppo
    own = dataclasses.replace(mpc, info={**mpc.info, "mpc": {**mpc.info["mpc"], "warm_iterations": 2}})
    assert serving(own, None).info["mpc"]["warm_iterations"] == 2 and serving(own, 4).info["mpc"]["warm_iterations"] == 4
    afresh = dataclasses.replace(mpc, info={**mpc.info, "mpc": {**mpc.info["mpc"], "warm_start": False}})
    assert serving(afresh, None).info["mpc"]["ahead"] is False  # all its iterations would run in every gap


def test_a_served_planner_given_the_start_plans_its_first_step_before_ready_and_the_step_only_chooses(live_store: LiveStore) -> None:
    from midle_cli.serve.robot import serving

    store = Store(live_store.root)
    policy = serving(load_policy(store, live_store.mpc), None)
    x0 = np.array([0.4, 0.0])
    searched: list[int] = []
    planner_type = type(Session(policy, Hello("p"), "s").robot.planner)  # type: ignore[attr-defined]
    original = planner_type.search

    def counted(self: Any, *args: Any) -> torch.Tensor:
        searched.append(args[-1])
        return original(self, *args)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(planner_type, "search", counted)
        Session(load_policy(store, live_store.mpc), Hello("p", x_0=x0), "s")
        assert searched == []  # a planner that does not search ahead plans at its first step, as evaluate runs it
        s = Session(policy, Hello("p", x_0=x0), "s")
        assert searched == [s.robot.planner.settings.iterations]  # type: ignore[attr-defined]
        s.step(Step(0, x0, np.array([0.1])))
        assert len(searched) == 1  # the step chose among the plans searched at hello
        s.settle()
        assert searched[1:] == [policy.info["mpc"]["warm_iterations"]]  # the next step's search, between steps


def test_negative_warm_iterations_are_a_usage_error() -> None:
    from midle_cli.serve.service import ServeRequest

    with pytest.raises(UsageError, match=r"--warm-iterations must be >= 0 \(0: the policy's own teach.mpc\), got -1"):
        ServeRequest(warm_iterations=-1).check()



def _filter(s: Session) -> Any:
    """The command filter inside a session's robot (a PPO robot's model of the human, or a planner's)."""
    human = getattr(s.robot, "human", None) or s.robot.planner.model  # type: ignore[attr-defined]
    return human.belief


def test_settling_between_steps_leaves_every_answer_as_it_was(live_store: LiveStore) -> None:
    """The filter's update on a step's command, run by settle after the reply, gives the same answers as a session whose
    steps do it themselves; the step after a settle does not do it again, and a settle that fails leaves it to the step."""
    for policy in (live_store.ppo, live_store.mpc):
        plain, settled = session(live_store, policy=policy), session(live_store, policy=policy)
        conditioned: list[str] = []
        filt = _filter(settled)
        update = filt.condition
        filt.condition = lambda *a, _f=update, _c=conditioned: (_c.append("x"), _f(*a))[1]
        for t in range(6):
            x, u = 0.4 - 0.05 * t, 0.1 + 0.02 * t
            a, b = step(plain, t, x, u), step(settled, t, x, u)
            for key in ("theta_hat", "theta_std", "u_r"):
                assert np.array_equal(a[key], b[key]), (policy, t, key)
            before = len(conditioned)
            settled.settle()
            settled.settle()  # a second settle has nothing left to do
            assert len(conditioned) == before + 1 and settled.settled
        assert len(conditioned) == 6 and not plain.settled
        step(settled, 6)
        filt.condition = lambda *a: (_ for _ in ()).throw(RuntimeError("singular"))
        settled.settle()  # fails quietly: the robot is as it was, and the next step does the update itself
        with pytest.raises(ProtocolError, match="RuntimeError: singular") as caught:
            step(settled, 7)
        assert caught.value.code == "robot_failed" and settled.closed


def test_steps_take_turns_and_a_settle_waits_for_every_waiting_step() -> None:
    """One step runs at a time; once it ends, a step that waits goes before a settle that waited longer."""
    turns, order = Turns(), []
    running, release = threading.Event(), threading.Event()

    def first() -> None:
        with turns.step():
            running.set()
            release.wait(10)
            order.append("first step")

    def then(kind: str) -> None:
        with turns.step() if kind == "step" else turns.gap():
            order.append(kind)

    a = threading.Thread(target=first)
    a.start()
    assert running.wait(10)
    gap = threading.Thread(target=then, args=("settle",))
    gap.start()
    waiting = threading.Thread(target=then, args=("step",))
    waiting.start()
    for _ in range(1000):  # until the second step is queued (no timing: the order below holds however late the threads run)
        if turns._waiting == 1:
            break
        threading.Event().wait(0.01)
    release.set()
    for thread in (a, gap, waiting):
        thread.join(10)
    assert order == ["first step", "step", "settle"]


def test_no_garbage_collection_runs_during_a_steps_turn() -> None:
    """A collection takes milliseconds: a step's turn holds it off, and leaves the collector as it found it."""
    import gc

    turns = Turns()
    assert gc.isenabled()
    with turns.step():
        assert not gc.isenabled()
    assert gc.isenabled()
    gc.disable()
    try:
        with turns.step():
            pass
        assert not gc.isenabled()  # a caller that runs without the collector keeps it off
    finally:
        gc.enable()
    with turns.gap():
        assert gc.isenabled()  # the gaps between steps are where collections run
