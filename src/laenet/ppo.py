"""GAE-PPO for the trajectory MDP with a pluggable reward: ARPO-PPO (``bottleneck``) and ARPO-LLaRA
(``risk_aware``, eq. 35), in the style of CleanRL's single-file ``ppo_continuous_action.py``.

Every step of the algorithm is in this file: separate 64-64 tanh actor and critic with orthogonal init, a
state-independent log-std, observation normalisation and reward scaling by running statistics, rollouts of
``num_steps`` slots in ``num_envs`` batched episodes (:class:`laenet.env.core.BatchedUAVEnv`, no per-env
Python loop), GAE (:func:`compute_gae`) with bootstrapping on truncation, and ``update_epochs`` epochs of the
clipped surrogate (:func:`ppo_loss`) over shuffled minibatches with Adam, linear learning-rate decay and
gradient-norm clipping.

All randomness of training comes from one ``torch.Generator`` (action noise, minibatch order) and the
environment's counter-based streams, so the same seed on the same device gives bitwise the same policy,
and a run resumed from a checkpoint continues exactly the curve of an uninterrupted one.
"""

from __future__ import annotations

import copy
import csv
import importlib.util
import io
import json
import math
import shutil
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from torch import nn
from torch.distributions import Normal

from laenet import seeds
from laenet.env.core import FEATURES_PER_USER, BatchedUAVEnv, ResourceMode
from laenet.errors import LaenetError
from laenet.evaluate import evaluate_policy
from laenet.files import atomic_write_bytes
from laenet.policy_nets import NET_DEFAULTS, POLICY_NETS
from laenet.progress import ProgressLines, is_terminal
from laenet.resources import training_allocator
from laenet.rewards import BUILTIN_REWARDS, RewardContext, RewardFn, RewardOutput, split_reward
from laenet.safety import separation_shield
from laenet.scenario import Scenario

POLICY_FILE = "policy.pt"
CHECKPOINT_FILE = "checkpoint.pt"
PROGRESS_EVERY_S = 10.0  # seconds between progress lines when stderr is not a terminal
METRICS_FILE = "metrics.csv"
CONFIG_FILE = "config.json"
POLICY_FORMAT = "laenet-ppo-policy/1"
CHECKPOINT_FORMAT = "laenet-ppo-checkpoint/3"  # /2: the environment's own state_dict; /3: Adam on one vector
RUN_FILES = (CONFIG_FILE, METRICS_FILE, CHECKPOINT_FILE, POLICY_FILE, "tensorboard")
POLICY_NAMES = {"bottleneck": "ppo", "risk_aware": "llara"}


# ------------------------------------------------------------------------------------------------ config
@dataclass(frozen=True)
class PPOConfig:
    """Hyper-parameters (defaults of docs/model.md#gae-ppo-v-a-gae-ppo-strategy; ``total_steps`` from the
    budget study, the batch layout, epochs and learning rate from the time-to-target study)."""

    total_steps: int = 200_000  # environment slots over all envs
    num_envs: int = 256
    num_steps: int = 16  # slots per env and iteration; batch = num_envs * num_steps
    learning_rate: float = 2e-3
    anneal_lr: bool = True
    gamma: float = 0.99
    gae_lambda: float = 0.95
    num_minibatches: int = 4
    update_epochs: int = 5
    norm_adv: bool = True
    clip_coef: float = 0.2
    clip_vloss: bool = True
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: int = 64
    init_log_std: float = 0.0
    norm_obs: bool = True
    obs_clip: float = 10.0
    norm_reward: bool = True
    reward_clip: float = 10.0
    seed: int = 0
    device: str = "cpu"
    eval_every: int = 10  # iterations between evaluations (and after the last one)
    eval_episodes: int = 32
    eval_seed: int = 10_000
    checkpoint_every: int = 10  # iterations between checkpoints written to the run directory
    policy_net: str = "mlp"  # "mlp": flat 64-64 MLPs; "set": the permutation-invariant set network (SetAgent)

    def __post_init__(self) -> None:
        positive = (
            "total_steps",
            "num_envs",
            "num_steps",
            "num_minibatches",
            "update_epochs",
            "hidden",
            "eval_every",
            "eval_episodes",
            "checkpoint_every",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise LaenetError(f"PPO setting {name} must be at least 1, got {getattr(self, name)}")
        if self.batch_size % self.num_minibatches:
            raise LaenetError(
                f"num_envs * num_steps = {self.batch_size} is not divisible by num_minibatches = {self.num_minibatches}"
            )
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise LaenetError(f"need 0 < gamma <= 1 and 0 <= gae_lambda <= 1, got {self.gamma}, {self.gae_lambda}")
        if self.policy_net not in POLICY_NETS:
            raise LaenetError(f"policy_net must be one of {', '.join(POLICY_NETS)}, got '{self.policy_net}'")
        if self.learning_rate <= 0:
            raise LaenetError(f"learning_rate must be > 0, got {self.learning_rate}")
        if not seeds.TRAINING_SEED_MIN <= self.seed <= seeds.TRAINING_SEED_MAX:
            raise LaenetError(
                f"PPO seed must lie in [{seeds.TRAINING_SEED_MIN}, {seeds.TRAINING_SEED_MAX}], got {self.seed}"
            )

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_iterations(self) -> int:
        return max(1, self.total_steps // self.batch_size)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def for_net(cls, **given: Any) -> PPOConfig:
        """A config of the given fields over the defaults of their ``policy_net`` (:data:`NET_DEFAULTS`)
        over the class defaults: what a user who names a net but not its width, learning rate or
        initial log-std gets."""
        net = given.get("policy_net", cls.policy_net)
        if net not in NET_DEFAULTS:
            raise LaenetError(f"policy_net must be one of {', '.join(POLICY_NETS)}, got '{net}'")
        return cls(**{**NET_DEFAULTS[net], **given})

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PPOConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise LaenetError(f"unknown PPO settings: {', '.join(unknown)}")
        return cls(**data)


# ------------------------------------------------------------------------------------------ normalisers
class RunningMeanStd:
    """Running mean and variance of a stream of batches (parallel Welford, as Gymnasium's wrappers)."""

    def __init__(self, shape: tuple[int, ...], device: torch.device) -> None:
        self.mean = torch.zeros(shape, dtype=torch.float64, device=device)
        self.var = torch.ones(shape, dtype=torch.float64, device=device)
        self.count = 1e-4

    def update(self, x: torch.Tensor) -> None:
        """Fold in a batch ``(B, *shape)``."""
        x = x.to(torch.float64)
        batch_mean, batch_var, batch_count = x.mean(dim=0), x.var(dim=0, unbiased=False), x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + batch_count
        self.mean = self.mean + delta * batch_count / total
        m2 = self.var * self.count + batch_var * batch_count + delta.square() * self.count * batch_count / total
        self.var = m2 / total
        self.count = total

    def state_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.clone(), "var": self.var.clone(), "count": self.count}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.mean = state["mean"].to(self.mean.device)
        self.var = state["var"].to(self.var.device)
        self.count = float(state["count"])


def normalize_obs(obs: torch.Tensor, rms: RunningMeanStd | None, clip: float) -> torch.Tensor:
    """``clip((obs - mean) / sqrt(var + 1e-8))`` in float32; the identity without statistics."""
    if rms is None:
        return obs
    scaled = (obs.to(torch.float64) - rms.mean) / torch.sqrt(rms.var + 1e-8)
    return scaled.clamp(-clip, clip).to(torch.float32)


class RewardScaler:
    """Divide rewards by the running std of the discounted return (Gymnasium's ``NormalizeReward``)."""

    def __init__(self, shape: int | tuple[int, ...], gamma: float, clip: float, device: torch.device) -> None:
        self.gamma = gamma
        self.clip = clip
        self.returns = torch.zeros(shape, dtype=torch.float64, device=device)  # (E,) or (E, W) reward columns
        self.rms = RunningMeanStd((), device)  # one scale for every column

    def __call__(self, reward: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
        """Scale one step's rewards; the discounted return restarts where an episode ended (``done`` (E,))."""
        self.returns = self.returns * self.gamma + reward.to(torch.float64)
        self.rms.update(self.returns.reshape(-1))
        ended = done if self.returns.ndim == 1 else done[:, None]
        self.returns = torch.where(ended, torch.zeros_like(self.returns), self.returns)
        return (reward.to(torch.float64) / torch.sqrt(self.rms.var + 1e-8)).clamp(-self.clip, self.clip)

    def state_dict(self) -> dict[str, Any]:
        return {"returns": self.returns.clone(), "rms": self.rms.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.returns = state["returns"].to(self.returns.device)
        self.rms.load_state_dict(state["rms"])


# ---------------------------------------------------------------------------------------------- networks
_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))  # the constants of torch.distributions.Normal
_ENTROPY_CONSTANT = 0.5 + 0.5 * math.log(2 * math.pi)


def layer_init(layer: nn.Linear, std: float, generator: torch.Generator) -> nn.Linear:
    """Orthogonal weights with gain ``std`` and zero bias (CleanRL's ``layer_init``)."""
    nn.init.orthogonal_(layer.weight, std, generator=generator)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(in_dim: int, hidden: int, out_dim: int, out_std: float, generator: torch.Generator) -> nn.Sequential:
    """``in -> hidden -> hidden -> out`` with tanh, orthogonal init (sqrt(2) hidden, ``out_std`` output)."""
    gain = math.sqrt(2.0)
    return nn.Sequential(
        layer_init(nn.Linear(in_dim, hidden), gain, generator),
        nn.Tanh(),
        layer_init(nn.Linear(hidden, hidden), gain, generator),
        nn.Tanh(),
        layer_init(nn.Linear(hidden, out_dim), out_std, generator),
    )


def _mlp_forward(net: nn.Sequential, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The two tanh layers and the output of an :func:`mlp`: ``(h1, h2, out)``."""
    h1 = torch.addmm(net[0].bias, x, net[0].weight.t()).tanh_()
    h2 = torch.addmm(net[2].bias, h1, net[2].weight.t()).tanh_()
    return h1, h2, torch.addmm(net[4].bias, h2, net[4].weight.t())


class Agent(nn.Module):
    """Separate actor (Gaussian mean, state-independent log-std) and critic.

    For a fleet (MAPPO) the actor is shared by the UAVs and acts on each UAV's observation, the critic is
    centralised: it sees the global state (``state_dim``) and gives one value per reward column
    (``value_dim``: 1 for a team reward, K for rewards per UAV).  By default both see the observation and
    the critic gives one value, the single-UAV agent.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: int = 64,
        init_log_std: float = 0.0,
        seed: int = 0,
        state_dim: int | None = None,
        value_dim: int = 1,
    ) -> None:
        super().__init__()
        generator = torch.Generator().manual_seed(seed)
        self.critic = mlp(obs_dim if state_dim is None else state_dim, hidden, value_dim, 1.0, generator)
        self.actor_mean = mlp(obs_dim, hidden, act_dim, 0.01, generator)
        self.actor_logstd = nn.Parameter(torch.full((1, act_dim), float(init_log_std)))

    def flatten_parameters(self) -> torch.Tensor:
        """Move every parameter into one contiguous vector, in ``parameters()`` order, and return it; the
        parameters become views of it, so that the optimiser and the gradient clipping act on one tensor."""
        flat = nn.Parameter(torch.cat([p.detach().reshape(-1) for p in self.parameters()]))
        offset = 0
        for module in self.modules():
            for name, param in list(module.named_parameters(recurse=False)):
                size = param.numel()
                setattr(module, name, nn.Parameter(flat.detach()[offset : offset + size].view_as(param)))
                offset += size
        return flat

    def get_value(self, state: torch.Tensor) -> torch.Tensor:
        """``(B,)`` values with one reward column, ``(B, value_dim)`` with several."""
        value = _mlp_forward(self.critic, state)[2]
        return value[:, 0] if value.shape[1] == 1 else value

    def action_mean(self, obs: torch.Tensor) -> torch.Tensor:
        """The Gaussian's mean ``(B, act_dim)`` for actor rows ``(B, obs_dim)``."""
        return _mlp_forward(self.actor_mean, obs)[2]

    def distribution(self, obs: torch.Tensor) -> Normal:
        mean = self.action_mean(obs)
        return Normal(mean, self.actor_logstd.expand_as(mean).exp())

    def get_action_and_value(
        self,
        obs: torch.Tensor,
        action: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        state: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample (or score) actions: ``(action, log_prob, entropy, value)``; noise from ``generator``; the
        value of ``state`` (default: of ``obs``).

        The Gaussian's log-density and entropy are written out as :class:`torch.distributions.Normal`
        computes them (the same operations, so the same numbers) without building the distribution and
        checking its arguments on every minibatch.
        """
        mean = self.action_mean(obs)
        log_std = self.actor_logstd.expand_as(mean)
        std = log_std.exp()
        if action is None:
            noise = torch.randn(mean.shape, generator=generator, device=obs.device, dtype=obs.dtype)
            action = mean + std * noise
        log_prob = -((action - mean) ** 2) / (2 * std**2) - std.log() - _LOG_SQRT_2PI
        entropy = _ENTROPY_CONSTANT + std.log()
        return action, log_prob.sum(dim=1), entropy.sum(dim=1), self.get_value(obs if state is None else state)


USER_TOKEN = FEATURES_PER_USER + 2  # a user's features, the served-by-me flag and t / T
REMAINING_POWER = 2.0  # initial exponent of the remaining data in the set actor's attention (docs/results.md)


@dataclass(frozen=True)
class SetLayout:
    """What the set network reads off the environment besides the observation: the number of UAVs (to split the
    rows) and, per UAV, the geometry that turns a target offset into an action: ``area.size / (slot_s v_xy)``,
    ``altitude_max / (slot_s v_z)`` and ``altitude_min / altitude_max`` (``(K, 3)``)."""

    num_uavs: int
    geometry: torch.Tensor

    @classmethod
    def of(cls, env: BatchedUAVEnv) -> SetLayout:
        scenario = env.scenario
        rows = [
            [
                scenario.area.size / (scenario.slot_s * uav.max_speed_xy),
                uav.altitude[1] / (scenario.slot_s * uav.max_speed_z),
                uav.altitude[0] / uav.altitude[1],
            ]
            for uav in env.fleet
        ]
        return cls(env.num_uavs, torch.tensor(rows, dtype=torch.float32, device=env.device))

    def split_obs(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Actor rows ``(B, obs_dim)`` as user tokens ``(B, N, 8)`` (with the served-by-me flag, 1 for one UAV),
        the other UAVs' offsets ``(B, K - 1, 3)`` and ``t / T`` ``(B, 1)``."""
        rows, k, width = obs.shape[0], self.num_uavs, obs.shape[1]
        if k == 1:
            n = (width - 1) // FEATURES_PER_USER
            users = obs[:, :-1].reshape(rows, n, FEATURES_PER_USER)
            return torch.cat([users, users.new_ones(rows, n, 1)], dim=2), obs.new_zeros(rows, 0, 3), obs[:, -1:]
        f = FEATURES_PER_USER + 1
        n = (width - 1 - 3 * (k - 1)) // f
        return obs[:, : f * n].reshape(rows, n, f), obs[:, f * n : -1].reshape(rows, k - 1, 3), obs[:, -1:]

    def split_state(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Critic rows ``(B, state_dim)`` as user features ``(B, N, 7)``, each user's serving UAV as a one-hot
        ``(B, N, K)``, the UAV positions ``(B, K, 3)`` (zeros for one UAV, whose state has none) and ``t / T``."""
        rows, k, width = state.shape[0], self.num_uavs, state.shape[1]
        if k == 1:
            n = (width - 1) // FEATURES_PER_USER
            users = state[:, :-1].reshape(rows, n, FEATURES_PER_USER)
            return users, users.new_ones(rows, n, 1), state.new_zeros(rows, 1, 3), state[:, -1:]
        g = FEATURES_PER_USER + k
        n = (width - 1 - 3 * k) // g
        users = state[:, : g * n].reshape(rows, n, g)
        return (
            users[..., :FEATURES_PER_USER],
            users[..., FEATURES_PER_USER:],
            state[:, g * n : -1].reshape(rows, k, 3),
            state[:, -1:],
        )


def _mean_max(tokens: torch.Tensor) -> torch.Tensor:
    """Mean and max pooling over the token axis: ``(B, M, H) -> (B, 2H)``, zeros for M = 0.  Under autograd
    the max is ``max(dim)``, whose backward scatters to the arg-max (``amax``'s compares every token with the
    max); without it ``amax``, several times faster forward (the same values)."""
    if tokens.shape[1] == 0:
        return tokens.new_zeros(tokens.shape[0], 2 * tokens.shape[2])
    peak = tokens.max(dim=1).values if tokens.requires_grad else tokens.amax(dim=1)
    return torch.cat([tokens.mean(dim=1), peak], dim=1)


def _pool(weight: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
    """The weighted sum of the tokens: ``(B, M)``, ``(B, M, H) -> (B, H)``, by one batched matrix product (no
    ``(B, M, H)`` temporary, forward or backward)."""
    return torch.bmm(weight[:, None], tokens)[:, 0]


class SetActor(nn.Module):
    """The permutation-invariant actor (docs/model.md#set-network): the same weights for any N users and K UAVs.

    A shared encoder maps each user token (its 7 features, the served-by-me flag, ``t / T``) to H features and
    another each other UAV's offset; a context vector pools them (mean over the UAV's own users, mean and max
    over all users, mean and max over the other UAVs, ``t / T``).  Attention over the UAV's own users with data
    left (a UAV's latency depends on its own users only) gives a target point, the attention-weighted mean of
    their offsets; the action is the move toward that point at full speed with the descent to ``altitude_min``
    (with uniform weights, ARPO-GH's move to the centroid) plus a learned residual.  The attention logits are
    a learned score plus ``remaining_power * log(remaining share of the user's data)`` (a learned exponent, 2
    at the start); the scores and the residual start at zero, so the untrained actor flies toward the
    centroid of its users weighted by the square of their remaining data (ARPO-GH's move at the first slot,
    when every user has all of its data left).  The residual acts only while the UAV has two or more users
    with data left: with one, the move straight toward it (ARPO-GH's) is the whole action, whatever the
    weights; a UAV whose users are all done has no target and hovers.
    """

    def __init__(self, hidden: int, act_dim: int, generator: torch.Generator) -> None:
        super().__init__()
        gain = math.sqrt(2.0)
        self.user_in = layer_init(nn.Linear(USER_TOKEN, hidden), gain, generator)
        self.user_hidden = layer_init(nn.Linear(hidden, hidden), gain, generator)
        self.uav_in = layer_init(nn.Linear(3, hidden), gain, generator)
        self.context = layer_init(nn.Linear(5 * hidden + 1, hidden), gain, generator)
        self.attend = layer_init(nn.Linear(hidden, hidden), gain, generator)
        self.score = layer_init(nn.Linear(hidden, 1), 0.0, generator)
        self.remaining_power = nn.Parameter(torch.tensor(REMAINING_POWER))
        self.head = layer_init(nn.Linear(2 * hidden, hidden), gain, generator)
        self.out = layer_init(nn.Linear(hidden, act_dim), 0.0, generator)

    def forward(self, obs: torch.Tensor, layout: SetLayout) -> torch.Tensor:
        """Action means ``(B, act_dim)`` of actor rows ``(B, obs_dim)`` (env-major, UAV-minor for a fleet)."""
        users, others, progress = layout.split_obs(obs)
        rows, n = users.shape[:2]
        phi = self.user_hidden(
            self.user_in(torch.cat([users, progress[:, None].expand(rows, n, 1)], dim=2)).tanh()
        ).tanh()
        own = users[..., FEATURES_PER_USER] > 0.5
        own_share = own.to(phi.dtype) / own.sum(dim=1, keepdim=True).clamp_min(1)
        own_mean = _pool(own_share, phi)
        context = self.context(
            torch.cat([own_mean, _mean_max(phi), _mean_max(self.uav_in(others).tanh()), progress], dim=1)
        ).tanh()
        remaining = users[..., FEATURES_PER_USER - 1]  # the share of the user's data not yet uploaded
        logits = (
            self.score((self.attend(phi) + context[:, None]).tanh())[..., 0]
            + self.remaining_power * remaining.clamp_min(1e-30).log()
        )
        active = own & (remaining > 0)
        has_own = active.any(dim=1, keepdim=True)
        several = active.sum(dim=1, keepdim=True) > 1  # with one user left the move toward it is the whole action
        weight = torch.softmax(logits.masked_fill(~active & has_own, -math.inf), dim=1)
        target = _pool(weight, users[..., :3])  # UAV minus target point, normalised
        residual = self.out(self.head(torch.cat([context, _pool(weight, phi)], dim=1)).tanh())
        geometry = layout.geometry.repeat(rows // layout.num_uavs, 1)
        toward = -target[:, :2] * geometry[:, :1]
        toward = toward / toward.norm(dim=1, keepdim=True).clamp_min(1.0)
        descend = ((geometry[:, 2:] - target[:, 2:]) * geometry[:, 1:2]).clamp(-1.0, 1.0)
        return torch.cat([toward, descend], dim=1) * has_own + residual * several


class SetCritic(nn.Module):
    """The permutation-invariant critic: a shared encoder of each user (its 7 features relative to its serving
    UAV, ``t / T``), its users pooled per UAV with the UAV's position into a UAV token, and the users and UAV
    tokens pooled (mean and max) into one value."""

    def __init__(self, hidden: int, generator: torch.Generator) -> None:
        super().__init__()
        gain = math.sqrt(2.0)
        self.user_in = layer_init(nn.Linear(FEATURES_PER_USER + 1, hidden), gain, generator)
        self.user_hidden = layer_init(nn.Linear(hidden, hidden), gain, generator)
        self.uav_in = layer_init(nn.Linear(hidden + 3, hidden), gain, generator)
        self.head = layer_init(nn.Linear(4 * hidden + 1, hidden), gain, generator)
        self.out = layer_init(nn.Linear(hidden, 1), 1.0, generator)

    def forward(self, state: torch.Tensor, layout: SetLayout) -> torch.Tensor:
        """Values ``(B,)`` of critic rows ``(B, state_dim)``."""
        users, member, uavs, progress = layout.split_state(state)
        rows, n = users.shape[:2]
        phi = self.user_hidden(
            self.user_in(torch.cat([users, progress[:, None].expand(rows, n, 1)], dim=2)).tanh()
        ).tanh()
        groups = torch.einsum("bnk,bnh->bkh", member, phi) / member.sum(dim=1).clamp_min(1.0)[..., None]
        tokens = self.uav_in(torch.cat([groups, uavs], dim=2)).tanh()
        return self.out(self.head(torch.cat([_mean_max(phi), _mean_max(tokens), progress], dim=1)).tanh())[:, 0]


class SetAgent(Agent):
    """:class:`Agent` with the set network (:class:`SetActor`, :class:`SetCritic`) for ``policy_net: set``; its
    PPO gradient comes from autograd.  It reads raw observations (their features are already on unit scales:
    the running normalisation is per position and would tie the weights to one N)."""

    def __init__(
        self, layout: SetLayout, act_dim: int, hidden: int = 64, init_log_std: float = 0.0, seed: int = 0
    ) -> None:
        nn.Module.__init__(self)
        generator = torch.Generator().manual_seed(seed)
        self.critic = SetCritic(hidden, generator)  # type: ignore[assignment]  # Agent's are MLPs
        self.actor_mean = SetActor(hidden, act_dim, generator)  # type: ignore[assignment]
        self.actor_logstd = nn.Parameter(torch.full((1, act_dim), float(init_log_std)))
        self.layout = layout

    def action_mean(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor_mean(obs, self.layout)

    def get_value(self, state: torch.Tensor) -> torch.Tensor:
        return self.critic(state, self.layout)


# ------------------------------------------------------------------------------------- GAE and the loss
def compute_gae(
    rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, next_value: torch.Tensor, gamma: float, lam: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a rollout of shape ``(T, E)`` (or ``(T, E, W)``: W reward columns
    of each env, e.g. one per UAV, sharing the env's ``dones`` ``(T, E)``).

    ``dones[t]`` marks that the transition of step t ended its episode (terminated or truncated; a
    truncated step's reward already holds ``gamma * V(final_obs)``), so nothing is bootstrapped across it.
    ``next_value`` is ``V`` of the observation after the last step.  Returns ``(advantages, returns)`` with
    ``delta_t = r_t + gamma (1 - done_t) V_{t+1} - V_t``, ``A_t = delta_t + gamma lam (1 - done_t) A_{t+1}``
    and ``returns = A + V``.
    """
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(rewards.shape[0])):
        next_values = next_value if t == rewards.shape[0] - 1 else values[t + 1]
        not_done = (1.0 - dones[t].to(rewards.dtype)).reshape(last.shape[:1] + (1,) * (last.ndim - 1))
        delta = rewards[t] + gamma * next_values * not_done - values[t]
        last = delta + gamma * lam * not_done * last
        advantages[t] = last
    return advantages, advantages + values


@dataclass(frozen=True)
class LossTerms:
    """The PPO loss of one minibatch and its diagnostics."""

    loss: torch.Tensor
    policy_loss: torch.Tensor
    value_loss: torch.Tensor
    entropy: torch.Tensor
    ratio: torch.Tensor  # (minibatch,) pi_new / pi_old
    approx_kl: torch.Tensor
    clip_fraction: torch.Tensor


def ppo_loss(
    agent: Agent,
    obs: torch.Tensor,
    actions: torch.Tensor,
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    old_values: torch.Tensor,
    config: PPOConfig,
    state: torch.Tensor | None = None,
) -> LossTerms:
    """Clipped surrogate + (clipped) value loss - entropy bonus on one minibatch.

    The surrogate is over the actor's rows (``obs``, ``actions``, ``old_logprobs``, ``advantages``: one per
    UAV and step for a fleet), the value loss over the critic's (``state``, default ``obs``; ``returns`` and
    ``old_values`` ``(B,)`` or ``(B, W)``).
    """
    _, logprob, entropy, value = agent.get_action_and_value(obs, actions, state=state)
    logratio = logprob - old_logprobs
    ratio = logratio.exp()
    if config.norm_adv:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    policy_loss = torch.max(
        -advantages * ratio, -advantages * ratio.clamp(1.0 - config.clip_coef, 1.0 + config.clip_coef)
    ).mean()
    if config.clip_vloss:
        clipped = old_values + (value - old_values).clamp(-config.clip_coef, config.clip_coef)
        value_loss = 0.5 * torch.max((value - returns).square(), (clipped - returns).square()).mean()
    else:
        value_loss = 0.5 * (value - returns).square().mean()
    entropy_mean = entropy.mean()
    loss = policy_loss - config.ent_coef * entropy_mean + config.vf_coef * value_loss
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - logratio).mean()
        clip_fraction = ((ratio - 1.0).abs() > config.clip_coef).float().mean()
    return LossTerms(loss, policy_loss, value_loss, entropy_mean, ratio.detach(), approx_kl, clip_fraction)


DIAGNOSTICS = ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction")


def _mlp_backward(
    net: nn.Sequential, x: torch.Tensor, h1: torch.Tensor, h2: torch.Tensor, grad_out: torch.Tensor
) -> list[torch.Tensor]:
    """Gradients of an :func:`mlp`'s parameters (in ``net.parameters()`` order) given ``d loss / d out``."""
    grad_h2 = torch.ops.aten.tanh_backward(grad_out @ net[4].weight, h2)
    grad_h1 = torch.ops.aten.tanh_backward(grad_h2 @ net[2].weight, h1)
    return [grad_h1.t() @ x, grad_h1.sum(0), grad_h2.t() @ h1, grad_h2.sum(0), grad_out.t() @ h2, grad_out.sum(0)]


def ppo_gradients(
    agent: Agent,
    obs: torch.Tensor,
    actions: torch.Tensor,
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    old_values: torch.Tensor,
    config: PPOConfig,
    state: torch.Tensor | None = None,
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """The gradient of :func:`ppo_loss` (same arguments) with respect to ``agent.parameters()`` (in that
    order), back-propagated by hand through the two tanh MLPs, and the loss's diagnostics
    (:data:`DIAGNOSTICS`) as one tensor.

    The same numbers as autograd on :func:`ppo_loss` up to float rounding (at an exact tie of the two clipped
    terms autograd splits the gradient in half, this takes the unclipped one), in about half the operations
    and without building a graph: the update's cost on a CPU is mostly the number of operations.
    """
    n = obs.shape[0]
    critic_in = obs if state is None else state
    a1, a2, mean = _mlp_forward(agent.actor_mean, obs)
    c1, c2, value = _mlp_forward(agent.critic, critic_in)
    columns = value.shape[1]
    value = value[:, 0] if columns == 1 else value
    log_std = agent.actor_logstd[0]
    inv_var = torch.exp(-2.0 * log_std)
    diff = actions - mean
    scaled_sq = diff.square() * inv_var  # ((a - mu) / sigma)^2
    logprob = scaled_sq.sum(1).mul_(-0.5) - (log_std.sum() + mean.shape[1] * _LOG_SQRT_2PI)
    logratio = logprob - old_logprobs
    ratio = logratio.exp()
    if config.norm_adv:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    unclipped = -advantages * ratio
    clipped = -advantages * ratio.clamp(1.0 - config.clip_coef, 1.0 + config.clip_coef)
    # d L / d logprob_i = d max(unclipped, clipped) / d ratio * ratio / n (the clipped term is flat where active)
    grad_logprob = torch.where(unclipped >= clipped, unclipped, 0.0).div_(n)
    grad_mean = (grad_logprob[:, None] * diff) * inv_var
    grad_log_std = (grad_logprob[:, None] * (scaled_sq - 1.0)).sum(0, keepdim=True) - config.ent_coef
    error = value - returns
    if config.clip_vloss:
        delta = value - old_values
        error_clipped = old_values + delta.clamp(-config.clip_coef, config.clip_coef) - returns
        sq, sq_clipped = error.square(), error_clipped.square()
        value_sq = torch.maximum(sq, sq_clipped)
        grad_value = torch.where(
            sq >= sq_clipped, error, torch.where(delta.abs() <= config.clip_coef, error_clipped, 0.0)
        )
    else:
        value_sq = error.square()
        grad_value = error
    grad_value = grad_value.mul_(config.vf_coef / value.numel())
    grads = [
        grad_log_std,
        *_mlp_backward(agent.critic, critic_in, c1, c2, grad_value.reshape(-1, columns)),
        *_mlp_backward(agent.actor_mean, obs, a1, a2, grad_mean),
    ]
    entropy = (_ENTROPY_CONSTANT + log_std).sum()
    diagnostics = torch.stack(
        [
            torch.maximum(unclipped, clipped).mean(),
            0.5 * value_sq.mean(),
            entropy,
            ((ratio - 1.0) - logratio).mean(),
            ((ratio - 1.0).abs() > config.clip_coef).float().mean(),
        ]
    )
    return grads, diagnostics


def autograd_gradients(
    agent: Agent,
    obs: torch.Tensor,
    actions: torch.Tensor,
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    old_values: torch.Tensor,
    config: PPOConfig,
    state: torch.Tensor | None = None,
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """:func:`ppo_gradients`' result by autograd on :func:`ppo_loss`, for any agent (the set network's)."""
    terms = ppo_loss(agent, obs, actions, old_logprobs, advantages, returns, old_values, config, state=state)
    parameters = list(agent.parameters())
    grads = torch.autograd.grad(terms.loss, parameters, allow_unused=True)  # one UAV: no other-UAV tokens
    grads = tuple(torch.zeros_like(p) if g is None else g for p, g in zip(parameters, grads, strict=True))
    diagnostics = torch.stack(
        [terms.policy_loss, terms.value_loss, terms.entropy, terms.approx_kl, terms.clip_fraction]
    ).detach()
    return list(grads), diagnostics


# ------------------------------------------------------------------------------------------ the policy
class PPOPolicy:
    """A trained actor as a :class:`laenet.policies.Policy`: the mean action on normalised observations,
    with ARPO's ``(r, P)``."""

    resources: ResourceMode = "arpo"

    def __init__(
        self,
        name: str,
        actor_mean: nn.Module,
        obs_rms: RunningMeanStd | None,
        obs_clip: float,
        obs_dim: int,
        policy_net: str = "mlp",
    ) -> None:
        self.name = name
        self.actor_mean = actor_mean
        self.obs_rms = obs_rms
        self.obs_clip = obs_clip
        self.obs_dim = obs_dim  # of the training scenario (the set network takes any)
        self.policy_net = policy_net
        self.device = next(actor_mean.parameters()).device

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        """The mean action; a fleet's joint action goes through the separation shield
        (:func:`laenet.safety.separation_shield`)."""
        if self.policy_net == "mlp" and obs.shape[-1] != self.obs_dim:
            raise LaenetError(
                f"policy '{self.name}' was trained on observations of size {self.obs_dim} "
                f"but this scenario gives {obs.shape[-1]} ({env.num_users} users, {env.num_uavs} "
                "UAV(s)); a policy trained with --policy-net set serves any number of users and UAVs"
            )
        with torch.no_grad():
            x = normalize_obs(obs.to(self.device), self.obs_rms, self.obs_clip)
            if self.policy_net == "set":
                mean = self.actor_mean(x.reshape(-1, x.shape[-1]), SetLayout.of(env)).view(*x.shape[:-1], -1)
            else:
                mean = self.actor_mean(x)
        action = mean.clamp(-1.0, 1.0).to(obs.device)
        return separation_shield(env, action) if env.num_uavs > 1 else action

    def state_dict(self) -> dict[str, Any]:
        actor: Any = self.actor_mean
        out, first = (actor.out, actor.user_in) if self.policy_net == "set" else (actor[-1], actor[0])
        return {
            "format": POLICY_FORMAT,
            "name": self.name,
            "obs_dim": self.obs_dim,
            "policy_net": self.policy_net,
            "act_dim": int(out.out_features),
            "hidden": int(first.out_features),
            "actor_mean": {k: v.detach().cpu().clone() for k, v in self.actor_mean.state_dict().items()},
            "obs_rms": None
            if self.obs_rms is None
            else {k: (v.cpu() if isinstance(v, torch.Tensor) else v) for k, v in self.obs_rms.state_dict().items()},
            "obs_clip": self.obs_clip,
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any], device: str | torch.device = "cpu") -> PPOPolicy:
        device = torch.device(device)
        policy_net = state.get("policy_net", "mlp")  # files written before the set network hold an MLP
        actor: nn.Module = (
            SetActor(state["hidden"], state["act_dim"], torch.Generator())
            if policy_net == "set"
            else mlp(state["obs_dim"], state["hidden"], state["act_dim"], 0.01, torch.Generator())
        )
        actor.load_state_dict(state["actor_mean"])
        actor.to(device)
        rms = None
        if state["obs_rms"] is not None:
            rms = RunningMeanStd((state["obs_dim"],), device)
            rms.load_state_dict(state["obs_rms"])
        return cls(state["name"], actor, rms, float(state["obs_clip"]), int(state["obs_dim"]), policy_net)


def load_policy(run_dir: str | Path, device: str | torch.device = "cpu") -> PPOPolicy:
    """The trained policy of a run directory (``RUN_DIR/policy.pt``)."""
    path = Path(run_dir) / POLICY_FILE
    if not path.is_file():
        raise LaenetError(
            f"{run_dir}: no policy found (expected {POLICY_FILE}; train one with "
            f"'laenet train SCENARIO --out {run_dir}')"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any unreadable file is the user's to fix
        raise LaenetError(f"{path}: cannot read the policy ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or state.get("format") != POLICY_FORMAT:
        raise LaenetError(f"{path}: not a laenet PPO policy file")
    return PPOPolicy.from_state_dict(state, device)


# ----------------------------------------------------------------------------------------- the rewards
def policy_name(reward_fn: RewardFn, label: str = "") -> str:
    """``ppo`` for the bottleneck reward, ``llara`` for eq. 35, otherwise ``label`` or the function's name."""
    for builtin, fn in BUILTIN_REWARDS.items():
        if reward_fn is fn:
            return POLICY_NAMES.get(builtin, builtin)
    return label or getattr(reward_fn, "__name__", "custom")


def checked_reward(reward_fn: RewardFn, label: str) -> RewardFn:
    """``reward_fn`` whose failures, wrong shapes and NaNs become one-line :class:`LaenetError`s."""

    def reward(ctx: RewardContext) -> RewardOutput:
        try:
            output = reward_fn(ctx)
        except LaenetError:
            raise
        except Exception as exc:  # a user reward may fail in any way
            raise LaenetError(f"reward {label} raised {type(exc).__name__}: {exc}") from None
        return split_reward(output, ctx.slot.shape[0], source=f"reward {label}", num_uavs=ctx.num_uavs)

    return reward


def validate_reward(scenario: Scenario, reward_fn: RewardFn, label: str) -> int:
    """Call the reward on one step of two episodes; a LaenetError names what is wrong with it.  Returns its
    number of columns: 1 for a team reward ``(E,)``, K for rewards per UAV ``(E, K)``."""
    env = BatchedUAVEnv(scenario, 2, seed=0, reward_fn=checked_reward(reward_fn, label))
    fleet = (env.num_uavs,) if env.num_uavs > 1 else ()
    reward = env.step(torch.zeros(2, *fleet, env.act_dim, dtype=env.dtype)).reward
    return 1 if reward.ndim == 1 else reward.shape[1]


# ----------------------------------------------------------------------------------------- the trainer
@dataclass
class Rollout:
    """One iteration's data, tensors of shape ``(num_steps, num_envs, ...)``: per UAV ``obs`` ``(.., K * obs_dim)``,
    ``actions`` ``(.., K * act_dim)``, ``logprobs`` ``(.., K)``; per env ``states`` ``(.., state_dim)`` (None for
    one UAV, whose critic sees ``obs``), ``dones``, and ``rewards``, ``values``, ``advantages``, ``returns``
    ``(T, E)`` for a team reward or ``(T, E, K)`` for rewards per UAV."""

    obs: torch.Tensor
    actions: torch.Tensor
    logprobs: torch.Tensor
    rewards: torch.Tensor
    dones: torch.Tensor
    values: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    episode_stats: dict[str, float]
    states: torch.Tensor | None = None


class PPOTrainer:
    """The state of one PPO run (agent, optimiser, normalisers, generator, environments) and its steps.

    With a fleet of K > 1 UAVs this is MAPPO (docs/model.md#mappo): the actor is shared by the UAVs (one row
    per UAV and env, on the UAV's own observation), the critic is centralised (the env's global state, one
    row per env) and GAE runs on the team reward, or on each UAV's reward when the reward gives one per UAV.
    With one UAV every tensor and operation is the single-agent PPO's.
    """

    def __init__(self, scenario: Scenario, reward_fn: RewardFn, config: PPOConfig, label: str = "") -> None:
        self.scenario = scenario
        self.config = config
        self.device = torch.device(config.device)
        self.name = policy_name(reward_fn, label)
        self.env = BatchedUAVEnv(
            scenario,
            config.num_envs,
            seed=seeds.training_episode_seed(config.seed),
            device=self.device,
            reward_fn=checked_reward(reward_fn, self.name),
            allocator=training_allocator(scenario),
        )
        self.num_uavs = self.env.num_uavs
        fleet = self.num_uavs > 1
        self.reward_columns = validate_reward(scenario, reward_fn, self.name) if fleet else 1
        self.set_net = config.policy_net == "set"
        if self.set_net and self.reward_columns != 1:
            raise LaenetError(
                f"policy_net set takes a team reward; reward {self.name} gives one per UAV (use it with policy_net mlp)"
            )
        self.agent = (
            SetAgent(SetLayout.of(self.env), self.env.act_dim, config.hidden, config.init_log_std, config.seed).to(
                self.device
            )
            if self.set_net
            else Agent(
                self.env.obs_dim,
                self.env.act_dim,
                config.hidden,
                config.init_log_std,
                config.seed,
                state_dim=self.env.state_dim if fleet else None,
                value_dim=self.reward_columns,
            ).to(self.device)
        )
        self.flat_params = self.agent.flatten_parameters()
        self.optimizer = torch.optim.Adam(
            [self.flat_params], lr=config.learning_rate, eps=1e-5, fused=self.device.type in ("cpu", "cuda")
        )
        self.generator = torch.Generator(device=self.device).manual_seed(config.seed)
        norm_obs = config.norm_obs and not self.set_net  # the set network reads raw features (SetAgent)
        self.obs_rms = RunningMeanStd((self.env.obs_dim,), self.device) if norm_obs else None
        self.state_rms = RunningMeanStd((self.env.state_dim,), self.device) if norm_obs and fleet else None
        returns_shape = (config.num_envs,) if self.reward_columns == 1 else (config.num_envs, self.reward_columns)
        self.reward_scaler = (
            RewardScaler(returns_shape, config.gamma, config.reward_clip, self.device) if config.norm_reward else None
        )
        self.iteration = 0
        self.global_step = 0
        self.raw_obs = self.env.reset()
        self.raw_state = self.env.global_state if fleet else None
        if self.obs_rms is not None:
            self.obs_rms.update(self._rows(self.raw_obs))
        if self.state_rms is not None:
            self.state_rms.update(self.raw_state)
        self.episode_sums: dict[str, torch.Tensor] = {"return": self._zeros()}

    def _rows(self, obs: torch.Tensor) -> torch.Tensor:
        """Observations ``(E, obs_dim)`` or ``(E, K, obs_dim)`` as the actor's rows ``(E * K, obs_dim)``."""
        return obs.reshape(-1, self.env.obs_dim)

    def _zeros(self) -> torch.Tensor:
        return torch.zeros(self.config.num_envs, dtype=torch.float64, device=self.device)

    def observe(self, raw: torch.Tensor, update: bool) -> torch.Tensor:
        """Normalised actor rows ``(E * K, obs_dim)``; ``update`` folds them into the running statistics first."""
        rows = self._rows(raw)
        if update and self.obs_rms is not None:
            self.obs_rms.update(rows)
        return normalize_obs(rows, self.obs_rms, self.config.obs_clip)

    def observe_state(self, raw: torch.Tensor | None, update: bool) -> torch.Tensor | None:
        """Normalised global state ``(E, state_dim)`` of a fleet (None for one UAV)."""
        if raw is None:
            return None
        if update and self.state_rms is not None:
            self.state_rms.update(raw)
        return normalize_obs(raw, self.state_rms, self.config.obs_clip)

    def policy(self) -> PPOPolicy:
        """The current actor as a deterministic policy (a copy, unaffected by further training)."""
        rms = None
        if self.obs_rms is not None:
            rms = RunningMeanStd((self.env.obs_dim,), self.device)
            rms.load_state_dict(self.obs_rms.state_dict())
        return PPOPolicy(
            self.name,
            copy.deepcopy(self.agent.actor_mean),
            rms,
            self.config.obs_clip,
            self.env.obs_dim,
            self.config.policy_net,
        )

    def collect_rollout(self) -> Rollout:
        """``num_steps`` slots of every env with the stochastic policy, then GAE."""
        cfg, env, k = self.config, self.env, self.num_uavs
        shape = (cfg.num_steps, cfg.num_envs)
        value_shape = shape if self.reward_columns == 1 else (*shape, self.reward_columns)
        obs_buf = torch.zeros(*shape, k * env.obs_dim, device=self.device)
        actions = torch.zeros(*shape, k * env.act_dim, device=self.device)
        logprobs = torch.zeros(*shape, *((k,) if k > 1 else ()), device=self.device)
        states = torch.zeros(*shape, env.state_dim, device=self.device) if k > 1 else None
        rewards, values = torch.zeros(value_shape, device=self.device), torch.zeros(value_shape, device=self.device)
        dones = torch.zeros(shape, dtype=torch.bool, device=self.device)
        finished: dict[str, torch.Tensor] = {}
        episodes = torch.zeros((), device=self.device)
        latency_sum = torch.zeros((), dtype=torch.float64, device=self.device)
        length_sum = torch.zeros((), dtype=torch.float64, device=self.device)
        unfinished_sum = torch.zeros((), dtype=torch.float64, device=self.device)
        obs = self.observe(self.raw_obs, update=False)
        state = self.observe_state(self.raw_state, update=False)
        for step in range(cfg.num_steps):
            obs_buf[step] = obs.reshape(cfg.num_envs, -1)
            if states is not None:
                states[step] = state
            with torch.no_grad():
                action, logprob, _, value = self.agent.get_action_and_value(obs, generator=self.generator, state=state)
            out = env.step(action if k == 1 else action.reshape(cfg.num_envs, k, env.act_dim))
            done = out.terminated | out.truncated
            reward = out.reward.to(torch.float64)
            for name, part in {"return": reward, **out.components}.items():
                part = part.to(torch.float64)  # a team's episode return sums its UAVs' rewards
                self.episode_sums[name] = self.episode_sums.get(name, self._zeros()) + (
                    part if part.ndim == 1 else part.sum(dim=1)
                )
            scaled = self.reward_scaler(reward, done) if self.reward_scaler is not None else reward
            scaled = scaled.to(torch.float32)
            if bool(out.truncated.any()):
                with torch.no_grad():
                    final = (
                        self.observe(out.final_obs, update=False)
                        if k == 1
                        else self.observe_state(out.final_state, update=False)
                    )
                    final_value = self.agent.get_value(final)
                truncated = out.truncated if scaled.ndim == 1 else out.truncated[:, None]
                scaled = scaled + cfg.gamma * final_value * truncated
            if out.episodes is not None:
                episodes = episodes + len(out.episodes)
                latency_sum = latency_sum + out.episodes.latency_s.sum()
                length_sum = length_sum + out.episodes.length.to(torch.float64).sum()
                unfinished_sum = unfinished_sum + out.episodes.unfinished.to(torch.float64).sum()
            for name, total in self.episode_sums.items():
                finished[name] = (
                    finished.get(name, torch.zeros((), dtype=torch.float64, device=self.device))
                    + torch.where(done, total, 0.0).sum()
                )
                self.episode_sums[name] = torch.where(done, 0.0, total)
            actions[step] = action.reshape(cfg.num_envs, -1)
            logprobs[step], values[step] = logprob if k == 1 else logprob.reshape(cfg.num_envs, k), value
            rewards[step], dones[step] = scaled, done
            self.raw_obs, self.raw_state = out.obs, (out.state if k > 1 else None)
            obs = self.observe(out.obs, update=True)
            state = self.observe_state(self.raw_state, update=True)
        with torch.no_grad():
            next_value = self.agent.get_value(obs if state is None else state)
        advantages, returns = compute_gae(rewards, values, dones, next_value, cfg.gamma, cfg.gae_lambda)
        self.global_step += cfg.batch_size
        count = float(episodes)
        stats = {"episodes": count}
        if count:
            stats.update(
                {
                    "episode_latency_s": float(latency_sum) / count,
                    "episode_length": float(length_sum) / count,
                    "episode_unfinished": float(unfinished_sum) / count,
                }
            )
            stats.update(
                {
                    f"episode_{name}" if name == "return" else f"reward/{name}": float(total) / count
                    for name, total in finished.items()
                }
            )
        return Rollout(obs_buf, actions, logprobs, rewards, dones, values, advantages, returns, stats, states)

    def update(self, rollout: Rollout) -> dict[str, float]:
        """``update_epochs`` epochs of Adam on shuffled minibatches of the clipped PPO loss (its gradient by
        :func:`ppo_gradients`, clipped to ``max_grad_norm``).  A minibatch is a set of (slot, env) pairs with
        all their UAVs; a team advantage is shared by the UAVs of its env."""
        cfg, k, w = self.config, self.num_uavs, self.reward_columns
        obs_dim, act_dim = self.env.obs_dim, self.env.act_dim
        flat = lambda x: x.reshape(cfg.batch_size, -1)  # noqa: E731  (slot, env) pairs as rows
        b_returns, b_values = rollout.returns.reshape(-1), rollout.values.reshape(-1)
        # one gather per minibatch: obs | actions | logprobs | state | advantages | returns | values, side by side
        blocks = [rollout.obs, rollout.actions, rollout.logprobs] + ([] if rollout.states is None else [rollout.states])
        batch = torch.cat([flat(x) for x in blocks + [rollout.advantages, rollout.returns, rollout.values]], dim=1)
        edges = (
            torch.tensor([0, k * obs_dim, k * act_dim, k, 0 if rollout.states is None else self.env.state_dim, w, w, w])
            .cumsum(0)
            .tolist()
        )
        columns = lambda mb, i: mb[:, edges[i] : edges[i + 1]]  # noqa: E731
        per_env = (lambda x: x[:, 0]) if w == 1 else (lambda x: x)  # noqa: E731
        keys = DIAGNOSTICS
        sums = torch.zeros(len(keys), device=self.device)  # one read-back per update, not per minibatch
        updates = 0
        for _ in range(cfg.update_epochs):
            order = torch.randperm(cfg.batch_size, generator=self.generator, device=self.device)
            for start in range(0, cfg.batch_size, cfg.minibatch_size):
                mb = batch.index_select(0, order[start : start + cfg.minibatch_size])
                advantages = columns(mb, 4)
                if w == 1:
                    advantages = advantages[:, 0] if k == 1 else advantages.repeat_interleave(k)
                arguments = (
                    self.agent,
                    columns(mb, 0).reshape(-1, obs_dim),
                    columns(mb, 1).reshape(-1, act_dim),
                    columns(mb, 2).reshape(-1),
                    advantages.reshape(-1),
                    per_env(columns(mb, 5)),
                    per_env(columns(mb, 6)),
                    cfg,
                )
                state = None if rollout.states is None else columns(mb, 3)
                if self.set_net:
                    grads, diagnostics = autograd_gradients(*arguments, state=state)
                else:
                    with torch.no_grad():
                        grads, diagnostics = ppo_gradients(*arguments, state=state)
                self.flat_params.grad = torch.cat([grad.reshape(-1) for grad in grads])
                nn.utils.clip_grad_norm_(self.flat_params, cfg.max_grad_norm)
                self.optimizer.step()
                sums += diagnostics
                updates += 1
        stats = dict(zip(keys, (sums / updates).tolist()))
        var_returns = b_returns.var()
        stats["explained_variance"] = (
            float("nan") if float(var_returns) == 0 else float(1.0 - (b_returns - b_values).var() / var_returns)
        )
        stats["log_std"] = float(self.agent.actor_logstd.mean().detach())
        return stats

    def set_learning_rate(self) -> float:
        """Linear decay from ``learning_rate`` (iteration 1) towards 0 (after the last one)."""
        lr = self.config.learning_rate
        if self.config.anneal_lr:
            lr *= 1.0 - self.iteration / self.config.num_iterations
        self.optimizer.param_groups[0]["lr"] = lr
        return lr

    def evaluate(self) -> float:
        """Mean latency of the deterministic policy on the fixed evaluation episodes."""
        result = evaluate_policy(
            self.scenario, self.policy(), self.config.eval_episodes, self.config.eval_seed, device=str(self.device)
        )
        return result.latency_mean_s

    def run_iteration(self) -> dict[str, float]:
        """One PPO iteration: learning rate, rollout, update; returns its metrics."""
        lr = self.set_learning_rate()
        t0 = time.perf_counter()
        rollout = self.collect_rollout()
        t1 = time.perf_counter()
        stats = self.update(rollout)
        t2 = time.perf_counter()
        self.iteration += 1
        return {
            "iteration": self.iteration,
            "global_step": self.global_step,
            "learning_rate": lr,
            **rollout.episode_stats,
            **stats,
            "rollout_s": t1 - t0,
            "update_s": t2 - t1,
            "steps_per_s": self.config.batch_size / (t2 - t0),
        }

    # ------------------------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bitwise where this iteration ended (tensors cloned)."""
        return {
            "format": CHECKPOINT_FORMAT,
            "config": self.config.to_dict(),
            "iteration": self.iteration,
            "global_step": self.global_step,
            "agent": copy.deepcopy(self.agent.state_dict()),
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "generator": self.generator.get_state(),
            "obs_rms": None if self.obs_rms is None else self.obs_rms.state_dict(),
            "state_rms": None if self.state_rms is None else self.state_rms.state_dict(),
            "reward_scaler": None if self.reward_scaler is None else self.reward_scaler.state_dict(),
            "env": self.env.state_dict(),
            "raw_obs": self.raw_obs.clone(),
            "raw_state": None if self.raw_state is None else self.raw_state.clone(),
            "episode_sums": {k: v.clone() for k, v in self.episode_sums.items()},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        saved = {"policy_net": "mlp", **state["config"]}  # checkpoints written before the set network
        if saved != self.config.to_dict():
            changed = sorted(k for k, v in self.config.to_dict().items() if saved.get(k) != v)
            raise LaenetError(f"checkpoint was written with other PPO settings ({', '.join(changed)})")
        self.iteration, self.global_step = int(state["iteration"]), int(state["global_step"])
        self.agent.load_state_dict(state["agent"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"].cpu())
        if self.obs_rms is not None:
            self.obs_rms.load_state_dict(state["obs_rms"])
        if self.state_rms is not None:
            self.state_rms.load_state_dict(state["state_rms"])
        if self.reward_scaler is not None:
            self.reward_scaler.load_state_dict(state["reward_scaler"])
        self.env.load_state_dict(state["env"])
        self.raw_obs = state["raw_obs"].to(self.device)
        self.raw_state = None if state["raw_state"] is None else state["raw_state"].to(self.device)
        self.episode_sums = {k: v.to(self.device) for k, v in state["episode_sums"].items()}


# ---------------------------------------------------------------------------------------------- output
def atomic_torch_save(obj: Any, path: Path) -> None:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def metrics_csv(history: list[dict[str, Any]]) -> bytes:
    """The metrics history as CSV (columns: the union of every row's keys, in order of appearance)."""
    columns: list[str] = []
    for row in history:
        columns.extend(k for k in row if k not in columns)
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, restval="", lineterminator="\n")
    writer.writeheader()
    writer.writerows(history)
    return text.getvalue().encode()


@dataclass
class TrainResult:
    policy: PPOPolicy
    history: list[dict[str, Any]]
    final_eval_latency_s: float
    initial_eval_latency_s: float
    iterations: int
    global_step: int
    wall_s: float
    config: PPOConfig
    run_dir: Path | None = None


def require_tensorboard() -> None:
    """Refuse ``--tensorboard`` with one line where the optional ``tensorboard`` package is missing."""
    if importlib.util.find_spec("tensorboard") is None:
        raise LaenetError("--tensorboard needs the tensorboard package: pip install 'laenet[tensorboard]'")


class _RunWriter:
    """The files of a run directory: config, metrics, checkpoint, policy (and TensorBoard event files in
    ``tensorboard/`` when asked for)."""

    def __init__(self, run_dir: Path, purge_step: int, tensorboard: bool) -> None:
        self.run_dir = run_dir
        self.tensorboard = None
        if tensorboard:
            require_tensorboard()
            from torch.utils.tensorboard import SummaryWriter

            self.tensorboard = SummaryWriter(str(run_dir / "tensorboard"), purge_step=purge_step)

    def metrics(self, history: list[dict[str, Any]]) -> None:
        atomic_write_bytes(self.run_dir / METRICS_FILE, metrics_csv(history))
        if self.tensorboard is not None and history:
            row = history[-1]
            for key, value in row.items():
                if key not in ("iteration", "global_step") and isinstance(value, float) and math.isfinite(value):
                    self.tensorboard.add_scalar(key, value, int(row["global_step"]))

    def checkpoint(self, state: dict[str, Any]) -> None:
        atomic_torch_save(state, self.run_dir / CHECKPOINT_FILE)

    def policy(self, policy: PPOPolicy) -> None:
        atomic_torch_save(policy.state_dict(), self.run_dir / POLICY_FILE)

    def close(self) -> None:
        if self.tensorboard is not None:
            self.tensorboard.close()


def clear_run_dir(run_dir: Path, overwrite: bool = False) -> bool:
    """Empty a run directory left by a run stopped before its first checkpoint (with ``overwrite``: by any
    run), so that a new run can start there; True if files were removed.  A folder holding anything but a
    run's files is left alone (and :func:`prepare_run_dir` refuses it)."""
    if not run_dir.is_dir():
        return False
    entries = list(run_dir.iterdir())
    names = {p.name for p in entries}
    is_run = all(name in RUN_FILES or (name.startswith(".") and name.endswith(".tmp")) for name in names)
    if not names or not is_run or (not overwrite and names & {CHECKPOINT_FILE, POLICY_FILE}):
        return False
    for entry in entries:
        if entry.is_dir():
            shutil.rmtree(entry)
        else:
            entry.unlink()
    return True


def prepare_run_dir(run_dir: Path, resume: bool) -> dict[str, Any] | None:
    """Check the run directory; with ``resume``, return its checkpoint."""
    if resume:
        path = run_dir / CHECKPOINT_FILE
        if not path.is_file():
            raise LaenetError(
                f"{run_dir}: no checkpoint to resume ({CHECKPOINT_FILE} missing; a run stopped before "
                "its first checkpoint starts afresh without --resume)"
            )
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # a truncated or foreign file
            raise LaenetError(f"{path}: cannot read the checkpoint ({type(exc).__name__}: {exc})") from None
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            found = state.get("format") if isinstance(state, dict) else None
            raise LaenetError(
                f"{path}: not a laenet PPO checkpoint of this version"
                + (f" (format {found}, this laenet reads {CHECKPOINT_FORMAT})" if found else "")
            )
        return state
    if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        raise LaenetError(
            f"{run_dir} already exists and is not empty (use --resume to continue it, --overwrite "
            "to replace a run in it, or choose another --out)"
        )
    return None


def open_run_dir(run_dir: Path, resume: bool, overwrite: bool = False) -> dict[str, Any] | None:
    """Make ``run_dir`` ready for a run: empty it where :func:`clear_run_dir` may (with a notice on stderr),
    then check it with :func:`prepare_run_dir`; with ``resume``, return its checkpoint."""
    if not resume and clear_run_dir(run_dir, overwrite):
        what = "the previous run (--overwrite)" if overwrite else "a run stopped before its first checkpoint"
        sys.stderr.write(f"laenet: notice: {run_dir} held {what}; starting afresh\n")
    return prepare_run_dir(run_dir, resume)


def train(
    scenario: Scenario,
    reward_fn: RewardFn,
    config: PPOConfig,
    out_dir: str | Path | None = None,
    progress: bool = True,
    resume: bool = False,
    run_info: Mapping[str, Any] | None = None,
    on_iteration: Callable[[dict[str, Any]], None] | None = None,
    label: str = "",
    overwrite: bool = False,
    tensorboard: bool = False,
) -> TrainResult:
    """Train a PPO policy with ``reward_fn`` on ``scenario``.

    With ``out_dir`` the run directory receives ``config.json`` (``config`` plus ``run_info``),
    ``metrics.csv``, ``checkpoint.pt`` after the first iteration, every ``checkpoint_every`` iterations and at
    the end, and the final ``policy.pt``; ``resume`` continues from its checkpoint.  A run directory left by a
    run stopped before its first checkpoint (with ``overwrite``: by any run) is emptied first, with a notice
    on stderr.  The reward is checked on one step before
    anything is written.  On KeyboardInterrupt the last completed iteration is checkpointed and the
    interrupt re-raised.  ``on_iteration`` receives each iteration's metrics row.  ``tensorboard`` also writes
    every metrics row as TensorBoard scalars to ``out_dir/tensorboard`` (needs the ``tensorboard`` package).
    """
    if tensorboard:
        require_tensorboard()
    validate_reward(scenario, reward_fn, policy_name(reward_fn, label))
    run_dir = Path(out_dir) if out_dir is not None else None
    checkpoint = open_run_dir(run_dir, resume, overwrite) if run_dir is not None else None
    trainer = PPOTrainer(scenario, reward_fn, config, label)
    history: list[dict[str, Any]] = []
    wall_before = 0.0
    if checkpoint is not None:
        trainer.load_state_dict(checkpoint)
        history = list(checkpoint["history"])
        wall_before = float(checkpoint["wall_s"])
    writer = None
    if run_dir is not None:
        run_dir.mkdir(parents=True, exist_ok=True)
        info = {
            "scenario": scenario.model_dump(mode="json"),
            "policy_name": trainer.name,
            **(run_info or {}),
            "ppo": config.to_dict(),
        }
        atomic_write_bytes(run_dir / CONFIG_FILE, (json.dumps(info, indent=2) + "\n").encode())
        writer = _RunWriter(run_dir, purge_step=trainer.global_step + 1, tensorboard=tensorboard)
    start = time.perf_counter()

    def snapshot() -> dict[str, Any]:
        return {**trainer.state_dict(), "history": list(history), "wall_s": wall_before + time.perf_counter() - start}

    last = snapshot()
    columns = (
        TextColumn(f"training {trainer.name}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[status]}"),
    )
    try:
        if not history:
            history.append({"iteration": 0, "global_step": 0, "wall_s": 0.0, "eval_latency_s": trainer.evaluate()})
            last = snapshot()
            if writer is not None:
                writer.metrics(history)
        live = progress and is_terminal()
        lines = ProgressLines(f"train {trainer.name}", every_s=PROGRESS_EVERY_S) if progress and not live else None
        if lines is not None:
            lines.begin("iterations", config.num_iterations, done=trainer.iteration)
        with Progress(*columns, disable=not live, console=Console(stderr=True)) as bar:
            task = bar.add_task(
                "train", total=config.num_iterations, completed=trainer.iteration, status=_status(history)
            )
            while trainer.iteration < config.num_iterations:
                row: dict[str, Any] = trainer.run_iteration()
                if trainer.iteration % config.eval_every == 0 or trainer.iteration == config.num_iterations:
                    row["eval_latency_s"] = trainer.evaluate()
                row["wall_s"] = wall_before + time.perf_counter() - start
                history.append(row)
                last = snapshot()
                if writer is not None:
                    writer.metrics(history)
                    if trainer.iteration % config.checkpoint_every == 0 or trainer.iteration == 1:
                        writer.checkpoint(last)
                if on_iteration is not None:
                    on_iteration(row)
                bar.update(task, completed=trainer.iteration, status=_status(history))
                if lines is not None:
                    lines.update(trainer.iteration, f"step {trainer.global_step}, {_status(history)}")
    except KeyboardInterrupt:
        if writer is not None:
            writer.checkpoint(last)
            writer.close()
        raise
    policy = trainer.policy()
    if writer is not None:
        writer.checkpoint(last)
        writer.policy(policy)
        writer.close()
    evaluated = [r["eval_latency_s"] for r in history if "eval_latency_s" in r]
    return TrainResult(
        policy=policy,
        history=history,
        final_eval_latency_s=evaluated[-1],
        initial_eval_latency_s=evaluated[0],
        iterations=trainer.iteration,
        global_step=trainer.global_step,
        wall_s=float(last["wall_s"]),
        config=config,
        run_dir=run_dir,
    )


def _status(history: list[dict[str, Any]]) -> str:
    latency = next((r["eval_latency_s"] for r in reversed(history) if "eval_latency_s" in r), float("nan"))
    ret = next((r["episode_return"] for r in reversed(history) if "episode_return" in r), float("nan"))
    return f"eval latency {latency:.2f} s  episode return {ret:.1f}"
