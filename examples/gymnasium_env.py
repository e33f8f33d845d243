"""The trajectory MDP as a Gymnasium environment: ``laenet/UAVInference-v0``.

    python examples/gymnasium_env.py

Importing :mod:`laenet.env` registers the id. Keyword arguments of ``gymnasium.make`` go to
:class:`laenet.env.gym_env.UAVInferenceEnv`: ``scenario`` (path, built-in name or Scenario), ``reward`` (built-in
name, ``FILE.py:FUNC`` or a callable), ``fading``, ``resources`` and ``render_mode``.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium.utils.env_checker import check_env

import laenet.env  # noqa: F401  (registers laenet/UAVInference-v0)


def main() -> None:
    env = gymnasium.make("laenet/UAVInference-v0", scenario="dist-i", reward="risk_aware")
    check_env(env.unwrapped)  # Gymnasium's own API checks
    # Observation: per user the UAV-user offset, its resolution and power, the channel gain and the share of
    # its data still to upload, then t/T. Action: the (x, y, z) move in [-1, 1], scaled by the speed limits.
    # The resolutions and powers are ARPO's, fixed per episode.
    print("observation space:", env.observation_space, " action space:", env.action_space)
    obs, info = env.reset(seed=7)  # episode seed 7: the same fading as episode 7 of `laenet evaluate`
    rng = np.random.default_rng(0)
    total, done = 0.0, False
    while not done:
        action = np.clip(rng.normal([0.6, 0.6, -0.5], 0.3), -1.0, 1.0)  # a noisy drift toward the users
        obs, reward, terminated, truncated, info = env.step(action)
        total += reward
        done = terminated or truncated
    # The last step's info carries the episode outcome (latency max_n T_total_n, unfinished users, ...).
    print(
        f"episode {info['episode_seed']}: latency {info['latency_s']:.3f} s, return {total:.1f}, "
        f"{info['unfinished']} unfinished users, {info['length']} slots"
    )
    env.close()


if __name__ == "__main__":
    main()
