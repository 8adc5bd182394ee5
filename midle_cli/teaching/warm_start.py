"""Behaviour cloning of the model-predictive planner into PPO's policy, before PPO fine-tunes it.

Where the planner teaches better than PPO trained from scratch (the arm), PPO can start from
the planner's behaviour instead of from noise: the planner is rolled out in the teaching MDP
itself (the same human model, start states and rewards PPO trains in), the actor's mean is
regressed on the planner's normalised corrections a / action_bound, the critic on the
discounted return-to-go of those rollouts (so that PPO's first advantages are not those of an
untrained critic), and the actor's log std is set to ``log_std``, the exploration PPO
fine-tunes with (SB3 starts from 0, a std of a whole action bound, which would drown the
cloned corrections in noise).

Measured on the arm's Oracle (docs/history.md): no PPO setting tried came within
1.2x of the planner's theta-error AUC; a clone needs about 200 epochs to fit the planner (a
64 x 64 clone at 50 epochs was no better than PPO from scratch), and PPO fine-tuning the
200-epoch clone matched the planner (0.99x). Off by default: it would change every PPO policy's id.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import Tensor

from midle_cli.planning import Planner
from midle_cli.teaching.mdp import TeachingMDP

if TYPE_CHECKING:
    from stable_baselines3.common.policies import ActorCriticPolicy


class Demonstrations(NamedTuple):
    """The planner's steps in the teaching MDP."""

    obs: Tensor  # (S, obs) what the policy sees
    action: Tensor  # (S, m) the planner's correction / action_bound, in [-1, 1]
    ret: Tensor  # (S,) discounted return-to-go from the step
    episode_return: Tensor  # (episodes,) undiscounted return of each rollout


class CloneFit(NamedTuple):
    """How well the cloned networks reproduce the demonstrations (mean squared errors after the last epoch)."""

    action_mse: float
    value_mse: float


def planner_rollouts(mdp: TeachingMDP, planner: Planner, episodes: int, gamma: float) -> Demonstrations:
    """Roll the planner out for at least ``episodes`` episodes (whole batches of the MDP's environments), recording each step.

    The planner plans through the MDP's own model of the human, from the MDP's state of it.
    """
    task, E, H = mdp.task, mdp.num_envs, planner.settings.horizon
    obs_l: list[Tensor] = []
    act_l: list[Tensor] = []
    ret_l: list[Tensor] = []
    totals: list[Tensor] = []
    obs = mdp.reset()
    for _ in range(-(-episodes // E)):
        z = torch.zeros(E, H, task.m, dtype=torch.float64)
        rewards: list[Tensor] = []
        for _t in range(task.steps):
            start = torch.cat([z[:, 1:], torch.zeros_like(z[:, :1])], dim=1) if planner.settings.warm_start else torch.zeros_like(z)
            z = planner.plan(mdp.s, mdp.state, mdp.u_h, start) if H else z
            a = z[:, 0] if H else torch.zeros(E, task.m, dtype=torch.float64)
            obs_l.append(obs)
            act_l.append(a.detach())
            result = mdp.step(a.detach())
            rewards.append(result.reward)
            obs = result.obs
        ret = torch.zeros(E, dtype=torch.float64)
        back: list[Tensor] = []
        for r in reversed(rewards):  # the episode terminates at its last step: no bootstrap beyond it
            ret = r + gamma * ret
            back.append(ret)
        ret_l.extend(reversed(back))
        totals.append(torch.stack(rewards).sum(0))
    # steps were stored time-major per batch; any order serves a regression
    return Demonstrations(torch.cat(obs_l).float(), torch.cat(act_l).float(), torch.cat(ret_l).float(), torch.cat(totals))


def clone(policy: ActorCriticPolicy, demos: Demonstrations, epochs: int, log_std: float, seed: int,
          batch_size: int = 512, lr: float = 1e-3) -> CloneFit:
    """Fit the actor's mean to the planner's corrections and the critic to its returns (Adam, mini-batches), then set the log std."""
    g = torch.Generator().manual_seed(seed)
    params = [p for name, p in policy.named_parameters() if name != "log_std"]
    opt = torch.optim.Adam(params, lr=lr)
    scale = float(demos.ret.std().clamp_min(1e-6))  # returns in their own units, so the value loss weighs like the action loss
    with torch.no_grad():
        policy.value_net.bias.fill_(float(demos.ret.mean()))  # the critic starts at the mean return and learns the rest
    S = demos.obs.shape[0]

    def losses(idx: Tensor) -> tuple[Tensor, Tensor]:
        features = policy.extract_features(demos.obs[idx])  # one extractor shared by actor and critic (SB3's default)
        latent_pi, latent_vf = policy.mlp_extractor(features)
        mean, value = policy.action_net(latent_pi), policy.value_net(latent_vf)[:, 0]
        return (mean - demos.action[idx]).square().mean(), ((value - demos.ret[idx]) / scale).square().mean()

    policy.train()
    for _ in range(epochs):
        for idx in torch.randperm(S, generator=g).split(batch_size):
            action_loss, value_loss = losses(idx)
            opt.zero_grad()
            (action_loss + value_loss).backward()
            opt.step()
    with torch.no_grad():
        action_loss, value_loss = losses(torch.arange(S))
        policy.log_std.fill_(log_std)
    policy.set_training_mode(False)
    return CloneFit(float(action_loss), float(value_loss) * scale**2)
