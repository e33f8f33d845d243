"""The trajectory MDP (§V-C): the batched core and its Gymnasium / Stable-Baselines3 adapters.

``laenet/UAVInference-v0`` is registered with Gymnasium by ``import laenet`` (:func:`laenet.register_envs`).
"""

from laenet import ENV_ID, register_envs
from laenet.env.gym_env import UAVInferenceEnv

register_envs()

__all__ = ["ENV_ID", "UAVInferenceEnv", "register_envs"]
