"""The networks of the trajectory policy (``PPOConfig.policy_net``) and each one's own training defaults.

Torch-free, so that the experiments can name a net's settings without importing the trainer.
"""

from __future__ import annotations

from typing import Any

POLICY_NETS = ("mlp", "set")  # mlp: flat MLPs over the observation; set: the permutation-invariant set network
# each net's defaults for the PPO fields where it differs from the class defaults, applied by PPOConfig.for_net
# (what `laenet train --policy-net NET` and the fleet experiment use): the set network trains with a smaller
# width, step and exploration noise, which keep its remaining-weighted start
# (docs/results.md#a-learned-fleet-policy-ahead-of-arpo-gh-the-set-network)
NET_DEFAULTS: dict[str, dict[str, Any]] = {
    "mlp": {},
    "set": {"hidden": 32, "learning_rate": 5e-4, "init_log_std": -1.0},
}
