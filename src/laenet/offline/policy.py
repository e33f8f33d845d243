"""The offline plan flown as a :class:`laenet.env.policies.Policy`, and what the reports need around it: a random
layout fixed to one episode's users, and path-aware ``(r, P)`` for a learned policy."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from typing import ClassVar

import numpy as np
import torch

from laenet.env.core import Allocator, BatchedUAVEnv, ResourceMode
from laenet.env.evaluation import evaluate_policy
from laenet.env.policies import Policy
from laenet.errors import LaenetError
from laenet.model.scenario import Scenario
from laenet.offline.fleet import plan_fleet
from laenet.offline.plan import (
    SELECTION_EPISODES,
    SELECTION_SEED,
    BatchPlan,
    OptimiserSettings,
    PlanProblem,
    plan_batch,
    plan_jointly,
)
from laenet.optim.resources import PathAllocator, gh_path


# ------------------------------------------------------------------------------------------------ policy
@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Run torch on one thread: the planner's tensors are tiny, and extra intra-op threads only contend
    (ten times slower on two shared cores)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


class OfflinePolicy:
    """The offline plan as a :class:`laenet.env.policies.Policy`: ARPO's ``(r, P)`` and an open-loop trajectory.

    In slot t of batch b the action is the plan's move of slot t whenever the UAV is on the plan (always,
    for single layouts and for the first batch).  A later batch starts wherever the previous episode ended,
    which depends on the fading; there the action steers toward the planned waypoint of slot t+1 at up to
    full speed, which rejoins the plan within a slot or two.
    """

    name = "offline"
    resources: ResourceMode = "arpo"
    _cache: ClassVar[dict[str, OfflinePolicy]] = {}  # per scenario and settings: evaluate + report plan once

    def __init__(self, batches: list[BatchPlan], runtime_s: float, allocator_from_plans: bool = False) -> None:
        self.batches = batches
        self.runtime_s = runtime_s
        # path mode: the (r, P) each batch's plan was made for; start mode: ARPO at the start, in the env
        self.allocator: Allocator | None = self.planned_resources if allocator_from_plans else None
        self.histories: list[list[float]] = []  # objective of every alternation iterate, per batch
        self._actions = torch.stack([b.actions for b in batches])  # (B, T, 3)
        self._positions = torch.stack([b.positions for b in batches])  # (B, T+1, 3)

    @classmethod
    def plan(cls, scenario: Scenario, settings: OptimiserSettings = OptimiserSettings()) -> OfflinePolicy:
        """Plan every batch (each from the previous plan's end position), cached per scenario."""
        if scenario.layout == "random":
            raise LaenetError(
                f"{scenario.name}: the offline planner needs a fixed layout, but this scenario draws "
                "new users every episode ('layout: random'); fix one layout first "
                "(laenet optimize-trajectory --layout-seed S)"
            )
        if scenario.num_uavs > 1 and len(scenario.fixed_user_sets) > 1:
            raise LaenetError(f"{scenario.name}: the offline planner plans a fleet for one user set, not 'batches'")
        key = scenario.model_dump_json() + repr(settings)
        if key not in cls._cache:
            began = time.perf_counter()
            start = np.asarray(scenario.uav.start, dtype=np.float64)
            batches = []
            histories = []
            with single_thread():
                for users in scenario.fixed_user_sets:
                    if scenario.num_uavs > 1:
                        plan = plan_fleet(scenario, users, settings)
                        history = [plan.planned_objective(scenario.objective.zeta)]
                    elif scenario.objective.resources == "path":
                        plan, history = plan_jointly(scenario, users, start, settings)
                    else:
                        plan = plan_batch(PlanProblem.from_scenario(scenario, users, start), settings)
                        history = [plan.planned_objective(scenario.objective.zeta)]
                    batches.append(plan)
                    histories.append(history)
                    start = batches[-1].end_position.numpy()
            policy = cls(
                batches, time.perf_counter() - began, allocator_from_plans=scenario.objective.resources == "path"
            )
            policy.histories = histories
            cls._cache[key] = policy
        return cls._cache[key]

    def planned_resources(
        self, users: dict[str, np.ndarray], start: np.ndarray, seeds: np.ndarray, batch: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The environment's allocator in path mode: the ``(r, P)`` each batch's plan was made for."""
        return (
            torch.stack([b.resolution_index for b in self.batches])[batch].numpy(),
            torch.stack([b.power_w for b in self.batches])[batch].numpy(),
        )

    def planned_objective(self, zeta: float) -> float:
        """The plan's ergodic objective ``latency + zeta sum P``, averaged over batches."""
        return float(np.mean([b.planned_objective(zeta) for b in self.batches]))

    @property
    def planned_latency_s(self) -> float:
        """The plan's ergodic objective, averaged over batches as the evaluator averages samples."""
        return float(np.mean([b.planned_latency_s for b in self.batches]))

    @property
    def trajectory(self) -> np.ndarray:
        """Planned waypoints up to each batch's planned end, batches concatenated, ``(slots + 1, 3)`` (a fleet:
        ``(slots + 1, K, 3)``)."""
        parts = [b.positions[: min(b.completion_slot + 1, b.positions.shape[0] - 1) + 1] for b in self.batches]
        return torch.cat([parts[0]] + [p[1:] for p in parts[1:]]).numpy()

    def act(self, obs: torch.Tensor, env: BatchedUAVEnv) -> torch.Tensor:
        batch = env.batch.cpu()
        slot = env.t.cpu()
        planned = self._actions[batch, slot].to(env.device, env.dtype)
        if env.num_uavs > 1:  # a fleet's plan has one batch: every UAV is on the plan in every slot
            return planned
        on_plan = torch.isclose(
            env.pos, self._positions[batch, slot].to(env.device, env.dtype), rtol=0.0, atol=1e-9
        ).all(dim=1, keepdim=True)
        offset = self._positions[batch, slot + 1].to(env.device, env.dtype) - env.pos
        a_xy = offset[:, :2] / env.scenario.slot_s / env.scenario.uav.max_speed_xy
        a_xy = a_xy / a_xy.norm(dim=1, keepdim=True).clamp_min(1.0)
        a_z = (offset[:, 2:] / env.scenario.slot_s / env.scenario.uav.max_speed_z).clamp(-1.0, 1.0)
        return torch.where(on_plan, planned, torch.cat([a_xy, a_z], dim=1))


def fixed_layout(scenario: Scenario, seed: int) -> Scenario:
    """A ``layout: random`` scenario turned into a fixed one: the users of episode ``seed`` every episode."""
    if scenario.layout != "random":
        return scenario
    data = scenario.model_dump()
    data.update(
        layout="fixed",
        num_users=None,
        user_defaults=None,
        name=f"{scenario.name}-layout{seed}",
        users=[u.model_dump() for u in scenario.episode_users(seed)],
    )
    return Scenario.model_validate(data)


def episode_layout(scenario: Scenario, seed: int) -> Scenario:
    """Episode ``seed`` of a random-layout scenario as a fixed layout: its users and their association to the
    UAVs (a fixed layout's k-means would draw its own), so that a plan for it flies the evaluator's episode
    ``seed``; a fixed layout is returned as it is."""
    if scenario.layout != "random":
        return scenario
    serving = BatchedUAVEnv(scenario, 1, seed=seed).params.serving  # (1, N), drawn per episode
    return fixed_layout(scenario, seed).with_updates(association=serving[0].tolist())


def learned_path_resources(policy: Policy, scenario: Scenario) -> dict[str, float]:
    """``resources: path`` for a learned policy, whose path is not known in advance: the better, by the mean
    objective on ``SELECTION_EPISODES`` draws of its own, of path-aware ARPO on the policy's own path over the
    mean channel (no fading; fixed layouts), on gh's path, and the joint offline plan's ``(r, P)`` (fixed
    single layouts).  Sets ``policy.allocator`` and returns every candidate's sampled objective."""
    candidates: dict[str, Allocator] = {
        "gh path": PathAllocator(scenario, lambda u, s, b, serving=None: gh_path(scenario, u, s, serving=serving))
    }
    if scenario.layout != "random":
        no_fading = {**scenario.channel.model_dump(), "fading": "none"}
        mean = scenario.with_updates(channel=no_fading).with_resources("start")
        flown = evaluate_policy(mean, policy, episodes=1, seed=SELECTION_SEED).trajectory
        own = np.concatenate([flown, np.repeat(flown[-1:], max(scenario.horizon_slots + 1 - len(flown), 0), axis=0)])
        if len(scenario.fixed_user_sets) == 1:
            candidates["own mean path"] = PathAllocator(scenario, lambda u, s, b, serving=None: own[None])
            candidates["joint plan"] = OfflinePolicy.plan(scenario).planned_resources
    scores = {}
    for name, allocator in candidates.items():
        # an allocator is optional on a Policy (evaluate_policy reads it with getattr); a learned one gets it here
        policy.allocator = allocator  # type: ignore[attr-defined]
        scores[name] = float(
            evaluate_policy(scenario, policy, episodes=SELECTION_EPISODES, seed=SELECTION_SEED).objective.mean()
        )
    policy.allocator = candidates[min(scores, key=scores.__getitem__)]  # type: ignore[attr-defined]
    return scores
