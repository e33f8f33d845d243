"""The trajectory MDP of §V-C as a batched environment: E independent episodes stepped at once as tensors.

Slot order (SPEC §7): observe (UAV position, fading of slot t) -> act -> users transmit at the slot-t
position with the fixed ``(r_n, P_n)`` -> UAV moves.  An episode terminates when every user has uploaded
and is truncated at the horizon; finished episodes are reset automatically and reported in
:class:`EpisodeResults`.  All randomness (fading, random layouts, random-policy resources) comes from the
counter-based :mod:`laenet.streams`, keyed by each episode's seed, so episode ``i`` is the same whatever E,
the device or the method (common random numbers).

The channel, latency and reward maths are those of :mod:`laenet.channel`, :mod:`laenet.latency` and
:mod:`laenet.rewards`; nothing is re-implemented here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from laenet import streams
from laenet.arpo import arpo_batch
from laenet.channel import ChannelParams, average_gain, ergodic_rate, fading_from_uniforms, gain_at, geometry, rate
from laenet.latency import slot_transmission, total_latency, unfinished_uplink_time
from laenet.rewards import RewardContext, RewardFn, split_reward
from laenet.scenario import HIGH_DEMAND, LOW_DEMAND, Scenario, User, users_to_arrays

ResourceMode = Literal["arpo", "random"]
FEATURES_PER_USER = 7


@dataclass(frozen=True)
class EpisodeResults:
    """Results of the episodes that ended in one step (k of them); tensors on the env's device."""

    env_index: torch.Tensor  # (k,)
    seed: torch.Tensor  # (k,) episode seed
    batch_index: torch.Tensor  # (k,) which user batch was served (0 for single layouts)
    latency_s: torch.Tensor  # (k,) max_n T_total_n
    uplink_s: torch.Tensor  # (k, N) T_up
    total_s: torch.Tensor  # (k, N) T_total
    finished: torch.Tensor  # (k, N) bool, upload done within the horizon
    unfinished: torch.Tensor  # (k,) number of users not done by the horizon
    sum_power_w: torch.Tensor  # (k,)
    objective: torch.Tensor  # (k,) latency + zeta * sum P
    resolution_index: torch.Tensor  # (k, N)
    power_w: torch.Tensor  # (k, N)
    users: torch.Tensor  # (k, N, 3)
    length: torch.Tensor  # (k,) slots played
    trajectory: list[torch.Tensor] | None  # k tensors (length + 1, 3) when recording

    def __len__(self) -> int:
        return int(self.env_index.shape[0])


@dataclass(frozen=True)
class StepOutput:
    obs: torch.Tensor  # (E, obs_dim) float32, after automatic resets
    reward: torch.Tensor  # (E,)
    components: dict[str, torch.Tensor]
    terminated: torch.Tensor  # (E,) bool
    truncated: torch.Tensor  # (E,) bool
    final_obs: torch.Tensor  # (E, obs_dim): the last observation of episodes that ended (else = obs)
    ctx: RewardContext
    episodes: EpisodeResults | None


class BatchedUAVEnv:
    """E parallel episodes of one scenario.

    ``resources="arpo"`` fixes ``(r, P)`` per episode by ARPO at the start pose (every method but RP);
    ``"random"`` draws them as the Random Policy does (SPEC §9).  ``reward_fn`` is any reward of
    :mod:`laenet.rewards`; without one the reward is zero.  ``record_trajectory`` keeps every position.
    """

    def __init__(self, scenario: Scenario, num_envs: int, *, seed: int = 0, device: str | torch.device = "cpu",
                 resources: ResourceMode = "arpo", reward_fn: RewardFn | None = None,
                 record_trajectory: bool = False, dtype: torch.dtype = torch.float64) -> None:
        if num_envs < 1:
            raise ValueError("num_envs must be >= 1")
        self.scenario = scenario
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.dtype = dtype
        self.resources: ResourceMode = resources
        self.reward_fn = reward_fn
        self.record_trajectory = record_trajectory
        self.channel = ChannelParams.from_config(scenario.channel)
        self.profile = scenario.profile()
        self.num_users = scenario.num_users_per_episode
        self.horizon = scenario.horizon_slots
        self.slot_s = scenario.slot_s
        self.zeta = scenario.objective.zeta
        self.obs_dim = FEATURES_PER_USER * self.num_users + 1
        self.act_dim = 3
        self._processing = self.profile.processing_time(scenario.vlm.output_tokens)
        self._gain_ref_db = self.channel.reference_gain_db()
        lo = [scenario.area.x[0], scenario.area.y[0], scenario.uav.altitude[0]]
        hi = [scenario.area.x[1], scenario.area.y[1], scenario.uav.altitude[1]]
        self._lo = self._tensor(lo)
        self._hi = self._tensor(hi)
        self._start = self._tensor(scenario.uav.start)
        self._step_max = self._tensor([scenario.slot_s * scenario.uav.max_speed_xy,
                                       scenario.slot_s * scenario.uav.max_speed_z])
        self._user_sets = [users_to_arrays(users) for users in scenario.fixed_user_sets]
        self._stacked_users = {k: np.stack([vars(u)[k] for u in self._user_sets]) for k in vars(self._user_sets[0])} \
            if self._user_sets else {}
        self._base_seed = seed
        self._cached = self._fixed_resources()
        self.reset(seed=seed)

    # ----------------------------------------------------------------------------------------- helpers
    def _tensor(self, value: object, dtype: torch.dtype | None = None) -> torch.Tensor:
        return torch.as_tensor(np.asarray(value), dtype=dtype or self.dtype, device=self.device)

    def _fixed_resources(self) -> dict[str, np.ndarray] | None:
        """ARPO once for a single fixed layout served from the fixed start (the common case)."""
        if self.scenario.layout != "fixed" or len(self._user_sets) != 1 or self.resources != "arpo":
            return None
        users = self._user_sets[0]
        return self._allocate({k: v[None] for k, v in vars(users).items()}, np.asarray([self.scenario.uav.start]),
                              seeds=np.zeros(1, dtype=np.int64))

    def _allocate(self, users: dict[str, np.ndarray], start: np.ndarray, seeds: np.ndarray) -> dict[str, np.ndarray]:
        """``(r, P)`` for k episodes: user fields ``(k, N)``, positions ``(k, N, 3)``, start ``(k, 3)``."""
        payload = 8.0 * users["queries"][..., None] * self.profile.payload_bytes
        feasible = self.profile.accuracy >= users["min_accuracy"][..., None] - 1e-12
        if self.resources == "arpo":
            gain = gain_at(start[:, None, :], users["position"], self.channel)
            alloc = arpo_batch(payload, self._processing, feasible, users["bandwidth_hz"], users["max_power_w"],
                               users["downlink_s"], gain, self.channel.sigma2, self.zeta)
            resolution, power = alloc.resolution_index, alloc.power_w
        else:
            seed_t = torch.as_tensor(seeds)[:, None]
            index = torch.arange(self.num_users)[None, :]
            u_res = streams.uniform(seed_t, streams.RESOURCES, 2 * index).numpy()
            u_pow = streams.uniform(seed_t, streams.RESOURCES, 2 * index + 1).numpy()
            count = feasible.sum(-1)
            pick = np.minimum((u_res * count).astype(np.int64), count - 1)
            order = np.cumsum(feasible, axis=-1) - 1
            resolution = np.argmax(feasible & (order == pick[..., None]), axis=-1)
            power = users["max_power_w"] * (1.0 - u_pow)  # uniform in (0, P^max]
        return {
            "resolution": resolution,
            "power": power,
            "payload": np.take_along_axis(payload, resolution[..., None], axis=-1)[..., 0],
            "processing": self._processing[resolution],
        }

    def _draw_users(self, seeds: np.ndarray, batch: np.ndarray) -> dict[str, np.ndarray]:
        """User fields for k new episodes: the fixed layout, batch ``batch``, or a random layout."""
        if self.scenario.layout == "random":
            return random_layout(self.scenario, torch.as_tensor(seeds))
        return {k: v[batch] for k, v in self._stacked_users.items()}

    # ------------------------------------------------------------------------------------------- reset
    def reset(self, seed: int | None = None) -> torch.Tensor:
        """Start E new episodes; episode i of env i gets seed ``seed + i`` (default: the constructor's seed)."""
        if seed is not None:
            self._base_seed = seed
        e, n = self.num_envs, self.num_users
        self.seed = torch.zeros(e, dtype=torch.int64, device=self.device)
        self.batch = torch.zeros(e, dtype=torch.int64, device=self.device)
        self.pos = self._start.expand(e, 3).clone()
        self.t = torch.zeros(e, dtype=torch.int64, device=self.device)
        self.users = torch.zeros(e, n, 3, dtype=self.dtype, device=self.device)
        for name in ("payload", "backlog", "elapsed", "power", "max_power", "bandwidth", "processing",
                     "downlink"):
            setattr(self, name, torch.zeros(e, n, dtype=self.dtype, device=self.device))
        self.resolution = torch.zeros(e, n, dtype=torch.int64, device=self.device)
        self.trajectory = torch.zeros(e, self.horizon + 1, 3, dtype=self.dtype, device=self.device) \
            if self.record_trajectory else None
        self._reset_envs(torch.arange(e, device=self.device), start=None, first=True)
        self._refresh_channel()
        return self._observe()

    def _reset_envs(self, index: torch.Tensor, start: torch.Tensor | None, first: bool = False) -> None:
        """Begin new episodes in the envs ``index``, from ``start`` (k, 3) or the scenario start.

        Env e plays the episodes with seeds ``seed + e``, ``seed + e + E``, ``seed + e + 2E``, ... whatever
        the order in which its episodes end, so every method sees the same episodes.
        """
        k = int(index.shape[0])
        seeds = (index.cpu().numpy() + self._base_seed) if first else (self.seed[index].cpu().numpy() + self.num_envs)
        batch = self.batch[index].cpu().numpy()
        users = self._draw_users(seeds, batch)
        start_np = np.broadcast_to(np.asarray(self.scenario.uav.start), (k, 3)) if start is None \
            else start.cpu().numpy()
        res = self._cached if self._cached is not None and start is None else self._allocate(users, start_np, seeds)
        self.seed[index] = torch.as_tensor(seeds, device=self.device)
        self.pos[index] = self._start if start is None else start
        self.t[index] = 0
        self.users[index] = self._tensor(users["position"])
        self.max_power[index] = self._tensor(users["max_power_w"])
        self.bandwidth[index] = self._tensor(users["bandwidth_hz"])
        self.downlink[index] = self._tensor(users["downlink_s"])
        self.resolution[index] = self._tensor(res["resolution"], torch.int64)
        self.power[index] = self._tensor(res["power"])
        self.payload[index] = self._tensor(res["payload"])
        self.processing[index] = self._tensor(res["processing"])
        self.backlog[index] = self.payload[index]
        self.elapsed[index] = 0.0
        if self.trajectory is not None:
            self.trajectory[index, 0] = self.pos[index]

    # ----------------------------------------------------------------------------------------- channel
    def _refresh_channel(self, index: torch.Tensor | None = None) -> None:
        """Distance, mean gain and the fading of the current slot at the current positions (of ``index``)."""
        rows = slice(None) if index is None else index
        dist, elevation = geometry(self.pos[rows, None, :], self.users[rows])
        mean_gain = average_gain(dist, elevation, self.channel)
        slot_index = self.t[rows, None] * self.num_users + torch.arange(self.num_users, device=self.device)
        gain = mean_gain * self._fading(self.seed[rows, None], slot_index)
        if index is None:
            self.dist, self.mean_gain, self.gain = dist, mean_gain, gain
        else:
            self.dist[index], self.mean_gain[index], self.gain[index] = dist, mean_gain, gain

    def _fading(self, seed: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """Fading powers of the given (episode seed, slot * N + user) keys; only Rician needs two streams."""
        if self.channel.fading == "none":
            return torch.ones(index.shape, dtype=self.dtype, device=self.device).expand(seed.shape[0], -1)
        u1 = streams.uniform(seed, streams.FADING, index, self.dtype)
        u2 = streams.uniform(seed, streams.FADING_AUX, index, self.dtype) if self.channel.fading == "rician" else u1
        return fading_from_uniforms(u1, u2, self.channel)

    def _observe(self, index: torch.Tensor | slice = slice(None)) -> torch.Tensor:
        """SPEC §7 observation, per user then ``t / T``, float32."""
        rel = self.pos[index, None, :] - self.users[index]
        size = self.scenario.area.size
        j_max = max(self.profile.num_resolutions - 1, 1)
        features = torch.stack([
            rel[..., 0] / size,
            rel[..., 1] / size,
            rel[..., 2] / self.scenario.uav.altitude[1],
            self.resolution[index].to(self.dtype) / j_max,
            self.power[index] / self.max_power[index],
            (10.0 * torch.log10(self.gain[index].clamp_min(1e-30)) - self._gain_ref_db) / 10.0,
            self.backlog[index] / self.payload[index],
        ], dim=-1)
        flat = features.flatten(start_dim=1)
        progress = (self.t[index].to(self.dtype) / self.horizon)[:, None]
        return torch.cat([flat, progress], dim=1).to(torch.float32)

    # -------------------------------------------------------------------------------------------- step
    def step(self, action: torch.Tensor) -> StepOutput:
        """Advance every episode by one slot with actions ``(E, 3)`` in [-1, 1] (clipped)."""
        a = torch.as_tensor(action, device=self.device).to(self.dtype).clamp(-1.0, 1.0)
        a_xy = a[:, :2] / a[:, :2].norm(dim=1, keepdim=True).clamp_min(1.0)
        move = torch.cat([a_xy * self._step_max[0], a[:, 2:] * self._step_max[1]], dim=1)

        backlog_before, dist_before, uav_before = self.backlog, self.dist, self.pos
        slot_rate = rate(self.power, self.gain, self.bandwidth, self.channel.sigma2)
        bits_sent, backlog_after, used = slot_transmission(backlog_before, slot_rate, self.slot_s)
        self.elapsed = self.elapsed + used
        self.backlog = backlog_after
        self.pos = torch.minimum(torch.maximum(uav_before + move, self._lo), self._hi)
        slot = self.t
        self.t = self.t + 1
        if self.trajectory is not None:
            self.trajectory[torch.arange(self.num_envs, device=self.device), self.t] = self.pos
        self._refresh_channel()

        finished = backlog_after <= 0
        terminated = finished.all(dim=1)
        truncated = (self.t >= self.horizon) & ~terminated
        ctx = RewardContext(
            backlog_before=backlog_before, backlog_after=backlog_after, bits_sent=bits_sent, rate=slot_rate,
            payload=self.payload, finished=finished, uav_before=uav_before, uav_after=self.pos,
            users=self.users, dist_before=dist_before, dist_after=self.dist, slot=slot, slot_s=self.slot_s,
            horizon_slots=self.horizon, max_speed_xy=self.scenario.uav.max_speed_xy,
            max_speed_z=self.scenario.uav.max_speed_z)
        if self.reward_fn is None:
            reward, components = torch.zeros(self.num_envs, dtype=self.dtype, device=self.device), {}
        else:
            reward, components = split_reward(self.reward_fn(ctx), self.num_envs)

        done = terminated | truncated
        episodes = None
        obs = self._observe()
        final_obs = obs
        if bool(done.any()):
            index = done.nonzero()[:, 0]
            episodes = self._finish(index)
            final_obs = obs.clone()
            self._start_next(index)
            obs[index] = self._observe(index)
        return StepOutput(obs=obs, reward=reward, components=components, terminated=terminated,
                          truncated=truncated, final_obs=final_obs, ctx=ctx, episodes=episodes)

    def _finish(self, index: torch.Tensor) -> EpisodeResults:
        """Per-user latencies of the episodes ``index`` (eq. 16 and the unfinished rule of SPEC §5)."""
        backlog = self.backlog[index]
        finished = backlog <= 0
        ergodic = ergodic_rate(self.power[index], self.mean_gain[index], self.bandwidth[index], self.channel)
        tail = unfinished_uplink_time(backlog, ergodic, self.horizon, self.slot_s)
        uplink = torch.where(finished, self.elapsed[index], tail)
        total = total_latency(uplink, self.processing[index], self.downlink[index])
        latency = total.max(dim=1).values
        sum_power = self.power[index].sum(dim=1)
        length = self.t[index]
        trajectory = None
        if self.trajectory is not None:
            trajectory = [self.trajectory[i, : int(n) + 1].clone() for i, n in zip(index.tolist(), length.tolist())]
        return EpisodeResults(
            env_index=index, seed=self.seed[index], batch_index=self.batch[index], latency_s=latency,
            uplink_s=uplink, total_s=total, finished=finished, unfinished=(~finished).sum(dim=1),
            sum_power_w=sum_power, objective=latency + self.zeta * sum_power,
            resolution_index=self.resolution[index], power_w=self.power[index], users=self.users[index],
            length=length, trajectory=trajectory)

    def _start_next(self, index: torch.Tensor) -> None:
        """Automatic reset; with ``batches:``, the next batch is served from the last position."""
        num_batches = len(self._user_sets) if self.scenario.batches is not None else 1
        start = None
        if num_batches > 1:
            next_batch = (self.batch[index] + 1) % num_batches
            self.batch[index] = next_batch
            if bool((next_batch > 0).any()):
                start = torch.where((next_batch > 0)[:, None], self.pos[index], self._start)
        for name in _STATE_IN_CONTEXT:  # the step's RewardContext still refers to these tensors
            setattr(self, name, getattr(self, name).clone())
        self._reset_envs(index, start)
        self._refresh_channel(index)


_STATE_IN_CONTEXT = ("pos", "users", "payload", "backlog", "dist")


def random_layout(scenario: Scenario, seeds: torch.Tensor) -> dict[str, np.ndarray]:
    """Users of ``layout: random`` episodes (SPEC §2): uniform in the area, the first
    ``round(high_demand_fraction * N)`` high-demand; fields ``(k, N)``, positions ``(k, N, 3)``."""
    assert scenario.num_users is not None
    n = scenario.num_users
    index = torch.arange(n)[None, :]
    seeds = seeds.cpu()[:, None]
    ux = streams.uniform(seeds, streams.LAYOUT, 2 * index).numpy()
    uy = streams.uniform(seeds, streams.LAYOUT, 2 * index + 1).numpy()
    (x0, x1), (y0, y1) = scenario.area.x, scenario.area.y
    position = np.stack([x0 + (x1 - x0) * ux, y0 + (y1 - y0) * uy, np.zeros_like(ux)], axis=-1)
    defaults = scenario.user_defaults or User(position=(0.0, 0.0, 0.0))
    n_high = int(round(scenario.high_demand_fraction * n))
    high = np.arange(n) < n_high
    k = position.shape[0]
    full = {name: np.full((k, n), float(getattr(defaults, name)))
            for name in ("bandwidth_hz", "max_power_w", "downlink_s")}
    full["queries"] = np.broadcast_to(np.where(high, HIGH_DEMAND["queries"], LOW_DEMAND["queries"]), (k, n)) * 1.0
    full["min_accuracy"] = np.broadcast_to(
        np.where(high, HIGH_DEMAND["min_accuracy"], LOW_DEMAND["min_accuracy"]), (k, n)) * 1.0
    full["position"] = position
    return full
