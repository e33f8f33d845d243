"""TorchRL's PPO on laenet's batched environment, scored by laenet's common evaluator (extra ``torchrl``).

    python examples/torchrl_ppo.py --steps 200000

:func:`laenet.env.torchrl.make_env` is a TorchRL ``EnvBase`` with ``batch_size=[E]`` over the batched core: E
episodes per step, automatic resets handed to TorchRL, laenet's episode seeds.  A fleet is the agent group
``"agents"`` (MAPPO: ``--scenario fleet-2``).  :func:`laenet.rl.torchrl_ppo.train_ppo` is TorchRL's collector, GAE
and ``ClipPPOLoss`` on it; :class:`laenet.env.torchrl.TorchRLPolicy` flies the trained actor on the episodes every
other method sees.
"""

from __future__ import annotations

import argparse

from torchrl.envs.utils import check_env_specs

from laenet.env.evaluation import evaluate_policy
from laenet.env.torchrl import make_env
from laenet.model.scenario import load_scenario
from laenet.rl.methods import make_policy
from laenet.rl.torchrl_ppo import TorchRLPPOConfig, train_ppo


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="dist-i")
    parser.add_argument("--steps", type=int, default=200_000, help="environment slots of training")
    parser.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    args = parser.parse_args()
    scenario = load_scenario(args.scenario)

    env = make_env(scenario, num_envs=8, seed=0)  # env i plays episode seeds i, i + 8, ... as `laenet evaluate`
    check_env_specs(env)
    data = env.rollout(scenario.horizon_slots, break_when_any_done=False)  # random actions, automatic resets
    ends = int(data["next", "done"].sum())
    print(
        f"rollout: batch {list(data.batch_size)}, {ends} episodes ended, keys "
        f"{sorted(str(k) for k in data['next'].keys(include_nested=True, leaves_only=True))}"
    )

    config = TorchRLPPOConfig(total_steps=args.steps, num_envs=min(256, max(8, args.steps // 16)))
    result = train_ppo(scenario, config)
    print(f"TorchRL PPO: {result.steps} steps in {result.iterations} iterations")
    for policy in (result.policy, make_policy("gh", scenario)):
        ev = evaluate_policy(scenario, policy, episodes=args.episodes, seed=0)
        print(f"{policy.name:>13}: latency {ev.latency_mean_s:.3f} ± {ev.latency_ci95_s:.3f} s (95 % CI)")


if __name__ == "__main__":
    main()
