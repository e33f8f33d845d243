"""A reward function as the trainer calls it: its failures, wrong shapes and NaNs as one-line errors
(:func:`checked_reward`, :func:`validate_reward`) and the policy's name (:func:`policy_name`)."""

from __future__ import annotations

import torch

from laenet.env.core import BatchedUAVEnv
from laenet.errors import LaenetError
from laenet.model.rewards import BUILTIN_REWARDS, RewardContext, RewardFn, RewardOutput, split_reward
from laenet.model.scenario import Scenario

POLICY_NAMES = {"bottleneck": "ppo", "risk_aware": "llara"}


def policy_name(reward_fn: RewardFn, label: str = "") -> str:
    """``ppo`` for the bottleneck reward, ``llara`` for eq. 44, otherwise ``label`` or the function's name."""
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
    reward = env.step(torch.zeros(2, env.num_uavs, env.act_dim, dtype=env.dtype)).reward
    return 1 if reward.ndim == 1 else reward.shape[1]
