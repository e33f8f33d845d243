"""What one PPO iteration collects for every member of a population (:class:`Rollout`), its rows as one tensor
for minibatches (:class:`RolloutBatch`), the members themselves (:class:`Member`) and a step's reward context
cut to one member's envs (:func:`context_rows`)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace

import torch

from laenet.model.rewards import RewardContext, RewardFn
from laenet.rl.loss import Minibatch


@dataclass(frozen=True)
class Member:
    """One member of a population: its reward, its training seed (network initialisation, action noise, minibatch
    order and training episodes) and its name in reports (default: :func:`~laenet.rl.reward_check.policy_name`)."""

    reward_fn: RewardFn
    seed: int
    label: str = ""
    # the actor's weights to start from instead of the seed's initialisation (e.g. a cloned policy,
    # laenet.rl.teacher); a member resumed from its checkpoint takes them from there
    initial_actor: Mapping[str, torch.Tensor] | None = field(default=None, compare=False, repr=False)


def context_rows(ctx: RewardContext, start: int, stop: int) -> RewardContext:
    """The reward context of the envs ``start .. stop - 1`` alone (every tensor field has the envs first), so that a
    member's reward sees its own episodes only."""
    rows = {f.name: getattr(ctx, f.name) for f in fields(ctx) if isinstance(getattr(ctx, f.name), torch.Tensor)}
    return replace(ctx, **{name: value[start:stop] for name, value in rows.items()})


@dataclass
class Rollout:
    """One iteration's data, tensors of shape ``(num_steps, P, num_envs, ...)`` (P members): per UAV ``obs``
    ``(.., K * obs_dim)``, ``actions`` ``(.., K * act_dim)``, ``logprobs`` ``(.., K)``; per env ``states``
    ``(.., state_dim)`` (None for one UAV, whose critic sees ``obs``), ``dones``, and ``rewards``, ``values``,
    ``advantages``, ``returns`` ``(T, P, E)`` for a team reward or ``(T, P, E, K)`` for rewards per UAV;
    ``episode_stats``, one dict per member."""

    obs: torch.Tensor
    actions: torch.Tensor
    logprobs: torch.Tensor
    rewards: torch.Tensor
    dones: torch.Tensor
    values: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    episode_stats: list[dict[str, float]]
    states: torch.Tensor | None = None


class RolloutBatch:
    """Each member's (slot, env) pairs as the rows of one tensor ``(P, T * E, width)``, its fields side by side,
    so that a minibatch of every member is one gather (:meth:`minibatch`); a minibatch holds every UAV of its
    pairs, and a team advantage is shared by the UAVs of its env."""

    PACKED = ("obs", "actions", "logprobs", "states", "advantages", "returns", "values")

    def __init__(self, rollout: Rollout, obs_dim: int, act_dim: int, num_uavs: int) -> None:
        self.obs_dim, self.act_dim, self.num_uavs = obs_dim, act_dim, num_uavs
        self.value_shape = rollout.values.shape[3:]  # () for a team reward, (W,) for W reward columns
        steps, self.members, envs = rollout.obs.shape[:3]
        self.size = steps * envs
        rows = {}
        for name in self.PACKED:
            value = getattr(rollout, name)
            if value is not None:  # (T, P, E, ...) -> (P, T * E, width)
                rows[name] = (
                    value.reshape(steps, self.members, envs, -1).transpose(0, 1).reshape(self.members, self.size, -1)
                )
        self.names = list(rows)
        self.widths = [value.shape[2] for value in rows.values()]
        self.packed = torch.cat(list(rows.values()), dim=2)

    def minibatch(self, pairs: torch.Tensor) -> Minibatch:
        """The minibatch of each member's (slot, env) pairs ``pairs`` ``(P, rows)``: actor rows one per UAV,
        critic rows one per pair."""
        members, rows = pairs.shape
        offsets = torch.arange(members, device=pairs.device)[:, None] * self.size  # member m's rows in the flat view
        picked = self.packed.view(members * self.size, -1).index_select(0, (pairs + offsets).reshape(-1))
        field = dict(zip(self.names, picked.view(members, rows, -1).split(self.widths, dim=2), strict=True))
        return Minibatch(
            obs=field["obs"].reshape(members, -1, self.obs_dim),
            actions=field["actions"].reshape(members, -1, self.act_dim),
            logprobs=field["logprobs"].reshape(members, -1),
            # (P, rows, 1) or (P, rows, K): a team advantage for every UAV of its env
            advantages=field["advantages"].expand(-1, -1, self.num_uavs).reshape(members, -1),
            returns=field["returns"].reshape(members, rows, *self.value_shape),
            values=field["values"].reshape(members, rows, *self.value_shape),
            states=field.get("states"),
        )
