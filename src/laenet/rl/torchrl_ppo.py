"""TorchRL's own PPO (MAPPO for a fleet, in the shape of TorchRL's multi-agent PPO tutorial) on laenet's TorchRL
adapter (:mod:`laenet.env.torchrl`): an outside reference for laenet's trainer (docs/results.md). It needs the
optional extra ``torchrl``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.collectors import Collector
from torchrl.data.replay_buffers import ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.data.replay_buffers.storages import LazyTensorStorage
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from laenet.env.torchrl import GROUP, LaenetTorchRLEnv, TorchRLPolicy, make_env
from laenet.model import seeds
from laenet.model.rewards import RewardFn
from laenet.model.scenario import Scenario


@dataclass(frozen=True)
class TorchRLPPOConfig:
    """TorchRL PPO settings; the defaults are laenet's :class:`laenet.rl.config.PPOConfig` where both have the
    setting (budget, envs x slots, minibatches, epochs, learning rate and its linear decay, gamma, lambda, clip,
    64-64 tanh networks, gradient clipping)."""

    total_steps: int = 200_000
    num_envs: int = 256
    num_steps: int = 16
    num_minibatches: int = 4
    update_epochs: int = 5
    learning_rate: float = 2e-3
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_coef: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: int = 64
    reward_scale: float = 0.1  # rewards (Mbit of backlog) times this before GAE, as a fixed RewardScaling
    seed: int = 0

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def num_iterations(self) -> int:
        return max(1, self.total_steps // self.batch_size)


def ppo_modules(env: LaenetTorchRLEnv, hidden: int = 64) -> tuple[ProbabilisticActor, TensorDictModule]:
    """The actor (a TanhNormal over the action bounds) and critic of TorchRL's PPO tutorials: for a fleet a
    :class:`MultiAgentMLP` actor with parameters shared by the UAVs and a centralised critic on the global state
    giving every UAV the team's value; for one UAV plain MLPs."""
    act_dim = 3
    if env.fleet:
        k, obs_dim = env.num_uavs, env.core.obs_dim
        net = nn.Sequential(
            MultiAgentMLP(
                obs_dim,
                2 * act_dim,
                k,
                centralized=False,
                share_params=True,
                depth=2,
                num_cells=hidden,
                activation_class=nn.Tanh,
                device=env.device,
            ),
            _NormalParamSplit(),
        )
        keys: list[NestedKey] = [(GROUP, "loc"), (GROUP, "scale")]
        policy = TensorDictModule(net, in_keys=[(GROUP, "observation")], out_keys=keys)
        critic_net = nn.Sequential(_mlp(env.core.state_dim, hidden, 1, env.device), _Expand(k))
        critic = TensorDictModule(critic_net, in_keys=["state"], out_keys=[(GROUP, "state_value")])
    else:
        policy = TensorDictModule(
            nn.Sequential(_mlp(env.core.obs_dim, hidden, 2 * act_dim, env.device), _NormalParamSplit()),
            in_keys=["observation"],
            out_keys=["loc", "scale"],
        )
        critic = TensorDictModule(
            _mlp(env.core.obs_dim, hidden, 1, env.device), in_keys=["observation"], out_keys=["state_value"]
        )
        keys = ["loc", "scale"]
    spec = env.full_action_spec_unbatched[env.action_key]
    actor = ProbabilisticActor(
        policy,
        in_keys=keys,
        out_keys=[env.action_key],
        spec=env.full_action_spec_unbatched,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
        return_log_prob=True,
        log_prob_key=(GROUP, "sample_log_prob") if env.fleet else "sample_log_prob",
    )
    return actor, critic


def _mlp(in_dim: int, hidden: int, out_dim: int, device: torch.device) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(in_dim, hidden, device=device),
        nn.Tanh(),
        nn.Linear(hidden, hidden, device=device),
        nn.Tanh(),
        nn.Linear(hidden, out_dim, device=device),
    )


class _NormalParamSplit(nn.Module):
    """``(..., 2 d)`` to a TanhNormal's ``loc`` and a positive ``scale`` (TorchRL's ``NormalParamExtractor``)."""

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, scale = x.chunk(2, dim=-1)
        return loc, nn.functional.softplus(scale + math.log(math.e - 1.0)).clamp_min(1e-4)


class _Expand(nn.Module):
    """The team value ``(E, 1)`` for each of K agents, ``(E, K, 1)``."""

    def __init__(self, agents: int) -> None:
        super().__init__()
        self.agents = agents

    def forward(self, value: torch.Tensor) -> torch.Tensor:
        return value[..., None, :].expand(*value.shape[:-1], self.agents, 1)


@dataclass
class TorchRLPPOResult:
    policy: TorchRLPolicy
    iterations: int
    steps: int
    losses: list[float]


def train_ppo(
    scenario: str | Path | Scenario,
    config: TorchRLPPOConfig = TorchRLPPOConfig(),
    reward: str | RewardFn | None = "bottleneck",
    device: str = "cpu",
) -> TorchRLPPOResult:
    """TorchRL's PPO on the adapter (MAPPO for a fleet): :func:`ppo_modules`, its :class:`Collector` of
    ``num_envs x num_steps`` slots per iteration, :class:`GAE`, and ``update_epochs`` epochs of
    :class:`ClipPPOLoss` (normalised advantages, clipped value loss) over shuffled minibatches with Adam.
    Training plays laenet's training episodes of ``config.seed`` (docs/mdp.md#seeds), as ``laenet train``, and
    seeds torch's global generator with it (initial weights, action noise, minibatch order), as TorchRL's
    scripts do."""
    torch.manual_seed(config.seed)
    env = make_env(
        scenario, config.num_envs, seed=seeds.training_episode_seed(config.seed), device=device, reward=reward
    )
    actor, critic = ppo_modules(env, config.hidden)
    fleet = env.fleet
    group = (GROUP,) if fleet else ()
    loss_module = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=config.clip_coef,
        entropy_bonus=config.ent_coef > 0,
        entropy_coeff=config.ent_coef,
        critic_coeff=config.vf_coef,
        loss_critic_type="l2",
        normalize_advantage=True,
        clip_value=config.clip_coef,
    )
    loss_module.set_keys(
        reward=(*group, "reward"),
        action=(*group, "action"),
        value=(*group, "state_value"),
        done=(*group, "done"),
        terminated=(*group, "terminated"),
        sample_log_prob=(*group, "sample_log_prob"),
    )
    loss_module.make_value_estimator(gamma=config.gamma, lmbda=config.gae_lambda)
    estimator: GAE = loss_module.value_estimator
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=config.learning_rate, eps=1e-5)
    iterations = config.num_iterations
    collector = Collector(
        env,
        actor,
        frames_per_batch=config.batch_size,
        total_frames=iterations * config.batch_size,
        device=device,
        auto_register_policy_transforms=False,
    )
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(config.batch_size, device=device),
        sampler=SamplerWithoutReplacement(),
        batch_size=config.batch_size // config.num_minibatches,
    )
    losses: list[float] = []
    reward_key = ("next", *group, "reward")
    for iteration, data in enumerate(collector):
        data.set(reward_key, data.get(reward_key) * config.reward_scale)
        with torch.no_grad():
            estimator(
                data, params=loss_module.critic_network_params, target_params=loss_module.target_critic_network_params
            )
        buffer.extend(data.reshape(-1))
        for group_ in optimizer.param_groups:
            group_["lr"] = config.learning_rate * (1.0 - iteration / iterations)
        for _ in range(config.update_epochs * config.num_minibatches):
            batch = buffer.sample()
            terms = loss_module(batch)
            loss = terms["loss_objective"] + terms["loss_critic"] + terms.get("loss_entropy", 0.0)
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(loss_module.parameters(), config.max_grad_norm)
            optimizer.step()
            losses.append(float(loss.detach()))
        collector.update_policy_weights_()
    collector.shutdown()
    name = "torchrl-mappo" if fleet else "torchrl-ppo"
    return TorchRLPPOResult(TorchRLPolicy(name, actor, fleet), iterations, iterations * config.batch_size, losses)


__all__ = ["LaenetTorchRLEnv", "TorchRLPPOConfig", "TorchRLPolicy", "make_env", "ppo_modules", "train_ppo"]
