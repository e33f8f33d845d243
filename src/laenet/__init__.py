"""laenet: UAV-enabled LAENets with onboard VLM inference (system model, ARPO, LLaRA).

The package is laid out as its layers, each importing only from those below it
(docs/beyond-the-paper.md#layers-and-imports):
:mod:`laenet.model` (the system model), :mod:`laenet.optim` (ARPO and the resources), :mod:`laenet.env` (the
MDP, its adapters, the baselines and the evaluator), :mod:`laenet.offline` (the offline plan and bound),
:mod:`laenet.rl` (PPO), :mod:`laenet.design` (LLM reward design and its sandbox), :mod:`laenet.experiments`
(the paper's experiments) and :mod:`laenet.commands` (the command line).  ``import laenet`` imports none of
them.
"""

__version__ = "0.1.0"

ENV_ID = "laenet/UAVInference-v0"  # the Gymnasium id, registered by ``import laenet.env``
