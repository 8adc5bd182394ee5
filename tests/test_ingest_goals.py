"""The mapping's goals and command types, `ingest --episodes`, operators in the template, and what `task identify` warns of."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from midle_cli.artifacts import demos as demos_io
from midle_cli.ingest.assemble import phases

ROOT = Path(__file__).resolve().parents[1]
BASE = '[source]\ntime = "t"\nepisode = "ep"\n[signals]\nstate = ["x0", "x1", "x2"]\ncommand = ["a0", "a1", "a2"]\n'


def _log(path: Path, k: float = 0.2, steps: int = 30, episodes: int = 3) -> pd.DataFrame:
    """Position-target logs: x' = x + k (a - x), the hand (h) closed from step 10 to 20, a phase column p."""
    rng = np.random.default_rng(1)
    rows = []
    for e in range(episodes):
        x = np.array([0.5, 0.0, 0.2]) + 0.01 * e
        for t in range(steps):
            a = x + 0.05 * rng.normal(size=3) + 0.02
            rows.append({"t": t * 0.1, "ep": e, **{f"x{i}": x[i] for i in range(3)}, **{f"a{i}": a[i] for i in range(3)},
                         "h": 0.5 if 10 <= t < 20 else 0.9, "p": 0 if t < 15 else 1})
            x = x + k * (a - x)
    frame = pd.DataFrame(rows)
    frame.to_csv(path, index=False)
    return frame


def _ingest(cli, store: Path, log: Path, mapping: str, tmp_path: Path, *extra: str) -> tuple[dict, demos_io.DemosData]:
    (tmp_path / "map.toml").write_text(mapping)
    result = cli("ingest", str(log), "--task", "robot-arm", "--mapping", str(tmp_path / "map.toml"), "--fps", "10", *extra,
                 "--store", str(store), "--json")
    assert result.exit_code == 0, result.stderr
    out = json.loads(result.stdout)
    return out, demos_io.read(Path(out["artifact"]["path"]))


def test_a_position_target_is_stored_as_its_gap_to_the_state_and_the_goal_as_each_episodes_final_state(cli, store, tmp_path) -> None:
    frame = _log(tmp_path / "log.csv")
    mapping = BASE.replace('episode = "ep"\n', 'episode = "ep"\ncommand_type = "target"\n') + 'goal = "final"\n'
    out, data = _ingest(cli, store, tmp_path / "log.csv", mapping, tmp_path)
    first = frame[frame.ep == 0]
    x, a = first[["x0", "x1", "x2"]].to_numpy(), first[["a0", "a1", "a2"]].to_numpy()
    k = int(data.episodes["length"][0])
    assert np.allclose(data.frames["action"][:k], (a - x)[:k], atol=1e-6)
    assert np.allclose(data.frames["observation.goal"][:k], x[k], atol=1e-6)  # the episode's last state, for every frame
    assert "action (target - state)" in out["derived"] and "observation.goal (final state)" in out["derived"]
    info = json.loads((Path(out["artifact"]["path"]) / "meta/info.json").read_text())
    assert info["midle"]["ingest"]["command_type"] == "target" and info["features"]["action"]["names"] == ["a0", "a1", "a2"]


def test_segment_end_goals_follow_a_phase_column_or_a_hand_across_its_threshold(cli, store, tmp_path) -> None:
    frame = _log(tmp_path / "log.csv", episodes=1)
    x = frame[["x0", "x1", "x2"]].to_numpy()
    column = BASE + 'goal = "segment_end"\nsegment = "p"\n'
    _, data = _ingest(cli, store, tmp_path / "log.csv", column, tmp_path)
    assert np.allclose(data.frames["observation.goal"][:15], x[15], atol=1e-6)  # phase 0 ends after frame 14
    assert np.allclose(data.frames["observation.goal"][15:], x[29], atol=1e-6)
    hand = BASE + 'goal = "segment_end"\nsegment = "h"\n[threshold]\nsegment = 0.7\n'
    _, data = _ingest(cli, tmp_path / "s2", tmp_path / "log.csv", hand, tmp_path)
    goal = data.frames["observation.goal"]
    assert np.allclose(goal[:10], x[10], atol=1e-6) and np.allclose(goal[10:20], x[20], atol=1e-6) and np.allclose(goal[20:], x[29], atol=1e-6)


def test_phases_of_a_continuous_signal_keep_their_side_between_the_hysteresis_levels() -> None:
    assert phases(np.array([0.0, 0.0, 1.0, 1.0, 2.0])).tolist() == [0, 0, 1, 1, 2]
    assert phases(np.array([0.9, 0.55, 0.1, 0.45, 0.1, 0.9])).tolist() == [1, 1, 0, 0, 0, 1]
    assert phases(np.array([0.9, 0.5, 0.9]), threshold=0.7).tolist() == [1, 0, 1]


@pytest.mark.parametrize(("mapping", "message"), [
    ('[source]\ncommand_type = "speed"\n', r"\[source\] command_type must be one of velocity, target, delta, got 'speed'"),
    ('[signals]\ngoal = "segment_end"\n', r'goal = "segment_end" needs \[signals\] segment'),
    ('[threshold]\ngoal = 0.5\n', r"\[threshold\] goal = 0.5: only segment takes a threshold"),
])
def test_bad_goal_and_command_type_settings_are_exit_2_naming_the_key(cli, store, tmp_path, mapping, message) -> None:
    import re

    (tmp_path / "map.toml").write_text(mapping)
    _log(tmp_path / "log.csv")
    result = cli("ingest", str(tmp_path / "log.csv"), "--task", "robot-arm", "--mapping", str(tmp_path / "map.toml"), "--store", str(store))
    assert result.exit_code == 2 and re.search(message, result.stderr), result.stderr
    assert not (store / "demos").exists()


def test_episodes_selects_source_episodes_by_position_and_a_bad_spec_is_exit_2(cli, store, tmp_path) -> None:
    example = ROOT / "data/examples/csv"
    result = cli("ingest", str(example / "arm_study.csv"), "--task", "robot-arm", "--mapping", str(example / "mapping.toml"),
                 "--episodes", "1:3", "--store", str(store), "--json")
    assert result.exit_code == 0, result.stderr
    out = json.loads(result.stdout)
    assert out["episodes"] == 2 and out["selected"] == "source episodes 1:3 of 4"
    every = cli("ingest", str(example / "arm_study.csv"), "--task", "robot-arm", "--mapping", str(example / "mapping.toml"),
                "--store", str(store), "--json")
    assert json.loads(every.stdout)["artifact"]["id"] != out["artifact"]["id"]  # the selection is part of the id
    bad = cli("ingest", str(example / "arm_study.csv"), "--task", "robot-arm", "--episodes", "5:2", "--store", str(store))
    assert bad.exit_code == 2 and "--episodes '5:2': '5:2' selects no episode" in bad.stderr


def _two_operators(path: Path) -> None:
    h5py = pytest.importorskip("h5py", reason="the hdf5 extra (make test installs it)")
    with h5py.File(path, "w") as f:
        f.create_group("data").attrs["num_users"] = 2
        f["data"].attrs["env_args"] = json.dumps({"env_kwargs": {"control_freq": 10}})
        for d in range(2):
            g = f.create_group(f"data/demo_{d + 1}")
            for op in range(2):
                g[f"obs/robot{op}_eef_pos"] = np.cumsum(np.full((20, 3), 0.001 * (op + 1)), 0)
                g[f"user_info/{op}/dpos"] = np.full((20, 3), 0.01 * (op + 1))
                g[f"user_info/{op}/timestamp"] = np.arange(20) / 10.0


def test_the_template_of_a_two_operator_file_reads_each_operator_and_ingest_warns_without_it(cli, store, tmp_path) -> None:
    import tomllib

    _two_operators(tmp_path / "handover.hdf5")
    result = cli("ingest", str(tmp_path / "handover.hdf5"), "--print-mapping-template")
    assert result.exit_code == 0, result.stderr
    template = tomllib.loads(result.stdout)
    assert template["source"]["participants"] == {"0": "operator-0", "1": "operator-1"}
    assert template["signals"]["command"] == "user_info/{operator}/dpos" and template["time"]["command"] == "user_info/{operator}/timestamp"
    assert "2 operators (num_users 2, user_info/0, user_info/1" in result.stdout
    (tmp_path / "one.toml").write_text('[signals]\nstate = "obs/robot0_eef_pos"\ncommand = "user_info/0/dpos"\n')
    out = cli("ingest", str(tmp_path / "handover.hdf5"), "--task", "robot-arm", "--mapping", str(tmp_path / "one.toml"),
              "--store", str(store), "--json")
    assert out.exit_code == 0, out.stderr
    assert any("2 operators (num_users 2" in w and "[source] participants" in w for w in json.loads(out.stdout)["warnings"])


def test_task_identify_warns_of_position_targets_and_of_a_goal_at_the_origin_far_from_the_states(cli, store, tmp_path) -> None:
    _log(tmp_path / "log.csv", steps=60, episodes=4)
    _ingest(cli, store, tmp_path / "log.csv", BASE, tmp_path)
    result = cli("task", "identify", "--out", str(tmp_path / "robot.toml"), "--store", str(store), "--json")
    assert result.exit_code == 0, result.stderr
    warnings = json.loads(result.stdout)["warnings"]
    assert any(w.startswith("A is far from I with B about I - A") and 'command_type = \\"target\\"' not in w and
               'command_type = "target"' in w for w in warnings), warnings
    assert any(w.startswith("the goal is the origin") and '"final"' in w for w in warnings), warnings
    assert "# warning: A is far from I" in (tmp_path / "robot.toml").read_text()
