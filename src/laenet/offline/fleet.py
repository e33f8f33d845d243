"""The offline plan of a fleet of K UAVs (docs/fleets.md#fleet-k-uavs-beyond-the-paper): each UAV planned for its
own users by :func:`laenet.offline.plan.plan_batch`, then refined jointly when the plans break the separation
rule."""

from __future__ import annotations

import numpy as np
import torch

from laenet.model.scenario import Scenario, User
from laenet.offline.plan import (
    DTYPE,
    BatchPlan,
    OptimiserSettings,
    PlanProblem,
    plan_batch,
    rollout,
    squash,
    unsquash,
    user_latency,
)
from laenet.optim.arpo import ResourceProblem, arpo
from laenet.optim.association import session_serving


# ------------------------------------------------------------------------------------------------ fleets
def _own_scenario(scenario: Scenario, uav: int, users: tuple[User, ...]) -> Scenario:
    """UAV ``uav`` of a fleet alone with ``users`` (its own): the single-UAV scenario its plan is made in."""
    data = scenario.model_dump()
    data.update(
        uav=scenario.fleet[uav].model_dump(),
        uavs=None,
        association="kmeans",
        users=[u.model_dump() for u in users],
        batches=None,
    )
    return Scenario.model_validate(data)


def _separation(
    positions: torch.Tensor, completion: torch.Tensor, min_separation_m: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Violations (pairs closer than ``min_separation_m`` after each move of the episode, which ends with the
    slot of the last upload, ``completion`` ``(S,)``) and their smooth surrogate ``sum relu(1 - gap /
    min_separation_m)``, of fleet positions ``(S, T+1, K, 3)``; both ``(S,)``."""
    k = positions.shape[2]
    pairs = torch.ones(k, k, dtype=torch.bool).triu(1)
    gap = (positions[:, 1:, :, None, :] - positions[:, 1:, None, :, :]).norm(dim=-1)[..., pairs]  # (S, T, pairs)
    played = (torch.arange(gap.shape[1]) <= completion[:, None])[..., None]
    shortfall = torch.relu(1.0 - gap / max(min_separation_m, 1e-9)) * played
    return ((gap < min_separation_m) & played).sum(dim=(1, 2)), shortfall.sum(dim=(1, 2))


def plan_fleet(
    scenario: Scenario, users: tuple[User, ...], settings: OptimiserSettings = OptimiserSettings()
) -> BatchPlan:
    """The offline plan of a fleet (docs/fleets.md#fleet-k-uavs-beyond-the-paper): the association and ARPO of
    the environment (every user's gain at its serving UAV's start, one deadline), each UAV planned for its own
    users by :func:`plan_batch` (the fleet's objective is the largest of theirs), then, when the plans break
    the separation rule, all K action sequences refined jointly by Adam on the log-sum-exp latency plus
    ``separation_penalty`` seconds per violation (a smooth hinge in the distance), the best iterate kept by
    latency plus the penalty.  A UAV that serves nobody hovers."""
    fleet, n = scenario.fleet, len(users)
    starts = np.asarray([uav.start for uav in fleet], dtype=np.float64)
    serving = session_serving(scenario, users)
    alloc = arpo(ResourceProblem.from_scenario(scenario, users=users, pose=starts[serving]), scenario.objective.zeta)
    problems: dict[int, tuple[np.ndarray, PlanProblem]] = {}  # UAV -> (its users, its plan problem)
    actions, names = [], []
    for k in range(len(fleet)):
        mine = np.flatnonzero(serving == k)
        if len(mine) == 0:
            actions.append(torch.zeros(scenario.horizon_slots, 3, dtype=DTYPE))
            names.append(f"UAV {k}: hover (no users)")
            continue
        own = _own_scenario(scenario, k, tuple(users[i] for i in mine))
        problem = PlanProblem.from_scenario(own, own.users or (), starts[k]).with_power(alloc.power_w[mine])
        assert np.array_equal(problem.resolution_index.numpy(), alloc.resolution_index[mine])
        plan = plan_batch(problem, settings)
        problems[k] = (mine, problem)
        actions.append(plan.actions)
        names.append(f"UAV {k}: {plan.start_name}")
    limits = {
        k: problems[k][1]
        if k in problems
        # an idle UAV's problem serves for its motion limits only
        else PlanProblem.from_scenario(_own_scenario(scenario, k, users[:1]), users[:1], starts[k])
        for k in range(len(fleet))
    }

    def fly(joint: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Positions ``(S, T+1, K, 3)``, every user's T_total ``(S, N)`` and completion slot ``(S, N)``."""
        flown = [rollout(joint[:, :, k], limits[k]) for k in range(len(fleet))]
        total = torch.zeros(joint.shape[0], n, dtype=DTYPE)
        slot = torch.zeros(joint.shape[0], n, dtype=torch.int64)
        for k, (mine, problem) in problems.items():
            t_k, s_k = user_latency(flown[k], problem)
            index = torch.as_tensor(mine)
            total = total.index_copy(1, index, t_k)  # out of place: autograd flows through every UAV's part
            slot[:, index] = s_k
        return torch.stack(flown, dim=2), total, slot

    joint = torch.stack(actions, dim=1)[None]  # (1, T, K, 3)
    penalty = scenario.separation_penalty
    with torch.no_grad():
        positions, total, slot = fly(joint)
        violations, _ = _separation(positions, slot.max(dim=1).values, scenario.min_separation_m)
    name = "; ".join(names)
    if int(violations[0]) > 0 and len(fleet) > 1:
        best_value = float(total.max() + penalty * violations[0])
        best_actions = joint[0].clone()
        w = unsquash(joint.clone()).requires_grad_(True)
        optimiser = torch.optim.Adam([w], lr=settings.learning_rate)
        ratio = settings.temperature_end_s / settings.temperature_start_s
        for i in range(settings.iterations):
            temperature = settings.temperature_start_s * ratio ** (i / max(settings.iterations - 1, 1))
            candidate = squash(w)
            positions, total, slot = fly(candidate)
            count, shortfall = _separation(positions, slot.max(dim=1).values, scenario.min_separation_m)
            with torch.no_grad():
                value = float(total.max() + penalty * count[0])
                if value < best_value:
                    best_value, best_actions = value, candidate[0].detach().clone()
            loss = (temperature * torch.logsumexp(total / temperature, dim=-1) + penalty * shortfall).sum()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        joint = best_actions[None]
        with torch.no_grad():
            positions, _, slot = fly(joint)
            refined, _ = _separation(positions, slot.max(dim=1).values, scenario.min_separation_m)
        name += f"; joint separation refinement ({int(violations[0])} -> {int(refined[0])} violations)"
    with torch.no_grad():
        _, _, slot = fly(joint)
        last = int(slot.max())
        chosen = joint[0].clone()
        chosen[last:] = 0.0
        positions, total, slot = fly(chosen[None])
        violations, _ = _separation(positions, slot.max(dim=1).values, scenario.min_separation_m)
    return BatchPlan(
        actions=chosen,
        positions=positions[0],
        planned_latency_s=float(total.max()),
        user_latency_s=total[0],
        completion_slot=last,
        start_name=name,
        power_w=torch.as_tensor(alloc.power_w, dtype=DTYPE),
        resolution_index=torch.as_tensor(alloc.resolution_index),
        separation_violations=int(violations[0]),
    )
