"""Policy artifacts are tensors plus JSON: the rebuilt network acts exactly as the trained one, and no file is unpickled."""

from __future__ import annotations

import json
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from midle_cli.artifacts import policy_io
from midle_cli.errors import ArtifactError
from midle_cli.tasks import LunarLander
from midle_cli.teaching import TeachingVecEnv, human_model


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (Path.mkdir, (self.marker,))


@pytest.fixture(scope="module")
def ppo():
    from stable_baselines3 import PPO

    env = TeachingVecEnv(LunarLander(), human_model("static", LunarLander()), 0.5, 4, seed=3)
    model = PPO("MlpPolicy", env, n_steps=16, batch_size=32, n_epochs=1, policy_kwargs={"net_arch": [8, 8]}, seed=3, device="cpu")
    model.learn(total_timesteps=64)
    return model


def test_the_rebuilt_policy_gives_the_trained_policys_actions_and_log_probabilities(ppo, tmp_path) -> None:
    policy_io.write(tmp_path, ppo, {"baseline": "static-assist"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.json", "policy.pt"]
    policy, info = policy_io.read(tmp_path)
    assert info["policy_type"] == "sb3-actor-critic" and info["baseline"] == "static-assist"
    assert info["network"]["net_arch"] == [8, 8] and info["network"]["observation_space"]["low"][0] is None
    obs = np.random.default_rng(0).normal(size=(32, ppo.observation_space.shape[0])).astype(np.float32)
    assert np.array_equal(policy.predict(obs, deterministic=True)[0], ppo.predict(obs, deterministic=True)[0])
    actions = torch.as_tensor(np.random.default_rng(1).uniform(-1, 1, size=(32, ppo.action_space.shape[0])), dtype=torch.float32)
    with torch.no_grad():
        mine = policy.evaluate_actions(torch.as_tensor(obs), actions)
        theirs = ppo.policy.evaluate_actions(torch.as_tensor(obs), actions)
    for a, b in zip(mine, theirs):
        assert torch.equal(a, b)


def test_a_stable_baselines3_zip_is_refused_unread_even_with_a_payload_inside(ppo, tmp_path) -> None:
    marker = tmp_path / "ran"
    ppo.save(tmp_path / "policy.zip")
    with zipfile.ZipFile(tmp_path / "policy.zip", "a") as z:
        z.writestr("extra.pkl", pickle.dumps(_Payload(marker)))
    (tmp_path / "policy.json").write_text(json.dumps({"baseline": "oracle"}))
    for read in (policy_io.read_info, policy_io.read):
        with pytest.raises(ArtifactError, match=r"policy.zip: a policy in the first format .* fix: re-run `midle teach`"):
            read(tmp_path)
    assert not marker.exists()


def test_a_pickle_in_place_of_the_tensors_never_runs(ppo, tmp_path) -> None:
    marker = tmp_path / "ran"
    policy_io.write(tmp_path, ppo, {})
    torch.save({"weights": _Payload(marker)}, tmp_path / "policy.pt")  # a zip of torch's own layout, with a payload
    with pytest.raises(ArtifactError, match=r"policy.pt: not a file of tensors .*nothing in it was run"):
        policy_io.read(tmp_path)
    (tmp_path / "policy.pt").write_bytes(pickle.dumps(_Payload(marker)))
    with pytest.raises(ArtifactError, match=r"policy.pt: not a file of tensors"):
        policy_io.read(tmp_path)
    assert not marker.exists()


def test_a_planner_policy_is_settings_alone_and_an_unknown_network_is_refused(ppo, tmp_path) -> None:
    policy_io.write_info(tmp_path, {"policy_type": "mpc", "mpc": {"horizon": 5}})
    assert policy_io.read_info(tmp_path)["mpc"] == {"horizon": 5}
    with pytest.raises(ArtifactError, match=r"policy_type 'mpc' has no network to load"):
        policy_io.read(tmp_path)
    policy_io.write(tmp_path, ppo, {})
    info = json.loads((tmp_path / "policy.json").read_text())
    info["network"]["activation_fn"] = "os.system"
    (tmp_path / "policy.json").write_text(json.dumps(info))
    with pytest.raises(ArtifactError, match=r"the network description is not usable .*os.system"):
        policy_io.read(tmp_path)
