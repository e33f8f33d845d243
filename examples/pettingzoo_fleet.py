"""A fleet of UAVs as a PettingZoo ``ParallelEnv``: ``laenet.env.pettingzoo.parallel_env``.

    python examples/pettingzoo_fleet.py [--scenario fleet-2]

Agents ``uav_0 ... uav_{K-1}`` act at once; each observes all N users relative to itself (with a flag for the
users it serves), the other UAVs and t/T, and moves by an action in [-1, 1]^3. The team reward goes to every
agent; ``state()`` is the global state a centralised critic sees.
"""

from __future__ import annotations

import argparse

import numpy as np
from pettingzoo.test import parallel_api_test

from laenet.env.pettingzoo import parallel_env


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="fleet-2", help="a fleet scenario (path or built-in name)")
    args = parser.parse_args()
    env = parallel_env(scenario=args.scenario, reward="bottleneck")
    parallel_api_test(env, num_cycles=env.core.horizon)  # PettingZoo's own API checks
    agent = env.possible_agents[0]
    print(
        f"agents: {', '.join(env.possible_agents)}; observation {env.observation_space(agent).shape}, "
        f"action {env.action_space(agent).shape}, state {env.state_space.shape}"
    )
    obs, infos = env.reset(seed=7)  # episode seed 7: the same users and fading as episode 7 of `laenet evaluate`
    rng = np.random.default_rng(0)
    total = 0.0
    while env.agents:
        # every UAV drifts toward the users it serves (the served-by-me flag is the last feature of each user)
        actions = {}
        for name, row in obs.items():
            per_user = (
                row[: 8 * env.core.num_users].reshape(env.core.num_users, 8)
                if env.core.num_uavs > 1
                else row[:-1].reshape(env.core.num_users, 7)
            )
            mine = per_user[per_user[:, -1] > 0] if env.core.num_uavs > 1 else per_user
            toward = -mine[:, :2].mean(axis=0) if len(mine) else np.zeros(2)
            move = np.append(toward / max(np.linalg.norm(toward), 1e-9), -0.5)
            actions[name] = np.clip(move + rng.normal(0.0, 0.2, 3), -1.0, 1.0).astype(np.float32)
        obs, rewards, terminations, truncations, infos = env.step(actions)
        total += rewards[agent]
    # The last step's infos carry the episode outcome (latency max_n T_total_n, separation violations, ...).
    info = infos[agent]
    print(
        f"episode {info['episode_seed']}: latency {info['latency_s']:.3f} s, team return {total:.1f}, "
        f"{info['unfinished']} unfinished users, {info['separation_violations']} separation violations, "
        f"{info['length']} slots"
    )


if __name__ == "__main__":
    main()
