"""Reference flights: does a candidate reward rank flights the way their latencies do? (before any training)

:func:`reference_flights` flies the scenario's reference policies (``hover``, ``gh``, the offline plan for
fixed layouts, and the random walk ``rp-arpo``) on a few episodes and keeps every slot's reward context and
each episode's latency.  :func:`agreement` computes a reward's discounted return of every flight (PPO's
discount, only the slots of each episode's first run) and its rank agreement with latency, Kendall's tau
between return and minus latency (1: the reward orders the flights exactly as the objective does), and the
clearest inversion: of the pairs of flights of the same episode (same users, same fading) whose faster flight
(by at least :data:`INVERSION_MARGIN`) gets the lower return, the one with the largest latency ratio.  A
reward that prefers a slower flight to a faster one is told so in the refinement prompt, and with
``--precheck`` it is rejected before training (docs/llara.md#structured-reward-answers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.stats
import torch

from laenet.env.core import BatchedUAVEnv
from laenet.model.rewards import RewardContext, RewardFn, split_reward
from laenet.model.scenario import Scenario
from laenet.rl.methods import make_policy

REFERENCE_SEED = 3_000_000  # episodes of the reference flights: apart from training (>= 2**32) and scoring seeds
REFERENCE_EPISODES = 2
INVERSION_MARGIN = 0.05  # a flight at least 5 % faster should get the higher return
POLICIES = ("hover", "gh", "offline", "rp-arpo")


@dataclass(frozen=True)
class Flight:
    """One reference flight's slots: the reward contexts (E = the episodes), which rows still fly, latencies."""

    policy: str
    contexts: list[RewardContext]
    alive: torch.Tensor  # (slots, E) bool: the slot belongs to the row's first episode
    latency_s: np.ndarray  # (E,)


@dataclass(frozen=True)
class ReferenceFlights:
    """The flights of :func:`reference_flights`, with the discount their returns use."""

    flights: list[Flight]
    gamma: float

    @property
    def names(self) -> list[str]:
        return [f"{f.policy} (episode {i})" for f in self.flights for i in range(len(f.latency_s))]

    @property
    def episodes(self) -> np.ndarray:
        """The episode index of every flight."""
        return np.concatenate([np.arange(len(f.latency_s)) for f in self.flights])

    @property
    def latency_s(self) -> np.ndarray:
        return np.concatenate([f.latency_s for f in self.flights])


def _fly(scenario: Scenario, policy_name: str, episodes: int, seed: int) -> Flight:
    policy = make_policy(policy_name, scenario)
    env = BatchedUAVEnv(
        scenario, episodes, seed=seed, resources=policy.resources, allocator=getattr(policy, "allocator", None)
    )
    obs = env.reset(seed=seed)
    latency = np.full(episodes, np.nan)
    contexts, alive = [], []
    running = torch.ones(episodes, dtype=torch.bool)
    with torch.no_grad():
        for _ in range(scenario.horizon_slots):
            out = env.step(policy.act(obs, env))
            obs = out.obs
            contexts.append(out.ctx)
            alive.append(running.clone())
            if out.episodes is not None:
                for row, value in zip(out.episodes.env_index.tolist(), out.episodes.latency_s.tolist()):
                    if running[row]:
                        latency[row] = value
                        running[row] = False
            if not bool(running.any()):
                break
    return Flight(policy.name, contexts, torch.stack(alive), latency)


def reference_flights(
    scenario: Scenario, gamma: float, episodes: int = REFERENCE_EPISODES, seed: int = REFERENCE_SEED
) -> ReferenceFlights:
    """The reference policies' flights on ``episodes`` episodes from ``seed`` (no offline plan for random
    layouts or several batches, which it cannot plan)."""
    names = [p for p in POLICIES if p != "offline" or (scenario.layout != "random" and scenario.batches is None)]
    return ReferenceFlights([_fly(scenario, name, episodes, seed) for name in names], gamma)


@dataclass(frozen=True)
class Agreement:
    """A reward's returns on the reference flights, Kendall's tau with minus latency, and its clearest
    inversion as a sentence for the model (None when it has none)."""

    returns: list[float]
    tau: float | None
    inversion: str | None


def returns_of(reward_fn: RewardFn, flights: ReferenceFlights) -> np.ndarray:
    """The discounted return of every flight's first episode under ``reward_fn``."""
    values = []
    for flight in flights.flights:
        total = torch.zeros(flight.alive.shape[1], dtype=torch.float64)
        for t, ctx in enumerate(flight.contexts):
            rewards, _ = split_reward(reward_fn(ctx), flight.alive.shape[1], num_uavs=ctx.num_uavs)
            team = rewards if rewards.ndim == 1 else rewards.sum(dim=-1)
            total += flights.gamma**t * torch.where(flight.alive[t], team.double(), 0.0)
        values.append(total.numpy())
    return np.concatenate(values)


def agreement(reward_fn: RewardFn, flights: ReferenceFlights) -> Agreement:
    """Returns, rank agreement with latency and clearest inversion of ``reward_fn`` on ``flights``."""
    returns = returns_of(reward_fn, flights)
    latency = flights.latency_s
    tau = scipy.stats.kendalltau(returns, -latency).statistic
    names, episode = flights.names, flights.episodes
    worst = None
    for slow in range(len(latency)):
        for fast in range(len(latency)):
            slower = latency[slow] >= (1 + INVERSION_MARGIN) * latency[fast]
            if episode[slow] == episode[fast] and slower and returns[slow] > returns[fast]:
                ratio = latency[slow] / latency[fast]
                if worst is None or ratio > worst[0]:
                    worst = (ratio, slow, fast)
    inversion = None
    if worst is not None:
        _, slow, fast = worst
        inversion = (
            f"it prefers the slower flight '{names[slow]}' (latency {latency[slow]:.2f} s, return "
            f"{returns[slow]:.4g}) to the faster '{names[fast]}' (latency {latency[fast]:.2f} s, return "
            f"{returns[fast]:.4g})"
        )
    return Agreement([float(r) for r in returns], None if not math.isfinite(tau) else float(tau), inversion)
