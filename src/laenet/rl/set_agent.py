"""The permutation-invariant set network (docs/fleets.md#set-network): :class:`SetAgent` for ``policy_net: set``,
whose one policy serves any number of users and UAVs."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import nn

from laenet.env.core import BatchedUAVEnv
from laenet.env.observation import FEATURES_PER_USER
from laenet.rl.agent import Agent, layer_init, linear

USER_TOKEN = FEATURES_PER_USER + 2  # a user's features, the served-by-me flag and t / T
# initial exponent of the remaining data in the set actor's attention (docs/results/set-network.md)
REMAINING_POWER = 2.0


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
        """Actor rows ``(..., obs_dim)`` as user tokens ``(..., N, 8)`` (with the served-by-me flag, 1 for one UAV),
        the other UAVs' offsets ``(..., K - 1, 3)`` and ``t / T`` ``(..., 1)``."""
        lead, k, width = obs.shape[:-1], self.num_uavs, obs.shape[-1]
        if k == 1:
            n = (width - 1) // FEATURES_PER_USER
            users = obs[..., :-1].reshape(*lead, n, FEATURES_PER_USER)
            flag = users.new_ones(*lead, n, 1)
            return torch.cat([users, flag], dim=-1), obs.new_zeros(*lead, 0, 3), obs[..., -1:]
        f = FEATURES_PER_USER + 1
        n = (width - 1 - 3 * (k - 1)) // f
        return obs[..., : f * n].reshape(*lead, n, f), obs[..., f * n : -1].reshape(*lead, k - 1, 3), obs[..., -1:]

    def split_state(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Critic rows ``(..., state_dim)`` as user features ``(..., N, 7)``, each user's serving UAV as a one-hot
        ``(..., N, K)``, the UAV positions ``(..., K, 3)`` (zeros for one UAV, whose state has none) and ``t / T``."""
        lead, k, width = state.shape[:-1], self.num_uavs, state.shape[-1]
        if k == 1:
            n = (width - 1) // FEATURES_PER_USER
            users = state[..., :-1].reshape(*lead, n, FEATURES_PER_USER)
            return users, users.new_ones(*lead, n, 1), state.new_zeros(*lead, 1, 3), state[..., -1:]
        g = FEATURES_PER_USER + k
        n = (width - 1 - 3 * k) // g
        users = state[..., : g * n].reshape(*lead, n, g)
        return (
            users[..., :FEATURES_PER_USER],
            users[..., FEATURES_PER_USER:],
            state[..., g * n : -1].reshape(*lead, k, 3),
            state[..., -1:],
        )


Params = Mapping[str, torch.Tensor]


def _layer(params: Params, name: str, x: torch.Tensor) -> torch.Tensor:
    """Layer ``name`` of every member on its rows: ``(P, ..., in) -> (P, ..., out)`` by one batched product
    (:func:`laenet.rl.agent.linear`: each member's numbers its own)."""
    weight, bias = params[f"{name}.weight"], params[f"{name}.bias"]
    rows = linear(x.reshape(x.shape[0], -1, x.shape[-1]), weight, bias)
    return rows.reshape(*x.shape[:-1], weight.shape[1])


def _one_output(params: Params, name: str, x: torch.Tensor) -> torch.Tensor:
    """A layer of one output on rows ``(P, ..., H)``, as a product and a sum: ``(P, ...)`` (a matrix product with
    one output column would round differently with P, docs/llara.md#a-population-trained-at-once)."""
    weight, bias = params[f"{name}.weight"], params[f"{name}.bias"]
    shape = (x.shape[0],) + (1,) * (x.ndim - 2)
    return (x * weight[:, 0].reshape(*shape, -1)).sum(dim=-1) + bias.reshape(shape)


def _mean_max(tokens: torch.Tensor) -> torch.Tensor:
    """Mean and max pooling over the token axis: ``(..., M, H) -> (..., 2H)``, zeros for M = 0.  Where gradients
    are recorded the max is ``max(dim)``, whose backward scatters to the arg-max (``amax``'s compares every
    token with the max); elsewhere ``amax``, several times faster forward (the same values)."""
    if tokens.shape[-2] == 0:
        return tokens.new_zeros(*tokens.shape[:-2], 2 * tokens.shape[-1])
    peak = tokens.max(dim=-2).values if torch.is_grad_enabled() else tokens.amax(dim=-2)
    return torch.cat([tokens.mean(dim=-2), peak], dim=-1)


def _pool(weight: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
    """The weighted sum of the tokens: ``(..., M)``, ``(..., M, H) -> (..., H)``, by one batched matrix product
    (no ``(..., M, H)`` temporary, forward or backward)."""
    m, h = tokens.shape[-2:]
    return torch.bmm(weight.reshape(-1, 1, m), tokens.reshape(-1, m, h)).reshape(*tokens.shape[:-2], h)


def _encode_users(params: Params, users: torch.Tensor, progress: torch.Tensor) -> torch.Tensor:
    """The shared user encoder of a set network: tokens ``(P, B, N, F)`` and ``t / T`` ``(P, B, 1)`` to
    ``(P, B, N, H)``."""
    tokens = torch.cat([users, progress[..., None, :].expand(*users.shape[:-1], 1)], dim=-1)
    return _layer(params, "user_hidden", _layer(params, "user_in", tokens).tanh()).tanh()


def own_parameters(module: nn.Module) -> dict[str, torch.Tensor]:
    """A module's parameters as a population of one: each with a member axis of length 1 (views)."""
    return {name: value[None] for name, value in module.named_parameters()}


class SetActor(nn.Module):
    """The permutation-invariant actor (docs/fleets.md#set-network): the same weights for any N users and K UAVs.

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
    weights; a UAV whose users are all done has no target and hovers.  ``residual="along"`` restricts the
    residual's horizontal part to the direction of the move toward the target (a change of speed, no turn).
    """

    def __init__(self, hidden: int, act_dim: int, generator: torch.Generator, residual: str = "free") -> None:
        super().__init__()
        gain = math.sqrt(2.0)
        self.act_dim, self.residual = act_dim, residual
        self.user_in = layer_init(nn.Linear(USER_TOKEN, hidden), gain, generator)
        self.user_hidden = layer_init(nn.Linear(hidden, hidden), gain, generator)
        self.uav_in = layer_init(nn.Linear(3, hidden), gain, generator)
        self.context = layer_init(nn.Linear(5 * hidden + 1, hidden), gain, generator)
        self.attend = layer_init(nn.Linear(hidden, hidden), gain, generator)
        self.score = layer_init(nn.Linear(hidden, 1), 0.0, generator)
        self.remaining_power = nn.Parameter(torch.tensor(REMAINING_POWER))
        self.head = layer_init(nn.Linear(2 * hidden, hidden), gain, generator)
        self.out = layer_init(nn.Linear(hidden, act_dim - (residual == "along")), 0.0, generator)

    def forward(self, obs: torch.Tensor, layout: SetLayout) -> torch.Tensor:
        """Action means ``(B, act_dim)`` of actor rows ``(B, obs_dim)`` (env-major, UAV-minor for a fleet)."""
        return self.members(own_parameters(self), obs[None], layout)[0]

    def members(self, params: Params, obs: torch.Tensor, layout: SetLayout) -> torch.Tensor:
        """The action means ``(P, B, act_dim)`` of P actors of this architecture: ``params`` by this module's
        names with a member axis first (:func:`own_parameters` for this one), actor rows ``(P, B, obs_dim)``."""
        users, others, progress = layout.split_obs(obs)
        phi = _encode_users(params, users, progress)
        own = users[..., FEATURES_PER_USER] > 0.5
        own_share = own.to(phi.dtype) / own.sum(dim=-1, keepdim=True).clamp_min(1)
        own_mean = _pool(own_share, phi)
        uavs = _layer(params, "uav_in", others).tanh()
        context = _layer(params, "context", torch.cat([own_mean, _mean_max(phi), _mean_max(uavs), progress], -1)).tanh()
        remaining = users[..., FEATURES_PER_USER - 1]  # the share of the user's data not yet uploaded
        power = params["remaining_power"].reshape(-1, *(1,) * (remaining.ndim - 1))
        attended = (_layer(params, "attend", phi) + context[..., None, :]).tanh()
        logits = _one_output(params, "score", attended) + power * remaining.clamp_min(1e-30).log()
        active = own & (remaining > 0)
        has_own = active.any(dim=-1, keepdim=True)
        several = active.sum(dim=-1, keepdim=True) > 1  # with one user left the move toward it is the whole action
        weight = torch.softmax(logits.masked_fill(~active & has_own, -math.inf), dim=-1)
        target = _pool(weight, users[..., :3])  # UAV minus target point, normalised
        hidden = _layer(params, "head", torch.cat([context, _pool(weight, phi)], dim=-1)).tanh()
        residual = _layer(params, "out", hidden)
        geometry = layout.geometry.repeat(obs.shape[-2] // layout.num_uavs, 1)
        toward = -target[..., :2] * geometry[:, :1]
        toward = toward / toward.norm(dim=-1, keepdim=True).clamp_min(1.0)
        if self.residual == "along":  # one output for the speed along the move, one for the climb
            heading = toward / toward.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            residual = torch.cat([residual[..., :1] * heading, residual[..., 1:]], dim=-1)
        descend = ((geometry[:, 2:] - target[..., 2:]) * geometry[:, 1:2]).clamp(-1.0, 1.0)
        return torch.cat([toward, descend], dim=-1) * has_own + residual * several


class SetCritic(nn.Module):
    """The permutation-invariant critic: a shared encoder of each user (its 7 features relative to its serving
    UAV, ``t / T``), its users pooled per UAV with the UAV's position into a UAV token, and the users and UAV
    tokens pooled (mean and max) into one value; ``per_uav``, one value per UAV (for rewards per UAV,
    docs/fleets.md#rewards-per-uav), each from the pooled context and the UAV's own token."""

    def __init__(self, hidden: int, generator: torch.Generator, per_uav: bool = False) -> None:
        super().__init__()
        gain = math.sqrt(2.0)
        self.per_uav = per_uav
        self.user_in = layer_init(nn.Linear(FEATURES_PER_USER + 1, hidden), gain, generator)
        self.user_hidden = layer_init(nn.Linear(hidden, hidden), gain, generator)
        self.uav_in = layer_init(nn.Linear(hidden + 3, hidden), gain, generator)
        self.head = layer_init(nn.Linear((5 if per_uav else 4) * hidden + 1, hidden), gain, generator)
        self.out = layer_init(nn.Linear(hidden, 1), 1.0, generator)

    def forward(self, state: torch.Tensor, layout: SetLayout) -> torch.Tensor:
        """Values ``(B,)`` of critic rows ``(B, state_dim)``, ``(B, K)`` with ``per_uav``."""
        return self.members(own_parameters(self), state[None], layout)[0]

    def members(self, params: Params, state: torch.Tensor, layout: SetLayout) -> torch.Tensor:
        """The values ``(P, B)`` (``(P, B, K)`` with ``per_uav``) of P critics of this architecture on critic rows
        ``(P, B, state_dim)``; ``params`` as :meth:`SetActor.members`'."""
        users, member, uavs, progress = layout.split_state(state)
        phi = _encode_users(params, users, progress)
        groups = torch.einsum("...nk,...nh->...kh", member, phi) / member.sum(dim=-2).clamp_min(1.0)[..., None]
        tokens = _layer(params, "uav_in", torch.cat([groups, uavs], dim=-1)).tanh()
        context = torch.cat([_mean_max(phi), _mean_max(tokens), progress], dim=-1)
        if not self.per_uav:
            return _one_output(params, "out", _layer(params, "head", context).tanh())
        per_uav = torch.cat([context[..., None, :].expand(*tokens.shape[:-1], context.shape[-1]), tokens], dim=-1)
        return _one_output(params, "out", _layer(params, "head", per_uav).tanh())


class SetAgent(Agent):
    """:class:`Agent` with the set network (:class:`SetActor`, :class:`SetCritic`) for ``policy_net: set``; its
    PPO gradient comes from autograd.  It reads raw observations (their features are already on unit scales:
    the running normalisation is per position and would tie the weights to one N).  ``per_uav``: the critic
    gives one value per UAV, for rewards per UAV; ``residual``: the actor's (:class:`SetActor`)."""

    def __init__(
        self,
        layout: SetLayout,
        act_dim: int,
        hidden: int = 64,
        init_log_std: float = 0.0,
        seed: int = 0,
        per_uav: bool = False,
        residual: str = "free",
    ) -> None:
        nn.Module.__init__(self)
        generator = torch.Generator().manual_seed(seed)
        self.critic = SetCritic(hidden, generator, per_uav)  # type: ignore[assignment]  # Agent's are MLPs
        self.actor_mean = SetActor(hidden, act_dim, generator, residual)  # type: ignore[assignment]
        self.actor_logstd = nn.Parameter(torch.full((1, act_dim), float(init_log_std)))
        self.layout = layout

    def action_mean(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor_mean(obs, self.layout)

    def get_value(self, state: torch.Tensor) -> torch.Tensor:
        return self.critic(state, self.layout)
