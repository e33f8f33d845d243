"""Offline near-optimal trajectory and a latency lower bound: the reference every learned policy is measured
against (docs/beyond-the-paper.md "Offline planner and lower bound").

* :mod:`laenet.offline.plan`: the open-loop plan of one UAV (ARPO's ``(r, P)`` at the start, the waypoints
  optimised in advance on the ergodic rates), and its alternation with path-aware ARPO;
* :mod:`laenet.offline.fleet`: the plan of a fleet of K UAVs;
* :mod:`laenet.offline.policy`: the plan flown as a policy, fixed layouts, path resources of learned policies;
* :mod:`laenet.offline.bound`: the per-episode lower bounds of the latency and the objective, and the gaps.
"""

from laenet.offline.bound import gap_to_bound, gap_to_offline, latency_bound, objective_bound
from laenet.offline.fleet import plan_fleet
from laenet.offline.plan import (
    POWER_GRID,
    SELECTION_EPISODES,
    SELECTION_SEED,
    BatchPlan,
    OptimiserSettings,
    PlanProblem,
    SampledChannel,
    optimise,
    plan_batch,
    plan_jointly,
    rollout,
    squash,
    start_targets,
    straight_paths,
    unsquash,
    user_latency,
    worst_latency,
)
from laenet.offline.policy import OfflinePolicy, fixed_layout, learned_path_resources, single_thread

__all__ = [
    "POWER_GRID",
    "SELECTION_EPISODES",
    "SELECTION_SEED",
    "BatchPlan",
    "OfflinePolicy",
    "OptimiserSettings",
    "PlanProblem",
    "SampledChannel",
    "fixed_layout",
    "gap_to_bound",
    "gap_to_offline",
    "latency_bound",
    "learned_path_resources",
    "objective_bound",
    "optimise",
    "plan_batch",
    "plan_fleet",
    "plan_jointly",
    "rollout",
    "single_thread",
    "squash",
    "start_targets",
    "straight_paths",
    "unsquash",
    "user_latency",
    "worst_latency",
]
