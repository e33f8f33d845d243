"""The common evaluator (docs/mdp.md#policies-and-the-evaluator): every method on the same episodes, with common
random numbers.

Episode i uses seed ``base_seed + i`` for every method, so fading (and, for ``layout: random``, the users)
are identical across methods.  For ``batches:`` scenarios one run serves every batch in turn from the last
position; each batch counts as one sample of the latency.  Fleets (docs/fleets.md#fleet-k-uavs-beyond-the-paper)
add the separation violations and per-UAV statistics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.stats
import torch
from rich.progress import Progress

from laenet.env.core import BatchedUAVEnv
from laenet.env.policies import Policy
from laenet.errors import LaenetError
from laenet.model.scenario import Scenario


@dataclass(frozen=True)
class EvaluationResult:
    """Per-episode outcomes of one policy; arrays of shape (episodes * batches,)."""

    policy: str
    scenario: str
    episodes: int
    seed: int
    latency_s: np.ndarray
    objective: np.ndarray
    sum_power_w: np.ndarray
    unfinished: np.ndarray
    uplink_s: np.ndarray  # (samples, N)
    total_s: np.ndarray  # (samples, N)
    batch_index: np.ndarray
    trajectory: np.ndarray  # (slots + 1, 3) of run 0 ((slots + 1, K, 3) for a fleet), all batches concatenated
    users: np.ndarray  # (batches, N, 3) users of run 0
    separation_violations: np.ndarray  # (samples,) pairs of UAVs closer than min_separation_m, over all slots
    uav_latency_s: np.ndarray  # (samples, K) max T_total over each UAV's users (0 for a UAV serving nobody)
    uav_users: np.ndarray  # (samples, K) users served by each UAV
    uav_distance_m: np.ndarray  # (samples, K) 3-D distance each UAV flew

    @property
    def latency_mean_s(self) -> float:
        return float(self.latency_s.mean())

    @property
    def latency_ci95_s(self) -> float:
        return confidence_half_width(self.latency_s)

    def summary(self) -> dict[str, Any]:
        """The JSON of ``laenet evaluate`` (docs/mdp.md#policies-and-the-evaluator)."""
        return {
            "policy": self.policy,
            "scenario": self.scenario,
            "episodes": self.episodes,
            "seed": self.seed,
            "latency_mean_s": self.latency_mean_s,
            "latency_ci95_s": self.latency_ci95_s,
            "objective_mean": float(self.objective.mean()),
            "sum_power_w": float(self.sum_power_w.mean()),
            "unfinished": int(self.unfinished.sum()),
            "num_uavs": int(self.uav_users.shape[1]),
            "separation_violations": int(self.separation_violations.sum()),
            "per_uav": [
                {
                    "uav": k,
                    "latency_mean_s": float(self.uav_latency_s[:, k].mean()),
                    "users_mean": float(self.uav_users[:, k].mean()),
                    "distance_mean_m": float(self.uav_distance_m[:, k].mean()),
                }
                for k in range(self.uav_users.shape[1])
            ],
            "trajectory": self.trajectory.tolist(),
        }


def confidence_half_width(values: np.ndarray, level: float = 0.95) -> float:
    """Half width of the Student-t confidence interval of the mean (0 for a single sample)."""
    n = len(values)
    if n < 2:
        return 0.0
    return float(scipy.stats.t.ppf(0.5 + level / 2, n - 1) * values.std(ddof=1) / math.sqrt(n))


def evaluate_policy(
    scenario: Scenario, policy: Policy, episodes: int = 100, seed: int = 0, device: str = "cpu", progress: bool = False
) -> EvaluationResult:
    """Run ``episodes`` episodes (all batches of each) of ``policy`` and collect the evaluator's statistics
    (docs/mdp.md#policies-and-the-evaluator)."""
    if episodes < 1:
        raise LaenetError(f"--episodes must be at least 1, got {episodes}")
    env = BatchedUAVEnv(
        scenario,
        episodes,
        seed=seed,
        device=device,
        resources=policy.resources,
        record_trajectory=True,
        allocator=getattr(policy, "allocator", None),
    )
    num_batches = len(scenario.batches) if scenario.batches is not None else 1
    obs = env.reset(seed=seed)
    collected: list[list[Any]] = [[] for _ in range(episodes)]
    remaining = episodes * num_batches
    max_steps = scenario.horizon_slots * num_batches
    with Progress(transient=True, disable=not progress) as bar:
        task = bar.add_task(f"evaluating {policy.name}", total=remaining)
        with torch.no_grad():
            for _ in range(max_steps):
                out = env.step(policy.act(obs, env))
                obs = out.obs
                if out.episodes is not None:
                    remaining -= _collect(out.episodes, collected, num_batches)
                    bar.update(task, completed=episodes * num_batches - remaining)
                if remaining == 0:
                    break
    return _result(scenario, policy, episodes, seed, collected)


def _collect(ep: Any, collected: list[list[Any]], num_batches: int) -> int:
    added = 0
    for row, env_index in enumerate(ep.env_index.tolist()):
        if len(collected[env_index]) < num_batches:
            path = ep.trajectory[row].cpu().numpy()
            flown = np.linalg.norm(np.diff(path, axis=0), axis=-1).sum(axis=0)
            collected[env_index].append(
                {
                    "latency": float(ep.latency_s[row]),
                    "objective": float(ep.objective[row]),
                    "sum_power": float(ep.sum_power_w[row]),
                    "unfinished": int(ep.unfinished[row]),
                    "uplink": ep.uplink_s[row].cpu().numpy(),
                    "total": ep.total_s[row].cpu().numpy(),
                    "batch": int(ep.batch_index[row]),
                    "users": ep.users[row].cpu().numpy(),
                    "trajectory": path,
                    "violations": int(ep.separation_violations[row]),
                    "uav_latency": ep.uav_latency_s[row].cpu().numpy(),
                    "uav_users": ep.uav_users[row].cpu().numpy(),
                    "uav_distance": np.atleast_1d(flown),
                }
            )
            added += 1
    return added


def _result(
    scenario: Scenario, policy: Policy, episodes: int, seed: int, collected: list[list[dict[str, Any]]]
) -> EvaluationResult:
    rows = [r for runs in collected for r in runs]
    first = collected[0]
    trajectory = np.concatenate([first[0]["trajectory"]] + [r["trajectory"][1:] for r in first[1:]])
    return EvaluationResult(
        policy=policy.name,
        scenario=scenario.name,
        episodes=episodes,
        seed=seed,
        latency_s=np.array([r["latency"] for r in rows]),
        objective=np.array([r["objective"] for r in rows]),
        sum_power_w=np.array([r["sum_power"] for r in rows]),
        unfinished=np.array([r["unfinished"] for r in rows]),
        uplink_s=np.stack([r["uplink"] for r in rows]),
        total_s=np.stack([r["total"] for r in rows]),
        batch_index=np.array([r["batch"] for r in rows]),
        trajectory=trajectory,
        users=np.stack([r["users"] for r in first]),
        separation_violations=np.array([r["violations"] for r in rows]),
        uav_latency_s=np.stack([r["uav_latency"] for r in rows]),
        uav_users=np.stack([r["uav_users"] for r in rows]),
        uav_distance_m=np.stack([r["uav_distance"] for r in rows]),
    )
