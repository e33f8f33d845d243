"""The offline near-optimal trajectory of one UAV (docs/beyond-the-paper.md "Offline planner and lower bound").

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

``resources: path`` alternates the plan with path-aware ARPO on it (:func:`plan_jointly`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from laenet.model.channel import ChannelParams, average_gain, ergodic_rate
from laenet.model.fading import episode_fading
from laenet.model.scenario import Scenario, User, users_to_arrays
from laenet.optim.arpo import ResourceProblem, arpo
from laenet.optim.arpo_path import SlotRates
from laenet.optim.resources import allocate_on_path, path_rates

DTYPE = torch.float64
INIT_SPEED_FRACTION = 0.99  # starts are squashed from at most this fraction of full speed (tanh stays responsive)
HORIZONTAL_EPS_M2 = 1e-9  # smooths |q - w_n| directly above a user so that gradients exist there
STATIC_GRID = (41, 41, 6)  # x, y, z points of the hover-point searches; the fly-and-hover one scores whole
TRAVEL_GRID = (21, 21, 3)  # paths (costly with Rician quadrature) and only seeds the optimiser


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
    """``beta_bar`` ``(..., N)`` of positions ``(..., 3)`` (eqs. 3-5 with a smoothed horizontal distance)."""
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
    """Block coordinate descent on trajectory and resources (``resources: path``, docs/beyond-the-paper.md).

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
