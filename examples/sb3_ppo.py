"""Stable-Baselines3 PPO on laenet's batched environment, scored by laenet's common evaluator.

    python examples/sb3_ppo.py --steps 20000

:class:`laenet.env.sb3.SB3UAVVecEnv` is an SB3 ``VecEnv`` over the batched core (no per-env Python
objects), so ``PPO("MlpPolicy", venv)`` trains on it as is. To score the SB3 model on exactly the episodes
every other method sees, wrap it as a :class:`laenet.env.policies.Policy` (``name``, ``resources``, ``act``).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from stable_baselines3 import PPO

from laenet.env.core import BatchedUAVEnv
from laenet.env.evaluation import evaluate_policy
from laenet.env.sb3 import SB3UAVVecEnv
from laenet.rl.methods import make_policy


class SB3Policy:
    """An SB3 model as a laenet policy: deterministic actions, ARPO's resolutions and powers."""

    resources = "arpo"

    def __init__(self, model: PPO, name: str = "sb3-ppo") -> None:
        self.model, self.name = model, name

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        action, _ = self.model.predict(obs.cpu().numpy().astype(np.float32), deterministic=True)
        return torch.as_tensor(action, dtype=env.dtype, device=env.device)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="dist-i")
    parser.add_argument("--steps", type=int, default=50_000, help="SB3 total_timesteps")
    parser.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    args = parser.parse_args()

    venv = SB3UAVVecEnv(args.scenario, num_envs=16, reward="bottleneck", seed=0)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=256, seed=0, verbose=0)
    model.learn(total_timesteps=args.steps)
    print(f"SB3 PPO: {model.num_timesteps} steps, {len(model.ep_info_buffer)} episodes in its info buffer")
    for policy in (SB3Policy(model), make_policy("gh", venv.scenario)):
        ev = evaluate_policy(venv.scenario, policy, episodes=args.episodes, seed=0)
        print(f"{policy.name:>8}: latency {ev.latency_mean_s:.3f} ± {ev.latency_ci95_s:.3f} s (95 % CI)")


if __name__ == "__main__":
    main()
