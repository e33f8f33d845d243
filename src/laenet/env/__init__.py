"""The trajectory MDP (§V-C): the batched core, its Gymnasium, Stable-Baselines3, PettingZoo and TorchRL
adapters, the baselines and the common evaluator.

Importing it registers :data:`laenet.ENV_ID` with Gymnasium (by its entry-point string, so that the
environment's module loads only when it is made); ``gymnasium.make("laenet.env:laenet/UAVInference-v0")``
imports it first.  Gymnasium 1.x no longer loads the ``gymnasium.envs`` entry points of installed packages.
"""

import gymnasium

from laenet import ENV_ID

ENV_ENTRY_POINT = "laenet.env.gym_env:UAVInferenceEnv"


def register_envs() -> None:
    """Register :data:`laenet.ENV_ID` with Gymnasium (idempotent)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENV_ENTRY_POINT)


register_envs()
