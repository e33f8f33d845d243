"""A custom reward written against :class:`laenet.model.rewards.RewardContext`.

A reward receives one slot of E parallel episodes with N users (torch tensors, leading dimension E, SI
units) and returns a tensor of shape (E,), optionally with named components of shape (E,) that training
logs in metrics.csv. Use it from the command line:

    laenet train dist-i --reward examples/custom_reward.py:reward --out runs/custom

or run this file to train it briefly next to the built-in bottleneck reward:

    python examples/custom_reward.py --steps 8192
"""

from __future__ import annotations

import argparse

import torch

from laenet.env.evaluation import evaluate_policy
from laenet.model.rewards import RewardContext, bottleneck_reward
from laenet.model.scenario import load_scenario
from laenet.rl.config import PPOConfig
from laenet.rl.trainer import train

MBIT = 1.0e6


def reward(ctx: RewardContext) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Penalise the mean backlog left after the slot (Mbit), plus a bonus for every upload finished in it.

    The backlog term keeps all users moving; the bonus (1 per user, paid once, when ``finished`` turns
    true) rewards the slot in which an upload completes.
    """
    backlog = -ctx.backlog_after.mean(dim=-1) / MBIT  # (E,)
    newly_done = ctx.finished & (ctx.backlog_before > 0)  # (E, N) bool
    bonus = newly_done.float().sum(dim=-1)
    return backlog + bonus, {"mean_backlog": backlog, "finish_bonus": bonus}


def main() -> None:
    parser = argparse.ArgumentParser(description="train the custom reward and the bottleneck reward briefly")
    parser.add_argument("--scenario", default="dist-i")
    parser.add_argument("--steps", type=int, default=32_768)
    args = parser.parse_args()
    scenario = load_scenario(args.scenario)
    config = PPOConfig(total_steps=args.steps, num_envs=32, num_steps=64, eval_every=4)
    for name, fn in (("custom", reward), ("bottleneck", bottleneck_reward)):
        result = train(scenario, fn, config, progress=False, label=name)
        ev = evaluate_policy(scenario, result.policy, episodes=50)
        print(
            f"{name:>10}: latency {ev.latency_mean_s:.3f} ± {ev.latency_ci95_s:.3f} s after {result.global_step} "
            f"steps; last logged components: "
            + ", ".join(f"{k} = {v:.3f}" for k, v in result.history[-1].items() if k.startswith("reward/"))
        )


if __name__ == "__main__":
    main()
