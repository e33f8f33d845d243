"""The PPO loss of one minibatch of every member of a population (:func:`ppo_loss`): the clipped surrogate, the
(clipped) value loss and the entropy bonus, as CleanRL's ``ppo_continuous_action.py`` writes them, each a mean
over one member's rows (its advantages normalised over its own rows), so that one member's loss depends on its
own parameters and rows only."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from laenet.rl.config import PPOConfig
from laenet.rl.normalize import variance
from laenet.rl.population import PopulationAgent

DIAGNOSTICS = ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction")


class Minibatch(NamedTuple):
    """One minibatch of every member as the loss reads it, member axis first.  The actor's rows are one per UAV
    and step (one per step for one UAV); the critic's are one per step: ``states`` (None: the critic reads
    ``obs``), ``returns`` and the rollout's ``values`` ``(P, B)`` for a team reward or ``(P, B, W)`` for W
    reward columns."""

    obs: torch.Tensor  # (P, rows, obs_dim) actor rows
    actions: torch.Tensor  # (P, rows, act_dim)
    logprobs: torch.Tensor  # (P, rows) log-probabilities under the rollout's policy
    advantages: torch.Tensor  # (P, rows)
    returns: torch.Tensor  # (P, B) or (P, B, W)
    values: torch.Tensor  # (P, B) or (P, B, W) the rollout's values
    states: torch.Tensor | None = None  # (P, B, state_dim) critic rows


@dataclass(frozen=True)
class LossTerms:
    """The PPO loss of one minibatch and its diagnostics, one entry per member ``(P,)``."""

    loss: torch.Tensor
    policy_loss: torch.Tensor
    value_loss: torch.Tensor
    entropy: torch.Tensor
    ratio: torch.Tensor  # (P, rows) pi_new / pi_old
    approx_kl: torch.Tensor
    clip_fraction: torch.Tensor

    def diagnostics(self) -> torch.Tensor:
        """The :data:`DIAGNOSTICS` as one tensor ``(P, 5)``, detached."""
        return torch.stack([getattr(self, name) for name in DIAGNOSTICS], dim=1).detach()


def ppo_loss(
    agent: PopulationAgent, mb: Minibatch, config: PPOConfig, params: dict[str, torch.Tensor] | None = None
) -> LossTerms:
    """Clipped surrogate + (clipped) value loss - entropy bonus of every member on its minibatch
    (docs/llara.md#gae-ppo-v-a-gae-ppo-strategy); ``params``: the agent's parameters to differentiate
    (:meth:`~laenet.rl.population.PopulationAgent.parameters`)."""
    _, logprob, entropy, value = agent.get_action_and_value(mb.obs, mb.actions, state=mb.states, params=params)
    logratio = logprob - mb.logprobs
    ratio = logratio.exp()
    advantages = mb.advantages
    if config.norm_adv:  # over each member's rows
        advantages = (advantages - advantages.mean(dim=1, keepdim=True)) / (
            variance(advantages, 1).sqrt()[:, None] + 1e-8
        )
    policy_loss = torch.max(
        -advantages * ratio, -advantages * ratio.clamp(1.0 - config.clip_coef, 1.0 + config.clip_coef)
    ).mean(dim=1)
    members = value.shape[0]
    value, returns, old = value.reshape(members, -1), mb.returns.reshape(members, -1), mb.values.reshape(members, -1)
    if config.clip_vloss:
        clipped = old + (value - old).clamp(-config.clip_coef, config.clip_coef)
        value_loss = 0.5 * torch.max((value - returns).square(), (clipped - returns).square()).mean(dim=1)
    else:
        value_loss = 0.5 * (value - returns).square().mean(dim=1)
    entropy_mean = entropy.mean(dim=1)
    loss = policy_loss - config.ent_coef * entropy_mean + config.vf_coef * value_loss
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - logratio).mean(dim=1)
        clip_fraction = ((ratio - 1.0).abs() > config.clip_coef).float().mean(dim=1)
    return LossTerms(loss, policy_loss, value_loss, entropy_mean, ratio.detach(), approx_kl, clip_fraction)
