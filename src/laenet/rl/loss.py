"""The PPO loss of one minibatch (:func:`ppo_loss`): the clipped surrogate, the (clipped) value loss and the
entropy bonus, as CleanRL's ``ppo_continuous_action.py`` writes them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from laenet.rl.agent import Agent
from laenet.rl.config import PPOConfig

DIAGNOSTICS = ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction")


class Minibatch(NamedTuple):
    """One minibatch as the loss reads it.  The actor's rows are one per UAV and step (one per step for one
    UAV); the critic's are one per step: ``states`` (None: the critic reads ``obs``), ``returns`` and the
    rollout's ``values`` ``(B,)`` for a team reward or ``(B, W)`` for W reward columns."""

    obs: torch.Tensor  # (rows, obs_dim) actor rows
    actions: torch.Tensor  # (rows, act_dim)
    logprobs: torch.Tensor  # (rows,) log-probabilities under the rollout's policy
    advantages: torch.Tensor  # (rows,)
    returns: torch.Tensor  # (B,) or (B, W)
    values: torch.Tensor  # (B,) or (B, W) the rollout's values
    states: torch.Tensor | None = None  # (B, state_dim) critic rows


@dataclass(frozen=True)
class LossTerms:
    """The PPO loss of one minibatch and its diagnostics."""

    loss: torch.Tensor
    policy_loss: torch.Tensor
    value_loss: torch.Tensor
    entropy: torch.Tensor
    ratio: torch.Tensor  # (rows,) pi_new / pi_old
    approx_kl: torch.Tensor
    clip_fraction: torch.Tensor

    def diagnostics(self) -> torch.Tensor:
        """The :data:`DIAGNOSTICS` as one tensor, detached."""
        return torch.stack([getattr(self, name) for name in DIAGNOSTICS]).detach()


def ppo_loss(agent: Agent, mb: Minibatch, config: PPOConfig) -> LossTerms:
    """Clipped surrogate + (clipped) value loss - entropy bonus on one minibatch
    (docs/llara.md#gae-ppo-v-a-gae-ppo-strategy)."""
    _, logprob, entropy, value = agent.get_action_and_value(mb.obs, mb.actions, state=mb.states)
    logratio = logprob - mb.logprobs
    ratio = logratio.exp()
    advantages = mb.advantages
    if config.norm_adv:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    policy_loss = torch.max(
        -advantages * ratio, -advantages * ratio.clamp(1.0 - config.clip_coef, 1.0 + config.clip_coef)
    ).mean()
    if config.clip_vloss:
        clipped = mb.values + (value - mb.values).clamp(-config.clip_coef, config.clip_coef)
        value_loss = 0.5 * torch.max((value - mb.returns).square(), (clipped - mb.returns).square()).mean()
    else:
        value_loss = 0.5 * (value - mb.returns).square().mean()
    entropy_mean = entropy.mean()
    loss = policy_loss - config.ent_coef * entropy_mean + config.vf_coef * value_loss
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - logratio).mean()
        clip_fraction = ((ratio - 1.0).abs() > config.clip_coef).float().mean()
    return LossTerms(loss, policy_loss, value_loss, entropy_mean, ratio.detach(), approx_kl, clip_fraction)
