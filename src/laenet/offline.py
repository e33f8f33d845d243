"""Offline near-optimal trajectory and a latency lower bound: the reference every learned policy is measured
against (issue 7, docs/model.md "Offline planner and lower bound").

The planner fixes ARPO's ``(r, P)`` at the start pose, exactly as the environment does with
``resources="arpo"``, and optimises the whole waypoint sequence in advance to minimise the worst user's
completion time ``max_n T_total_n`` under C2-C4 and the area, with every slot's rate replaced by its ergodic
value ``E_g[B log2(1 + P beta_bar g / sigma^2)]`` (fading-aware but open loop):

* moves are unconstrained variables squashed into the speed limits (xy: tanh of the radius onto the disc of
  radius ``alpha V_xy``; z: tanh onto ``[-alpha V_z, alpha V_z]``), and positions follow by the
  environment's own move-then-clip rule, so a plan is an action sequence the environment replays exactly;
* each user's completion time is computed exactly from the cumulative ergodic bits (eq. 11's partial last
  slot is the piecewise-linear interpolation of the cumulative curve, continuous and differentiable almost
  everywhere), with docs/model.md#23-uplink-iii-c-uplink-transmission-time's rule for users unfinished at the horizon;
* the max over users is a log-sum-exp whose temperature is annealed toward the hard max; Adam runs on all
  starts at once (hover, gh's path, the high-demand centroid, the best static hover point, the best
  fly-there-and-hover point, and above each user), and the best iterate by the exact objective wins.

:func:`latency_bound` is a per-episode lower bound on the evaluated latency of any trajectory and any
feasible ``(r, P)``: every user served, in every slot, with the best mean gain of any position the UAV can
have reached by then (directly above at ``h_min`` once it can be there), with that episode's own fading
draws and full power.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections.abc import Iterator
from typing import ClassVar

import numpy as np
import torch

from laenet.arpo import ResourceProblem, SlotRates, arpo, least_power, minimise_deadline_objective
from laenet.association import session_association
from laenet.channel import ChannelParams, average_gain, ergodic_rate, los_probability
from laenet.env.core import Allocator, BatchedUAVEnv, ResourceMode
from laenet.errors import LaenetError
from laenet.evaluate import evaluate_policy
from laenet.fading import episode_fading
from laenet.policies import Policy
from laenet.resources import PathAllocator, allocate_on_path, gh_path, path_rates
from laenet.scenario import Scenario, User, random_layout, users_to_arrays

DTYPE = torch.float64
INIT_SPEED_FRACTION = 0.99  # starts are squashed from at most this fraction of full speed (tanh stays responsive)
HORIZONTAL_EPS_M2 = 1e-9  # smooths |q - w_n| directly above a user so that gradients exist there
STATIC_GRID = (41, 41, 6)  # x, y, z points of the hover-point searches; the fly-and-hover one scores whole
TRAVEL_GRID = (21, 21, 3)  # paths (costly with Rician quadrature) and only seeds the optimiser
GAIN_CELLS = 64  # altitude cells of the lower bound's gain envelope
BOUND_ROUNDING = 1e-12  # relative: a plan that attains the bound (full speed at the bottleneck user) stays above it


@dataclasses.dataclass(frozen=True)
class PlanProblem:
    """One batch to plan: ARPO's ``(r, P)`` at the start pose and the scenario's motion limits (tensors)."""

    users: torch.Tensor  # (N, 3)
    power_w: torch.Tensor  # (N,)
    bandwidth_hz: torch.Tensor  # (N,)
    payload_bits: torch.Tensor  # (N,) D_n(r_n)
    gamma_s: torch.Tensor  # (N,) T_proc(r_n) + T_down_n
    start: torch.Tensor  # (3,)
    lo: torch.Tensor  # (3,) area and altitude minima
    hi: torch.Tensor  # (3,)
    step_xy: float  # alpha V_xy^max
    step_z: float  # alpha V_z^max
    slot_s: float
    horizon: int
    channel: ChannelParams
    high_demand: torch.Tensor  # (N,) bool: payload at least half the largest
    resolution_index: torch.Tensor  # (N,) int

    def with_power(self, power_w: np.ndarray) -> PlanProblem:
        """The same problem for other powers (path-aware ARPO keeps the start's smallest feasible resolutions)."""
        return dataclasses.replace(self, power_w=torch.as_tensor(np.asarray(power_w), dtype=DTYPE))

    @classmethod
    def from_scenario(cls, scenario: Scenario, users: tuple[User, ...], start: np.ndarray) -> PlanProblem:
        problem = ResourceProblem.from_scenario(scenario, users=users, pose=start)
        alloc = arpo(problem, scenario.objective.zeta)
        payload = problem.payload(alloc.resolution_index)

        def t(x: object) -> torch.Tensor:
            return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=DTYPE)

        return cls(
            users=t(users_to_arrays(users).position),
            power_w=t(alloc.power_w),
            bandwidth_hz=t(problem.bandwidth_hz),
            payload_bits=t(payload),
            gamma_s=t(problem.gamma(alloc.resolution_index)),
            start=t(start),
            lo=t([scenario.area.x[0], scenario.area.y[0], scenario.uav.altitude[0]]),
            hi=t([scenario.area.x[1], scenario.area.y[1], scenario.uav.altitude[1]]),
            step_xy=scenario.slot_s * scenario.uav.max_speed_xy,
            step_z=scenario.slot_s * scenario.uav.max_speed_z,
            slot_s=scenario.slot_s,
            horizon=scenario.horizon_slots,
            channel=ChannelParams.from_config(scenario.channel),
            high_demand=torch.as_tensor(payload >= 0.5 * payload.max()),
            resolution_index=torch.as_tensor(alloc.resolution_index),
        )


# ------------------------------------------------------------------------------ plan -> positions -> latency
def squash(w: torch.Tensor) -> torch.Tensor:
    """Unconstrained ``(..., 3)`` to actions: xy radius through tanh onto the unit disc, z through tanh."""
    radius = torch.sqrt(w[..., 0] ** 2 + w[..., 1] ** 2 + 1e-12)
    a_xy = w[..., :2] * (torch.tanh(radius) / radius)[..., None]
    return torch.cat([a_xy, torch.tanh(w[..., 2:])], dim=-1)


def unsquash(actions: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`squash`, with speeds capped at ``INIT_SPEED_FRACTION`` so that tanh is not flat."""
    norm = actions[..., :2].norm(dim=-1, keepdim=True)
    radius = torch.atanh(norm.clamp(max=INIT_SPEED_FRACTION))
    w_xy = torch.where(norm > 0, actions[..., :2] / norm.clamp_min(1e-300) * radius, torch.zeros_like(norm))
    w_z = torch.atanh(actions[..., 2:].clamp(-INIT_SPEED_FRACTION, INIT_SPEED_FRACTION))
    return torch.cat([w_xy, w_z], dim=-1)


def rollout(actions: torch.Tensor, problem: PlanProblem) -> torch.Tensor:
    """Positions ``(S, T+1, 3)`` of action sequences ``(S, T, 3)``, by :meth:`BatchedUAVEnv.step`'s own
    arithmetic (actions clipped, xy scaled onto the disc, move, then clip to the area and altitudes)."""
    a = actions.clamp(-1.0, 1.0)
    a_xy = a[..., :2] / a[..., :2].norm(dim=-1, keepdim=True).clamp_min(1.0)
    move = torch.cat([a_xy * problem.step_xy, a[..., 2:] * problem.step_z], dim=-1)
    pos = problem.start.expand(actions.shape[0], 3)
    positions = [pos]
    for t in range(actions.shape[1]):
        pos = torch.clamp(pos + move[:, t], problem.lo, problem.hi)
        positions.append(pos)
    return torch.stack(positions, dim=1)


def mean_gain(positions: torch.Tensor, problem: PlanProblem) -> torch.Tensor:
    """``beta_bar`` ``(..., N)`` of positions ``(..., 3)`` (eq. 3 with a smoothed horizontal distance)."""
    diff = positions[..., None, :] - problem.users
    horizontal = torch.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2 + HORIZONTAL_EPS_M2)
    distance = torch.sqrt(horizontal**2 + diff[..., 2] ** 2)
    return average_gain(distance, torch.rad2deg(torch.atan2(diff[..., 2], horizontal)), problem.channel)


def user_latency(positions: torch.Tensor, problem: PlanProblem) -> tuple[torch.Tensor, torch.Tensor]:
    """Each user's ``T_total`` ``(S, N)`` along positions ``(S, T+1, 3)`` with ergodic per-slot rates, and
    the slot ``k`` ``(S, N)`` in which the upload completes (``T`` when unfinished at the horizon).

    ``C[t]`` are the ergodic bits sent before slot t; with k the first slot where ``C[k+1] >= D``,
    ``T_up = alpha k + (D - C[k]) / R[k]`` (eq. 11); k = T uses the ergodic rate at the final position
    (docs/model.md#23-uplink-iii-c-uplink-transmission-time), so ``rates[:, T]`` serves both cases.
    """
    rates = ergodic_rate(problem.power_w, mean_gain(positions, problem), problem.bandwidth_hz, problem.channel)
    sent = torch.cumsum(problem.slot_s * rates[:, :-1], dim=1)
    before = torch.cat([torch.zeros_like(sent[:, :1]), sent], dim=1)  # (S, T+1, N)
    k = (sent < problem.payload_bits).sum(dim=1)
    bits_before = before.gather(1, k[:, None]).squeeze(1)
    rate_k = rates.gather(1, k[:, None]).squeeze(1)
    uplink = problem.slot_s * k + (problem.payload_bits - bits_before) / rate_k
    return uplink + problem.gamma_s, k


def worst_latency(actions: torch.Tensor, problem: PlanProblem) -> torch.Tensor:
    """The exact (hard max) planning objective ``max_n T_total_n`` of action sequences ``(S, T, 3)``."""
    return user_latency(rollout(actions, problem), problem)[0].max(dim=-1).values


# ------------------------------------------------------------------------------------------------ starts
def straight_paths(problem: PlanProblem, targets: torch.Tensor) -> torch.Tensor:
    """Actions ``(G, T, 3)`` flying at full speed straight to each target ``(G, 3)`` (xy and z independently,
    the last move stopping on the target, as gh does) and hovering there."""
    slots = torch.arange(problem.horizon + 1, dtype=DTYPE)
    offset = targets - problem.start
    dist_xy = offset[:, :2].norm(dim=-1, keepdim=True)
    heading = offset[:, :2] / dist_xy.clamp_min(1e-300)
    along = torch.minimum(slots * problem.step_xy, dist_xy)  # (G, T+1)
    climb = torch.minimum(slots * problem.step_z, offset[:, 2:].abs()) * torch.sign(offset[:, 2:])
    positions = torch.cat(
        [problem.start[:2] + along[..., None] * heading[:, None, :], problem.start[2] + climb[..., None]], dim=-1
    )
    moves = positions.diff(dim=1)
    a_xy = moves[..., :2] / problem.step_xy
    a_xy = a_xy / a_xy.norm(dim=-1, keepdim=True).clamp_min(1.0)
    return torch.cat([a_xy, (moves[..., 2:] / problem.step_z).clamp(-1.0, 1.0)], dim=-1)


def _grid(problem: PlanProblem, sizes: tuple[int, int, int]) -> torch.Tensor:
    """Candidate hover points ``(G, 3)``: a regular grid over the area and the altitude range."""
    axes = [
        torch.linspace(float(problem.lo[i]), float(problem.hi[i]), size, dtype=DTYPE) for i, size in enumerate(sizes)
    ]
    return torch.cartesian_prod(*axes)


def static_hover_point(problem: PlanProblem) -> torch.Tensor:
    """The grid point with the least worst static latency ``max_n D_n / R_bar_n + Gamma_n``."""
    grid = _grid(problem, STATIC_GRID)
    rates = ergodic_rate(problem.power_w, mean_gain(grid, problem), problem.bandwidth_hz, problem.channel)
    return grid[(problem.payload_bits / rates + problem.gamma_s).max(dim=-1).values.argmin()]


def fly_and_hover_point(problem: PlanProblem) -> torch.Tensor:
    """The grid point whose fly-there-at-full-speed-and-hover path has the least worst latency."""
    grid = _grid(problem, TRAVEL_GRID)
    return grid[worst_latency(straight_paths(problem, grid), problem).argmin()]


def start_targets(problem: PlanProblem) -> dict[str, torch.Tensor]:
    """Named targets of the straight-path starts (all but the fly-and-hover point, which needs a horizon)."""
    h_min = problem.lo[2:]
    users_xy = problem.users[:, :2]
    return {
        "hover": problem.start,
        "gh": torch.cat([users_xy.mean(dim=0), h_min]),
        "high-demand centroid": torch.cat([users_xy[problem.high_demand].mean(dim=0), h_min]),
        "best static hover point": static_hover_point(problem),
        **{f"above user {n}": torch.cat([users_xy[n], h_min]) for n in range(users_xy.shape[0])},
    }


def planning_horizon(problem: PlanProblem, latency_s: float) -> int:
    """Slots that can matter to a plan no worse than ``latency_s``: every upload of such a plan ends within
    ``latency_s - min_n Gamma_n``, and moves after the last upload's slot change nothing."""
    slots = math.ceil((latency_s - float(problem.gamma_s.min())) / problem.slot_s) + 1
    return min(problem.horizon, max(slots, 1))


# ------------------------------------------------------------------------------------------------ optimiser
@dataclasses.dataclass(frozen=True)
class OptimiserSettings:
    iterations: int = 300
    learning_rate: float = 0.1  # in the unconstrained move variables
    temperature_start_s: float = 1.0  # log-sum-exp temperature, annealed geometrically ...
    temperature_end_s: float = 0.005  # ... toward the hard max


def optimise(
    problem: PlanProblem, initial: torch.Tensor, settings: OptimiserSettings = OptimiserSettings()
) -> tuple[torch.Tensor, torch.Tensor]:
    """Adam on all starts ``(S, T, 3)`` at once; returns every start's best iterate by the exact objective
    (the starts themselves included) as ``(actions (S, T, 3), worst latency (S,))``."""
    best_actions = initial.clone()
    with torch.no_grad():
        best = worst_latency(initial, problem)
    w = unsquash(initial).requires_grad_(True)
    optimiser = torch.optim.Adam([w], lr=settings.learning_rate)
    ratio = settings.temperature_end_s / settings.temperature_start_s
    for i in range(settings.iterations):
        temperature = settings.temperature_start_s * ratio ** (i / max(settings.iterations - 1, 1))
        actions = squash(w)
        total, _ = user_latency(rollout(actions, problem), problem)
        with torch.no_grad():
            exact = total.max(dim=-1).values
            better = exact < best
            best = torch.where(better, exact, best)
            best_actions[better] = actions[better]
        loss = (temperature * torch.logsumexp(total / temperature, dim=-1)).sum()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return best_actions, best


@dataclasses.dataclass(frozen=True)
class BatchPlan:
    """The plan of one batch: actions ``(T, 3)``, waypoints ``(T+1, 3)``, planned (ergodic) latencies."""

    actions: torch.Tensor
    positions: torch.Tensor
    planned_latency_s: float  # max_n T_total_n with ergodic rates
    user_latency_s: torch.Tensor  # (N,)
    completion_slot: int  # slot in which the last upload completes (T when unfinished)
    start_name: str  # the start the winning plan grew from
    power_w: torch.Tensor  # (N,) the powers the plan was made for
    resolution_index: torch.Tensor  # (N,)
    separation_violations: int = 0  # a fleet's plan: pairs of UAVs closer than min_separation_m, over the slots

    def planned_objective(self, zeta: float) -> float:
        """``max_n T_total_n + zeta sum_n P_n`` with ergodic rates."""
        return self.planned_latency_s + zeta * float(self.power_w.sum())

    @property
    def end_position(self) -> torch.Tensor:
        """Where the UAV is when the planned episode ends (after the move of the last upload's slot)."""
        return self.positions[min(self.completion_slot + 1, self.positions.shape[0] - 1)]


def plan_batch(
    problem: PlanProblem, settings: OptimiserSettings = OptimiserSettings(), previous: BatchPlan | None = None
) -> BatchPlan:
    """Optimise from every start, keep the best by the exact objective, hover once every upload is done.

    The optimisation runs on the first :func:`planning_horizon` slots of the best straight-path start; the
    plan hovers after them, and the tail rule of docs/model.md#23-uplink-iii-c-uplink-transmission-time at that
    shorter horizon is exactly the latency of hovering on (the ergodic rate stays constant), so nothing is lost.
    ``previous`` (a plan for other powers) is one more start, so that alternating with the resources never
    loses what it had.
    """
    targets = start_targets(problem)
    with torch.no_grad():
        latency_s = float(worst_latency(straight_paths(problem, torch.stack(list(targets.values()))), problem).min())
        if previous is not None:
            latency_s = max(latency_s, float(worst_latency(previous.actions[None], problem)[0]))
        short = dataclasses.replace(problem, horizon=planning_horizon(problem, latency_s))
        targets["best fly-and-hover point"] = fly_and_hover_point(short)
    initial = straight_paths(short, torch.stack(list(targets.values())))
    names = list(targets)
    if previous is not None:
        initial = torch.cat([initial, previous.actions[None, : short.horizon]])
        names.append(f"previous plan ({previous.start_name})")
    actions, objective = optimise(short, initial, settings)
    best = int(objective.argmin())
    chosen = torch.cat([actions[best], torch.zeros(problem.horizon - short.horizon, 3, dtype=DTYPE)])
    return plan_of_actions(problem, chosen, names[best])


def plan_of_actions(problem: PlanProblem, actions: torch.Tensor, start_name: str) -> BatchPlan:
    """The plan that flies ``actions`` ``(T, 3)`` for the problem's ``(r, P)`` and hovers once every upload
    is done (moves from the last upload's slot on change no rate of the plan)."""
    chosen = actions.clone()
    with torch.no_grad():
        total, k = user_latency(rollout(chosen[None], problem), problem)
        last = int(k.max())
        chosen[last:] = 0.0
        positions = rollout(chosen[None], problem)[0]
    return BatchPlan(
        actions=chosen,
        positions=positions,
        planned_latency_s=float(total.max()),
        user_latency_s=total[0],
        completion_slot=last,
        start_name=start_name,
        power_w=problem.power_w,
        resolution_index=problem.resolution_index,
    )


ALTERNATION_ROUNDS = 4  # at most this many re-solves of (r, P) on the planned path
ALTERNATION_RTOL = 1e-4  # stop when an alternation round gains less than this (relative)
SELECTION_EPISODES = 64  # fading draws on which powers and iterates are chosen ...
SELECTION_SEED = 1_000_000_000  # ... with seeds far from any evaluation's
POWER_GRID = 121  # log-spaced powers per user, P^max 1e-5 ... P^max, of the sampled power search
POWER_SWEEPS = 20  # at most this many coordinate sweeps over the users


@dataclasses.dataclass(frozen=True)
class SampledChannel:
    """Episode-independent fading draws for one batch's plans: ``fading`` ``(D, N, T)`` keyed as the
    evaluator's (seed ``SELECTION_SEED + d``, key ``t N + n``), with the users' fields ``(1, N)``."""

    scenario: Scenario
    fields: dict[str, np.ndarray]
    fading: np.ndarray

    @classmethod
    def draw(cls, scenario: Scenario, users: tuple[User, ...]) -> SampledChannel:
        fields = {k: v[None] for k, v in vars(users_to_arrays(users)).items()}
        n, horizon = len(users), scenario.horizon_slots
        index = torch.arange(horizon)[None, :] * n + torch.arange(n)[:, None]
        seeds = SELECTION_SEED + torch.arange(SELECTION_EPISODES)[:, None, None]
        fading = episode_fading(seeds, index[None], ChannelParams.from_config(scenario.channel)).numpy()
        return cls(scenario=scenario, fields=fields, fading=fading)

    def user_times(self, plan: BatchPlan, power_w: np.ndarray) -> np.ndarray:
        """Each user's realised ``T_total`` ``(..., D, N)`` on the plan's path for powers ``(..., 1, N)``:
        eq. 11 on the draws' instantaneous rates, the tail rule at the final position."""
        mean = path_rates(self.scenario, self.fields, plan.positions[None].numpy())
        rates = SlotRates(
            slot_gain=mean.slot_gain * self.fading,
            tail_gain=np.broadcast_to(mean.tail_gain, self.fading.shape[:2]),
            bandwidth=self.fields["bandwidth_hz"],
            channel=mean.channel,
            slot_s=mean.slot_s,
            ergodic=False,
        )
        index = plan.resolution_index.numpy()
        profile = self.scenario.profile()
        payload = 8.0 * self.fields["queries"][0] * profile.payload_bytes[index]
        gamma = profile.processing_time(self.scenario.vlm.output_tokens)[index] + self.fields["downlink_s"][0]
        return rates.uplink_time(power_w, payload) + gamma

    def objective(self, plan: BatchPlan) -> float:
        """The plan's mean objective ``max_n T_total_n + zeta sum P`` on the draws: what the evaluator
        measures on such episodes (the plan is open loop)."""
        power = plan.power_w.numpy()
        times = self.user_times(plan, power[None])
        return float(times.max(axis=-1).mean() + self.scenario.objective.zeta * power.sum())

    def best_power(self, plan: BatchPlan, candidates: list[np.ndarray]) -> np.ndarray:
        """Powers ``(N,)`` for the plan's path that minimise the sampled objective: the best of
        ``candidates``, improved by coordinate descent over a log grid of every user's power (each sweep
        never raises the objective; a user's time depends on its own power only)."""
        p_max = self.fields["max_power_w"][0]
        grid = np.concatenate([p_max * np.logspace(-5.0, 0.0, POWER_GRID)[:, None], np.stack(candidates)])
        times = self.user_times(plan, grid[:, None, :])  # (G, D, N)
        zeta = self.scenario.objective.zeta
        first = POWER_GRID + np.arange(len(candidates))
        scores = [times[c, :, np.arange(grid.shape[1])].max(axis=0).mean() + zeta * grid[c].sum() for c in first]
        choice = np.full(grid.shape[1], first[int(np.argmin(scores))])
        users = np.arange(grid.shape[1])
        for _ in range(POWER_SWEEPS):
            before = choice.copy()
            for n in users:
                others = users != n
                rest = times[choice[others], :, users[others]].max(axis=0, initial=-np.inf)  # (D,)
                value = np.maximum(times[:, :, n], rest).mean(axis=1) + zeta * grid[:, n]
                if value.min() < value[choice[n]]:
                    choice[n] = int(value.argmin())
            if np.array_equal(choice, before):
                break
        return grid[choice, users]


def plan_jointly(
    scenario: Scenario, users: tuple[User, ...], start: np.ndarray, settings: OptimiserSettings = OptimiserSettings()
) -> tuple[BatchPlan, list[float]]:
    """Block coordinate descent on trajectory and resources (``resources: path``, docs/model.md).

    The ergodic model is certainty-equivalent: powers that make every user finish at the same planned time
    lose on the realised maximum under fading (a user still uploading when the plan flies on is left
    with a far weaker channel).  So the resource block is chosen on the objective the evaluator measures, on
    ``SELECTION_EPISODES`` fading draws of the planner's own (:class:`SampledChannel`; without fading the
    draws are the mean channel): plan the trajectory for ARPO's ``(r, P)`` at the start; then, while the
    sampled objective falls by more than ``ALTERNATION_RTOL``, choose the powers for the planned path
    (:meth:`SampledChannel.best_power`, from path-aware ARPO's and the current ones) and re-plan the
    trajectory for them (the previous plan among the starts).  gh's straight path with its sampled best
    powers (path-aware ARPO's among the candidates) is one more iterate.  The iterate of least sampled
    objective is returned (the paper's resources among them), with the sampled objective of every iterate.
    """
    zeta = scenario.objective.zeta
    problem = PlanProblem.from_scenario(scenario, users, start)
    first = plan_batch(problem, settings)
    if zeta <= 0:
        return first, [first.planned_objective(zeta)]
    draws = SampledChannel.draw(scenario, users)

    def powers_for(plan: BatchPlan) -> np.ndarray:
        arpo_power = allocate_on_path(scenario, draws.fields, plan.positions[None].numpy())
        assert np.array_equal(arpo_power.resolution_index[0], problem.resolution_index.numpy())
        return draws.best_power(plan, [arpo_power.power_w[0], plan.power_w.numpy()])

    iterates = [first]
    history = [draws.objective(first)]
    current = first
    for _ in range(ALTERNATION_ROUNDS):
        power = powers_for(current)
        repowered = plan_of_actions(problem.with_power(power), current.actions, current.start_name)
        replanned = plan_batch(problem.with_power(power), settings, previous=repowered)
        scores = [draws.objective(repowered), draws.objective(replanned)]
        if scores[1] >= min(scores[0], *history) * (1.0 - ALTERNATION_RTOL):
            iterates.append(repowered)  # the trajectory block gained nothing: the powers are the path's best
            history.append(scores[0])
            break
        iterates += [repowered, replanned]
        history += scores
        current = replanned
    gh = plan_of_actions(problem, straight_paths(problem, start_targets(problem)["gh"][None])[0], "gh path")
    iterates.append(plan_of_actions(problem.with_power(powers_for(gh)), gh.actions, "gh path"))
    history.append(draws.objective(iterates[-1]))
    return iterates[int(np.argmin(history))], history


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
    """The offline plan of a fleet (docs/model.md#fleet-k-uavs-beyond-the-paper): the association and ARPO of
    the environment (every user's gain at its serving UAV's start, one deadline), each UAV planned for its own
    users by :func:`plan_batch` (the fleet's objective is the largest of theirs), then, when the plans break
    the separation rule, all K action sequences refined jointly by Adam on the log-sum-exp latency plus
    ``separation_penalty`` seconds per violation (a smooth hinge in the distance), the best iterate kept by
    latency plus the penalty.  A UAV that serves nobody hovers."""
    fleet, n = scenario.fleet, len(users)
    starts = np.asarray([uav.start for uav in fleet], dtype=np.float64)
    arrays = users_to_arrays(users)
    serving = session_association(
        scenario,
        scenario.profile(),
        arrays.queries[None],
        arrays.min_accuracy[None],
        arrays.position[None],
        starts[None],
        np.zeros(1, dtype=np.int64),
    )[0]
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
    """The offline plan as a :class:`laenet.policies.Policy`: ARPO's ``(r, P)`` and an open-loop trajectory.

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


# ------------------------------------------------------------------------------------------------ lower bound
def reachable_gain_bound(
    channel: ChannelParams,
    users: np.ndarray,
    start: np.ndarray,
    elapsed_s: np.ndarray,
    max_speed_xy: float,
    max_speed_z: float,
    altitude: tuple[float, float],
    cells: int = GAIN_CELLS,
) -> np.ndarray:
    """An upper bound on ``beta_bar_n`` over every UAV position reachable from ``start`` within ``elapsed_s``.

    Users ``(..., N, 3)``, ``elapsed_s`` broadcasting against ``(..., N, S)`` (``inf``: anywhere in the
    altitude range); returns ``(..., N, S)``.  The UAV is at least ``rho_min = max(0, rho_0 - V_xy t)``
    away horizontally, at an altitude in ``[max(h_min, z_0 - V_z t), min(h_max, z_0 + V_z t)]``; the
    altitude range is cut into ``cells`` intervals ``[z_a, z_b]``, and on each the elevation is at most
    ``theta(z_b, rho_min)`` and the distance at least ``d(z_a, rho_min)``.  ``beta_bar`` is linear in
    ``P_LoS`` and both gains decrease with distance, so ``max(beta_NLoS(d_lo), P_hi beta_LoS(d_lo) +
    (1 - P_hi) beta_NLoS(d_lo))`` bounds the cell.
    """
    height = users[..., 2:]
    if np.any(height >= altitude[0]):
        raise LaenetError("lower bound: every user must lie below the lowest UAV altitude h_min")
    rho = np.maximum(
        np.linalg.norm(users[..., :2] - start[..., None, :2], axis=-1, keepdims=True) - max_speed_xy * elapsed_s, 0.0
    )
    z_lo = np.maximum(altitude[0], start[..., None, 2:] - max_speed_z * elapsed_s)
    z_hi = np.minimum(altitude[1], start[..., None, 2:] + max_speed_z * elapsed_s)
    edges = z_lo[..., None] + (z_hi - z_lo)[..., None] * np.linspace(0.0, 1.0, cells + 1)
    rho, height = rho[..., None], height[..., None]
    d_lo = np.sqrt(rho**2 + (edges[..., :-1] - height) ** 2)
    p_hi = los_probability(np.degrees(np.arctan2(edges[..., 1:] - height, rho)), channel.los_a, channel.los_b)
    los = channel.beta0 * d_lo ** (-channel.exp_los) * channel.excess_los
    nlos = channel.beta0 * d_lo ** (-channel.exp_nlos) * channel.excess_nlos
    return np.maximum(nlos, p_hi * los + (1.0 - p_hi) * nlos).max(axis=-1)


def fleet_gain_bound(
    scenario: Scenario,
    channel: ChannelParams,
    fields: dict[str, np.ndarray],
    elapsed_s: np.ndarray,
    sample_seeds: np.ndarray,
    batch: np.ndarray,
) -> np.ndarray:
    """:func:`reachable_gain_bound` ``(K, N, T+1)`` of every sample's users, each from the UAV that serves it.

    One UAV: from the scenario start.  A fleet (docs/model.md#fleet-k-uavs-beyond-the-paper): a first batch's
    users are associated at the fleet's starts as the environment does, and each user's envelope is its serving
    UAV's (that UAV's start, speeds and altitudes); a later batch's association depends on where the method's
    UAVs ended, so its users get the largest envelope of any UAV (from anywhere, as for one UAV)."""
    fleet = scenario.fleet
    envelopes = np.stack(
        [
            reachable_gain_bound(
                channel,
                fields["position"],
                np.asarray(uav.start, dtype=np.float64),
                elapsed_s,
                uav.max_speed_xy,
                uav.max_speed_z,
                uav.altitude,
            )
            for uav in fleet
        ]
    )  # (UAVs, K, N, T+1)
    if len(fleet) == 1:
        return envelopes[0]
    starts = np.broadcast_to(
        np.asarray([uav.start for uav in fleet], dtype=np.float64), (len(sample_seeds), len(fleet), 3)
    )
    serving = session_association(
        scenario,
        scenario.profile(),
        fields["queries"],
        fields["min_accuracy"],
        fields["position"],
        starts,
        np.asarray(sample_seeds),
    )
    own = np.take_along_axis(envelopes, serving[None, ..., None], axis=0)[0]
    return np.where((batch == 0)[:, None, None], own, envelopes.max(axis=0))


def evaluation_samples(scenario: Scenario, episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Episode seed and batch index of every sample of :func:`laenet.evaluate.evaluate_policy`, in its
    order: run i's batch b is env i's (b+1)-th episode, whose seed is ``seed + i + b * episodes``."""
    num_batches = max(len(scenario.fixed_user_sets), 1)
    run, batch = np.divmod(np.arange(episodes * num_batches), num_batches)
    return seed + run + batch * episodes, batch


@dataclasses.dataclass(frozen=True)
class BoundChannel:
    """The envelope of every evaluation sample: user fields ``(K, N)`` and :class:`SlotRates` on the best
    reachable mean gains times the sample's own fading draws (docs/model.md)."""

    fields: dict[str, np.ndarray]
    rates: SlotRates


def bound_channel(scenario: Scenario, episodes: int, seed: int) -> BoundChannel:
    """The channel of :func:`latency_bound` and :func:`objective_bound` for the evaluation samples."""
    sample_seeds, batch = evaluation_samples(scenario, episodes, seed)
    if scenario.layout == "random":
        fields = random_layout(scenario, torch.as_tensor(sample_seeds))
    else:
        sets = [vars(users_to_arrays(users)) for users in scenario.fixed_user_sets]
        fields = {name: np.stack([sets[b][name] for b in batch]) for name in sets[0]}
    channel = ChannelParams.from_config(scenario.channel)
    n, horizon = fields["position"].shape[1], scenario.horizon_slots
    slots = np.arange(horizon + 1)
    elapsed = np.where(batch[:, None, None] == 0, scenario.slot_s * slots, np.inf)  # (K, 1, T+1)
    gain = fleet_gain_bound(scenario, channel, fields, elapsed, sample_seeds, batch)  # (K, N, T+1)
    index = torch.arange(horizon)[None, :] * n + torch.arange(n)[:, None]  # (N, T): slot * N + user
    seeds = torch.as_tensor(sample_seeds)[:, None, None]
    fading = episode_fading(seeds, index[None], channel).numpy()  # (K, N, T)
    return BoundChannel(
        fields=fields,
        rates=SlotRates(
            slot_gain=gain[..., :horizon] * fading,
            tail_gain=gain[..., horizon],
            bandwidth=fields["bandwidth_hz"],
            channel=channel,
            slot_s=scenario.slot_s,
            ergodic=False,
        ),
    )


def _resolution_tables(scenario: Scenario, fields: dict[str, np.ndarray]) -> list[tuple[np.ndarray, ...]]:
    """Per resolution not dominated by a no less accurate one with no larger payload and processing time:
    ``(payload (K, N), Gamma (K, N), feasible (K, N))``; the bound's minimum over resolutions needs no other."""
    profile = scenario.profile()
    processing = profile.processing_time(scenario.vlm.output_tokens)
    feasible = profile.feasible(fields["min_accuracy"])
    acc, size = profile.accuracy, profile.payload_bytes
    tables = []
    for j in range(profile.num_resolutions):
        dominated = np.any(
            (acc >= acc[j])
            & (size <= size[j])
            & (processing <= processing[j])
            & ((acc > acc[j]) | (size < size[j]) | (processing < processing[j]))
        )
        if not dominated:
            tables.append((8.0 * fields["queries"] * size[j], processing[j] + fields["downlink_s"], feasible[..., j]))
    return tables


def latency_bound(scenario: Scenario, episodes: int, seed: int = 0) -> np.ndarray:
    """Per evaluation sample, a latency no trajectory and no feasible ``(r, P)`` can beat (docs/model.md).

    In slot t user n's rate is at most ``B log2(1 + P^max G_n[t] g_n[t] / sigma^2)``: ``G_n[t]`` bounds the
    mean gain over the positions reachable by slot t (:func:`reachable_gain_bound`; from the scenario start,
    and from anywhere for later batches, whose start depends on the method) and ``g_n[t]`` is the episode's
    own fading draw, keyed by (episode seed, ``t N + n``) whatever the trajectory.  More rate in every slot
    never completes an upload later, so eq. 11 on these rates
    (docs/model.md#23-uplink-iii-c-uplink-transmission-time's tail with ``G_n[T]``), minimised
    over the feasible resolutions, bounds ``T_total_n``, and its max over users bounds the episode latency.
    """
    env = bound_channel(scenario, episodes, seed)
    p_max = env.fields["max_power_w"]
    best = np.full(p_max.shape, np.inf)
    for payload, gamma, feasible in _resolution_tables(scenario, env.fields):
        best = np.where(feasible, np.minimum(best, env.rates.uplink_time(p_max, payload) + gamma), best)
    return best.max(axis=1) * (1.0 - BOUND_ROUNDING)


def objective_bound(scenario: Scenario, episodes: int, seed: int = 0) -> np.ndarray:
    """Per evaluation sample, an objective ``latency + zeta sum_n P_n`` no trajectory and no feasible
    ``(r, P)`` can beat: ``min_tau [tau + zeta sum_n P_n^LB(tau)]`` (docs/model.md "Objective bound").

    ``P_n^LB(tau)`` is the least power with which user n could finish by tau on :func:`bound_channel`'s
    envelope (the least over its feasible resolutions): a method with latency L and powers P has
    ``T_n(P_n) <= L`` on rates no higher than the envelope's, so ``P_n >= P_n^LB(L)``.  The minimum over tau
    is the certified lower end of :func:`laenet.arpo.minimise_deadline_objective`.  ``zeta = 0`` gives
    :func:`latency_bound`.
    """
    zeta = scenario.objective.zeta
    latency = latency_bound(scenario, episodes, seed)
    if zeta <= 0:
        return latency
    env = bound_channel(scenario, episodes, seed)
    p_max = env.fields["max_power_w"]
    tables = _resolution_tables(scenario, env.fields)
    tau_min = latency / (1.0 - BOUND_ROUNDING)

    def power_of(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lo = hi = np.full((*tau.shape, p_max.shape[-1]), np.inf)
        for payload, gamma, feasible in tables:
            lo_j, hi_j = least_power(env.rates, payload, tau[..., None] - gamma, p_max)
            lo, hi = np.where(feasible, np.minimum(lo, lo_j), lo), np.where(feasible, np.minimum(hi, hi_j), hi)
        return lo, hi

    search = minimise_deadline_objective(power_of, tau_min, tau_min * (1.0 + 1e-9) + zeta * p_max.sum(axis=-1), zeta)
    return search.bound * (1.0 - BOUND_ROUNDING)


# ------------------------------------------------------------------------------------------------ reporting
def gap_to_offline(method_latency_s: float, offline_latency_s: float) -> float:
    """How much longer a method's mean latency is than the offline plan's, as a fraction (0.1 = 10 % longer;
    negative when the method beats the open-loop plan, which closed-loop policies may)."""
    return method_latency_s / offline_latency_s - 1.0


def gap_to_bound(method_latency_s: float, bound_s: float) -> float:
    """How much longer a method's mean latency is than the lower bound, as a fraction (never negative)."""
    return method_latency_s / bound_s - 1.0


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
        policy.allocator = allocator
        scores[name] = float(
            evaluate_policy(scenario, policy, episodes=SELECTION_EPISODES, seed=SELECTION_SEED).objective.mean()
        )
    policy.allocator = candidates[min(scores, key=scores.__getitem__)]
    return scores
