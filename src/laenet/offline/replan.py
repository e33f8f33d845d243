"""The offline plan as a teacher of a learned policy (docs/fleets.md#a-teacher-for-the-set-network): the plan of a
sampled episode, and the plan made again from a state under way (DAgger's relabelling).

A state under way is an episode of a :class:`laenet.env.core.BatchedUAVEnv` in slot t: where each UAV is, what
each user has left to upload.  Its re-plan is, UAV by UAV, the single-UAV plan (:func:`laenet.offline.plan.
plan_batch`) of the UAV's own users with data left, their remaining bits as payload, from the UAV's position
over the ``T - t`` slots left, with the users' fixed ``(r, P)``; its first move is the teacher's action.  Each
UAV is re-planned alone (its path changes only its own users' latencies), without the joint separation
refinement of :func:`laenet.offline.fleet.plan_fleet`: the separation shield keeps a flown policy apart.
"""

from __future__ import annotations

import dataclasses
import time

import torch

from laenet.env.core import BatchedUAVEnv
from laenet.model.channel import ChannelParams
from laenet.model.scenario import Scenario
from laenet.offline.fleet import plan_fleet
from laenet.offline.plan import DTYPE, BatchPlan, OptimiserSettings, PlanProblem, plan_batch
from laenet.offline.policy import episode_layout, single_thread


@dataclasses.dataclass
class PlanCost:
    """What the plans of a teacher cost: how many were made and their wall seconds (one torch thread)."""

    plans: int = 0
    seconds: float = 0.0

    def add(self, other: PlanCost) -> None:
        self.plans += other.plans
        self.seconds += other.seconds

    @property
    def per_plan_s(self) -> float:
        return self.seconds / self.plans if self.plans else 0.0


def plan_episode(scenario: Scenario, seed: int, settings: OptimiserSettings) -> tuple[BatchPlan, float]:
    """The offline plan of episode ``seed`` of ``scenario`` (its users and association fixed,
    :func:`laenet.offline.policy.episode_layout`) and its wall seconds: actions ``(T, K, 3)`` (``(T, 3)`` for
    one UAV, as a fleet of one) the environment replays."""
    fixed = episode_layout(scenario, seed)
    began = time.perf_counter()
    with single_thread():
        plan = plan_fleet(fixed, fixed.fixed_user_sets[0], settings)
    return plan, time.perf_counter() - began


def state_problem(env: BatchedUAVEnv, row: int, uav: int) -> PlanProblem | None:
    """UAV ``uav`` of episode ``row`` in its current slot as a plan problem: its own users with data left (their
    backlog as payload, their fixed ``(r, P)``), from where it is, over the slots left; None when none is left."""
    mine = ((env.serving[row] == uav) & (env.backlog[row] > 0)).nonzero()[:, 0].cpu()
    if mine.numel() == 0:
        return None
    scenario, fleet = env.scenario, env.fleet[uav]

    def t(x: torch.Tensor) -> torch.Tensor:
        return x.detach().cpu().to(DTYPE)

    payload = t(env.backlog[row, mine])
    return PlanProblem(
        users=t(env.users[row, mine]),
        power_w=t(env.power[row, mine]),
        bandwidth_hz=t(env.bandwidth[row, mine]),
        payload_bits=payload,
        gamma_s=t(env.processing[row, mine] + env.downlink[row, mine]),
        start=t(env.fleet_pos[row, uav]),
        lo=torch.tensor([scenario.area.x[0], scenario.area.y[0], fleet.altitude[0]], dtype=DTYPE),
        hi=torch.tensor([scenario.area.x[1], scenario.area.y[1], fleet.altitude[1]], dtype=DTYPE),
        step_xy=scenario.slot_s * fleet.max_speed_xy,
        step_z=scenario.slot_s * fleet.max_speed_z,
        slot_s=scenario.slot_s,
        horizon=max(env.horizon - int(env.t[row]), 1),
        channel=ChannelParams.from_config(scenario.channel),
        high_demand=payload >= 0.5 * payload.max(),
        resolution_index=env.params.resolution[row, mine].cpu(),
    )


def replan_moves(
    env: BatchedUAVEnv, rows: torch.Tensor, settings: OptimiserSettings, min_users: int = 1
) -> tuple[torch.Tensor, torch.Tensor, PlanCost]:
    """The teacher's joint action at the current state of the episodes ``rows`` ``(R,)``: ``(R, K, 3)``, each
    UAV's first move of its re-plan (:func:`state_problem`), and which UAVs were re-planned ``(R, K)``: those with
    at least ``min_users`` users with data left (the others: zeros); with the plans' cost."""
    moves = torch.zeros(rows.shape[0], env.num_uavs, 3, dtype=DTYPE)
    active = torch.zeros(rows.shape[0], env.num_uavs, dtype=torch.bool)
    cost = PlanCost()
    began = time.perf_counter()
    with single_thread(), torch.enable_grad():  # the planner's Adam needs autograd, whatever the caller's mode
        for i, row in enumerate(rows.tolist()):
            for uav in range(env.num_uavs):
                problem = state_problem(env, row, uav)
                if problem is None or problem.users.shape[0] < min_users:
                    continue
                moves[i, uav] = plan_batch(problem, settings).actions[0]
                active[i, uav] = True
                cost.plans += 1
    cost.seconds = time.perf_counter() - began
    return moves, active, cost
