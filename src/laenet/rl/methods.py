"""Every method of the comparisons by name (§VII-C): the baselines of :mod:`laenet.env.policies`, the offline plan
of :mod:`laenet.offline` and trained runs of :mod:`laenet.rl` — one factory, so that ``laenet evaluate
--policy NAME``, ``optimize-trajectory --compare`` and the experiments build the same policy from the same name."""

from __future__ import annotations

from pathlib import Path

from laenet.env.policies import BUILTIN_POLICIES, Policy
from laenet.errors import LaenetError, did_you_mean
from laenet.model.scenario import Scenario
from laenet.offline import OfflinePolicy, learned_path_resources
from laenet.rl.policy_io import load_policy


def make_policy(spec: str, scenario: Scenario) -> Policy:
    """A policy by name (``rp``, ``rp-arpo``, ``gh``, ``hover``, ``offline``) or a training run directory; with
    path resources a trained policy gets its resource candidates (docs/beyond-the-paper.md "Resource modes")."""
    if spec in ("rp", "rp-arpo"):
        return BUILTIN_POLICIES[spec]()
    if spec in BUILTIN_POLICIES:
        return BUILTIN_POLICIES[spec](scenario)
    if spec == "offline":
        return OfflinePolicy.plan(scenario)
    path = Path(spec)
    if path.is_dir():
        policy = load_policy(path)
        if scenario.objective.resources == "path":
            policy.resource_candidates = learned_path_resources(policy, scenario)
        return policy
    hint = did_you_mean(spec, [*BUILTIN_POLICIES, "offline"])
    raise LaenetError(
        f"unknown policy '{spec}'{hint} (built-in: {', '.join([*BUILTIN_POLICIES, 'offline'])}, "
        "or a training run directory)"
    )
