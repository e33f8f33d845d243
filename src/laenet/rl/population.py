"""P actor-critics of one architecture as one set of tensors with a leading member axis
(docs/llara.md#a-population-trained-at-once): :class:`PopulationAgent`.

Member m's parameters are row m of one ``(P, n)`` matrix (:attr:`PopulationAgent.flat`), in the order and under
the names of its :class:`~laenet.rl.agent.Agent` (or :class:`~laenet.rl.set_agent.SetAgent`), initialised
exactly as that agent alone.  The MLP's layers are P matrix products in one batched call
(:func:`laenet.rl.agent.linear`), and so are the set network's (its one definition takes the member axis:
:meth:`laenet.rl.set_agent.SetActor.members`).  Nothing mixes two rows: each member's outputs and
gradients are those of its own network, and the optimiser steps each member's row as a parameter of its own
(:attr:`PopulationAgent.member_parameters`), so one that stops keeps its weights and its Adam state.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

from laenet.rl.agent import Agent, gaussian, mlp_apply
from laenet.rl.set_agent import SetAgent


class PopulationAgent:
    """The stacked parameters of ``members`` (agents of one architecture) and their batched forward passes.

    Inputs and outputs carry the member axis first: actor rows ``(P, R, obs_dim)``, critic rows
    ``(P, B, state_dim)``, values ``(P, B)`` (``(P, B, W)`` with W reward columns).
    """

    def __init__(self, members: Sequence[Agent]) -> None:
        self.template = copy.deepcopy(members[0])  # the architecture (its own values are never read)
        self.num_members = len(members)
        self.set_net = isinstance(self.template, SetAgent)
        named = list(self.template.named_parameters())
        self.names = [name for name, _ in named]
        self.shapes = [tuple(p.shape) for _, p in named]
        self.sizes = [p.numel() for _, p in named]
        rows = [torch.cat([p.detach().reshape(-1) for p in member.parameters()]) for member in members]
        self.flat = nn.Parameter(torch.stack(rows))  # (P, n): what autograd differentiates
        # row m as a leaf of its own, sharing the storage: what Adam steps (a member without a gradient is skipped)
        self.member_parameters = [nn.Parameter(self.flat.detach()[m]) for m in range(self.num_members)]
        self._data = self.views(self.flat.detach())  # the same storage: the current weights without a graph
        self._layers = {
            net: [
                (f"{net}.{i}.weight", f"{net}.{i}.bias")
                for i, layer in enumerate(getattr(self.template, net))
                if isinstance(layer, nn.Linear)
            ]
            for net in ("critic", "actor_mean")
            if not self.set_net
        }

    @property
    def device(self) -> torch.device:
        return self.flat.device

    def views(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every parameter ``(P, *shape)`` by name, as views of ``flat`` ``(P, n)``."""
        out, offset = {}, 0
        for name, shape, size in zip(self.names, self.shapes, self.sizes, strict=True):
            out[name] = flat[:, offset : offset + size].view(self.num_members, *shape)
            offset += size
        return out

    def parameters(self, grad: bool) -> dict[str, torch.Tensor]:
        """The parameters by name: views of :attr:`flat` that autograd follows (``grad``), or the bare weights."""
        return self.views(self.flat) if grad else self._data

    # ----------------------------------------------------------------------------------------- forward
    def _net(self, net: str, params: Mapping[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        if not self.set_net:
            return mlp_apply([(params[w], params[b]) for w, b in self._layers[net]], x)
        prefix = net + "."
        own = {name[len(prefix) :]: value for name, value in params.items() if name.startswith(prefix)}
        return getattr(self.template, net).members(own, x, self.template.layout)

    def action_mean(self, obs: torch.Tensor, params: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The Gaussians' means ``(P, R, act_dim)`` at actor rows ``(P, R, obs_dim)``."""
        return self._net("actor_mean", params, obs)

    def get_value(self, state: torch.Tensor, params: Mapping[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Values ``(P, B)`` (``(P, B, W)`` with W reward columns) of critic rows ``(P, B, state_dim)``."""
        value = self._net("critic", self._data if params is None else params, state)
        return value[..., 0] if not self.set_net and value.shape[-1] == 1 else value

    def get_action_and_value(
        self,
        obs: torch.Tensor,
        action: torch.Tensor | None = None,
        generators: Sequence[torch.Generator] | None = None,
        state: torch.Tensor | None = None,
        params: Mapping[str, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`laenet.rl.agent.Agent.get_action_and_value` of every member on its own rows: the noise of
        member m from ``generators[m]``; ``params``: :meth:`parameters` (default: the weights, no graph)."""
        params = self._data if params is None else params
        mean = self.action_mean(obs, params)
        noise = None
        if action is None:
            assert generators is not None
            noise = torch.stack(
                [torch.randn(mean.shape[1:], generator=g, device=obs.device, dtype=obs.dtype) for g in generators]
            )
        action, log_prob, entropy = gaussian(mean, params["actor_logstd"], action, noise)
        return action, log_prob, entropy, self.get_value(obs if state is None else state, params)

    def log_std(self) -> torch.Tensor:
        """``(P,)`` every member's mean log-std."""
        return self._data["actor_logstd"].reshape(self.num_members, -1).mean(dim=1)

    # ------------------------------------------------------------------------------------------ members
    def member_state(self, member: int) -> dict[str, torch.Tensor]:
        """Member ``member``'s weights as its agent's ``state_dict()`` (copies)."""
        return {name: value[member].clone() for name, value in self._data.items()}

    def load_member_states(self, states: Sequence[Mapping[str, torch.Tensor]]) -> None:
        """Every member's agent ``state_dict()``, in member order (the inverse of :meth:`member_state`)."""
        with torch.no_grad():
            for name, value in self._data.items():
                value.copy_(torch.stack([state[name] for state in states]))

    def member_actor(self, member: int) -> nn.Module:
        """A copy of member ``member``'s actor mean network (an :func:`~laenet.rl.agent.mlp` or a
        :class:`~laenet.rl.set_agent.SetActor`), unaffected by further training."""
        actor = copy.deepcopy(self.template.actor_mean)
        prefix = "actor_mean."
        actor.load_state_dict(
            {name[len(prefix) :]: value[member] for name, value in self._data.items() if name.startswith(prefix)}
        )
        return actor


def member_optimizer_state(state: Mapping[str, Any], member: int) -> dict[str, Any]:
    """Member ``member``'s part of the ``state_dict()`` of an optimiser over
    :attr:`PopulationAgent.member_parameters` (one group): the state of an optimiser over that member alone."""
    group = state["param_groups"][0]
    own = state["state"].get(member)
    return {
        "state": {} if own is None else {0: copy.deepcopy(own)},
        "param_groups": [{**copy.deepcopy(group), "params": [0]}],
    }


def stack_optimizer_states(states: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The optimiser state of a population whose members' states are ``states`` (the inverse)."""
    group = states[0]["param_groups"][0]
    return {
        "state": {m: s["state"][0] for m, s in enumerate(states) if 0 in s["state"]},
        "param_groups": [{**group, "params": list(range(len(states)))}],
    }
