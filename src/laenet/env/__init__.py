"""The trajectory MDP (§V-C): the batched core and its Gymnasium / Stable-Baselines3 adapters.

Importing this package registers ``laenet/UAVInference-v0`` with Gymnasium (see :mod:`laenet.env.gym_env`).
"""

from laenet.env.gym_env import ENV_ID, UAVInferenceEnv, register_envs

register_envs()

__all__ = ["ENV_ID", "UAVInferenceEnv", "register_envs"]
