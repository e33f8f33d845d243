"""Generalised advantage estimation (:func:`compute_gae`)."""

from __future__ import annotations

import torch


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
