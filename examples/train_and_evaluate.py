"""Train ARPO-PPO from Python and compare it with the geometric heuristic on the same episodes.

    python examples/train_and_evaluate.py                 # the default budget (about a minute on 2 cores)
    python examples/train_and_evaluate.py --steps 4096    # a smoke run

What the command line does with ``laenet train`` and ``laenet evaluate``, as library calls.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from laenet.env.evaluation import evaluate_policy
from laenet.model.rewards import bottleneck_reward
from laenet.model.scenario import load_scenario
from laenet.rl.config import PPOConfig
from laenet.rl.methods import make_policy
from laenet.rl.policy_io import load_policy
from laenet.rl.trainer import train

HERE = Path(__file__).resolve().parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default=str(HERE / "custom_scenario.yaml"), help="a path or built-in name")
    parser.add_argument("--steps", type=int, default=65_536, help="environment steps of the training")
    parser.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    parser.add_argument("--out", type=Path, default=None, help="run directory to keep (default: none)")
    args = parser.parse_args()

    scenario = load_scenario(args.scenario)  # validated; errors name the file and the field
    # Every PPO setting has a default (docs/llara.md#gae-ppo-v-a-gae-ppo-strategy); total_steps is rounded
    # down to whole iterations of num_envs * num_steps slots.
    config = PPOConfig(total_steps=args.steps, num_envs=32, num_steps=64, eval_every=5, seed=0)
    result = train(scenario, bottleneck_reward, config, out_dir=args.out, progress=False, label="bottleneck")
    print(
        f"trained {result.policy.name}: {result.iterations} iterations, {result.global_step} steps, "
        f"evaluation latency {result.initial_eval_latency_s:.3f} s -> {result.final_eval_latency_s:.3f} s"
    )

    # A run directory is a policy too: load_policy(args.out) gives back what `laenet evaluate --policy DIR` uses.
    policy = load_policy(args.out) if args.out is not None else result.policy
    # The common evaluator: every policy sees the same episodes (seeds 0..episodes-1), so differences are
    # not fading luck.
    for candidate in (policy, make_policy("gh", scenario)):
        ev = evaluate_policy(scenario, candidate, episodes=args.episodes, seed=0)
        print(
            f"{candidate.name:>12}: latency {ev.latency_mean_s:.3f} ± {ev.latency_ci95_s:.3f} s "
            f"(95 % CI), {int(ev.unfinished.sum())} unfinished users"
        )


if __name__ == "__main__":
    main()
