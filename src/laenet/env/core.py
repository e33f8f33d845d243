"""The trajectory MDP of §V-C as a batched environment: E independent episodes stepped at once as tensors.

Slot order (docs/mdp.md#trajectory-mdp-and-environment): observe (UAV position, fading of slot t) -> act -> users
transmit at the slot-t
position with the fixed ``(r_n, P_n)`` -> UAV moves.  An episode terminates when every user has uploaded
and is truncated at the horizon; finished episodes are reset automatically and reported in
:class:`EpisodeResults`.  All randomness (fading, random layouts, random-policy resources) comes from the
counter-based :mod:`laenet.model.streams`, keyed by each episode's seed, so episode ``i`` is the same whatever E,
the device or the method (common random numbers).

A fleet of K UAVs (docs/fleets.md#fleet-k-uavs-beyond-the-paper) is the same environment with a UAV axis:
joint actions ``(E, K, 3)``, each user served by the UAV :mod:`laenet.optim.association` assigns it, one observation
per UAV ``(E, K, obs_dim)`` and a global state ``(E, state_dim)`` for a centralised critic.  With K = 1 every
shape and number is the single-UAV one (observations ``(E, 7N + 1)``, actions ``(E, 3)``).

The channel, latency and reward maths are those of :mod:`laenet.model.channel`, :mod:`laenet.model.latency` and
:mod:`laenet.model.rewards`; nothing is re-implemented here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal, TypeVar, overload

import numpy as np
import torch

from laenet.env.observation import ObservationLayout
from laenet.env.state import STATE_FORMAT, EnvState, EpisodeParameters, EpisodeResults, StepOutput
from laenet.model import streams
from laenet.model.channel import ChannelParams, average_gain, ergodic_rate, gain_at, offset_geometry, rate
from laenet.model.fading import fading_keys, slot_fading
from laenet.model.latency import slot_transmission, total_latency, unfinished_uplink_time
from laenet.model.rewards import RewardContext, RewardFn, split_reward
from laenet.model.scenario import Scenario, random_layout, users_to_arrays
from laenet.optim.arpo import arpo_batch
from laenet.optim.association import session_association

ResourceMode = Literal["arpo", "random"]
# (users (k, N) fields, start (k, 3), seeds (k,), batch (k,)) -> (resolution (k, N), power (k, N)): resources
# chosen outside the environment, e.g. path-aware ARPO for a path known in advance (docs/model.md); for a fleet
# of K > 1 the start is (k, K, 3) and the users carry "serving" (k, N), the index of each user's UAV
Allocator = Callable[[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
ArrayT = TypeVar("ArrayT", torch.Tensor, np.ndarray)


class _Field:
    """An attribute of :class:`BatchedUAVEnv` that is a field of its ``state`` or ``params`` (read and written)."""

    def __init__(self, part: Literal["state", "params"], name: str) -> None:
        self.part, self.name = part, name

    @overload
    def __get__(self, env: None, owner: type) -> _Field: ...

    @overload
    def __get__(self, env: BatchedUAVEnv, owner: type | None = None) -> torch.Tensor: ...

    def __get__(self, env: BatchedUAVEnv | None, owner: type | None = None) -> torch.Tensor | _Field:
        return self if env is None else getattr(getattr(env, self.part), self.name)

    def __set__(self, env: BatchedUAVEnv, value: torch.Tensor) -> None:
        setattr(getattr(env, self.part), self.name, value)


class BatchedUAVEnv:
    """E parallel episodes of one scenario.

    ``resources="arpo"`` fixes ``(r, P)`` per episode by ARPO at the start pose (every method but RP);
    ``"random"`` draws them as the Random Policy does (docs/mdp.md#policies-and-the-evaluator).  ``reward_fn`` is
    any reward of
    :mod:`laenet.model.rewards`; without one the reward is zero.  ``record_trajectory`` keeps every position.

    A step never writes into a tensor that its :class:`RewardContext` or outputs refer to: the state of
    the new slot is made of new tensors, and automatic resets replace rows with ``index_copy``.  ``dtype``
    ``torch.float32`` is faster and about 1e-6 accurate; the default float64 is the reference.

    A fleet (``num_uavs`` K > 1) takes actions ``(E, K, 3)``, observes ``(E, K, obs_dim)`` and keeps the global
    state ``global_state`` ``(E, state_dim)``; ``fleet_pos`` is ``(E, K, 3)`` for every K, ``pos`` is ``(E, 3)``
    for K = 1 and ``(E, K, 3)`` otherwise (docs/fleets.md#fleet-k-uavs-beyond-the-paper).
    """

    def __init__(
        self,
        scenario: Scenario,
        num_envs: int,
        *,
        seed: int = 0,
        device: str | torch.device = "cpu",
        resources: ResourceMode = "arpo",
        reward_fn: RewardFn | None = None,
        record_trajectory: bool = False,
        dtype: torch.dtype = torch.float64,
        allocator: Allocator | None = None,
    ) -> None:
        if num_envs < 1:
            raise ValueError("num_envs must be >= 1")
        self.scenario = scenario
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.dtype = dtype
        self.resources: ResourceMode = resources
        self.allocator = allocator
        self.reward_fn = reward_fn
        self.record_trajectory = record_trajectory
        self.channel = ChannelParams.from_config(scenario.channel)
        self.profile = scenario.profile()
        self.num_users = scenario.num_users_per_episode
        self.fleet = scenario.fleet
        self.num_uavs = len(self.fleet)
        self.horizon = scenario.horizon_slots
        self.slot_s = scenario.slot_s
        self.zeta = scenario.objective.zeta
        k = self.num_uavs
        self.observation = ObservationLayout.of(scenario, self.channel.reference_gain_db(), dtype, self.device)
        self.obs_dim, self.state_dim = self.observation.obs_dim, self.observation.state_dim
        self.act_dim = 3
        self._processing = self.profile.processing_time(scenario.vlm.output_tokens)
        self._j_max = max(self.profile.num_resolutions - 1, 1)
        area = scenario.area
        self._lo = self._tensor([[area.x[0], area.y[0], uav.altitude[0]] for uav in self.fleet])  # (K, 3)
        self._hi = self._tensor([[area.x[1], area.y[1], uav.altitude[1]] for uav in self.fleet])
        self._start_np = np.asarray([uav.start for uav in self.fleet], dtype=np.float64)
        self._start = self._tensor(self._start_np)
        self._step_max = self._tensor(
            [
                [
                    scenario.slot_s * uav.max_speed_xy,
                    scenario.slot_s * uav.max_speed_xy,
                    scenario.slot_s * uav.max_speed_z,
                ]
                for uav in self.fleet
            ]
        )
        self._xy_axes = torch.tensor([True, True, False], device=self.device)
        self._env_index = torch.arange(num_envs, device=self.device)
        self._pairs = torch.ones(k, k, dtype=torch.bool, device=self.device).triu(1)
        self.max_speed_xy = max(uav.max_speed_xy for uav in self.fleet)
        self.max_speed_z = max(uav.max_speed_z for uav in self.fleet)
        self.min_separation_m = scenario.min_separation_m
        self._no_gap = torch.zeros(num_envs, 1, 1, dtype=dtype, device=self.device)
        self._no_violations = torch.zeros(num_envs, dtype=torch.int64, device=self.device)
        self._user_sets = [users_to_arrays(users) for users in scenario.fixed_user_sets]
        self._stacked_users = (
            {k: np.stack([vars(u)[k] for u in self._user_sets]) for k in vars(self._user_sets[0])}
            if self._user_sets
            else {}
        )
        self._num_batches = len(self._user_sets) if scenario.batches is not None else 1
        self._base_seed = seed
        self._cached = self._fixed_resources()
        # One fixed layout with ARPO's (r, P) from the fixed start: every episode has the same users and
        # resources, so an automatic reset only changes the seed and the dynamic state.
        self._same_episodes = self._cached is not None
        self.reset(seed=seed)

    # ----------------------------------------------------------------------------------------- helpers
    def _tensor(self, value: object, dtype: torch.dtype | None = None) -> torch.Tensor:
        return torch.as_tensor(np.asarray(value), dtype=dtype or self.dtype, device=self.device)

    def _fixed_resources(self) -> dict[str, np.ndarray] | None:
        """ARPO once for a single fixed layout served from the fixed start (the common case)."""
        if self.scenario.layout != "fixed" or len(self._user_sets) != 1 or self.resources != "arpo":
            return None
        users = self._user_sets[0]
        return self._allocate(
            {k: v[None] for k, v in vars(users).items()},
            self._start_np[None],
            seeds=np.zeros(1, dtype=np.int64),
            batch=np.zeros(1, dtype=np.int64),
        )

    def _allocate(
        self, users: dict[str, np.ndarray], start: np.ndarray, seeds: np.ndarray, batch: np.ndarray
    ) -> dict[str, np.ndarray]:
        """The serving UAVs (:func:`laenet.optim.association.session_association`) and ``(r, P)`` for k episodes: user
        fields ``(k, N)``, positions ``(k, N, 3)``, fleet start ``(k, K, 3)``."""
        payload = self.profile.payload_bits(users["queries"])
        feasible = self.profile.feasible(users["min_accuracy"])
        serving = session_association(
            self.scenario, self.profile, users["queries"], users["min_accuracy"], users["position"], start, seeds
        )
        if self.allocator is not None and self.resources == "arpo":
            fleet_users = users if self.num_uavs == 1 else {**users, "serving": serving}
            resolution, power = self.allocator(fleet_users, self.single_or_fleet(start), seeds, batch)
        elif self.resources == "arpo":
            pose = np.take_along_axis(start, serving[..., None], axis=1)  # each user's serving UAV, (k, N, 3)
            gain = gain_at(pose, users["position"], self.channel)
            alloc = arpo_batch(
                payload,
                self._processing,
                feasible,
                users["bandwidth_hz"],
                users["max_power_w"],
                users["downlink_s"],
                gain,
                self.channel.sigma2,
                self.zeta,
            )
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
            "serving": serving,
        }

    def _draw_users(self, seeds: np.ndarray, batch: np.ndarray) -> dict[str, np.ndarray]:
        """User fields for k new episodes: the fixed layout, batch ``batch``, or a random layout."""
        if self.scenario.layout == "random":
            return random_layout(self.scenario, torch.as_tensor(seeds))
        return {k: v[batch] for k, v in self._stacked_users.items()}

    def _episode_parameters(
        self, seeds: torch.Tensor, batch: torch.Tensor, start: torch.Tensor | None
    ) -> EpisodeParameters:
        """What stays fixed during k new episodes: the users, their serving UAVs, ``(r, P)`` (ARPO at ``start``
        (k, K, 3), by default the scenario's starts) and the observation's resource features."""
        k = int(seeds.shape[0])
        seeds_np = seeds.cpu().numpy()
        users = self._draw_users(seeds_np, batch.cpu().numpy())
        if self._cached is not None and start is None:
            res = self._cached
        else:
            start_np = (
                np.broadcast_to(self._start_np, (k, *self._start_np.shape)) if start is None else start.cpu().numpy()
            )
            res = self._allocate(users, start_np, seeds_np, batch.cpu().numpy())

        def rows(value: np.ndarray, dtype: torch.dtype | None = None, shape: tuple[int, ...] = ()) -> torch.Tensor:
            return self._tensor(np.broadcast_to(value, (k, self.num_users, *shape)).copy(), dtype)

        resolution, power, max_power = (
            rows(res["resolution"], torch.int64),
            rows(res["power"]),
            rows(users["max_power_w"]),
        )
        positions = rows(users["position"], shape=(3,))
        return EpisodeParameters(
            users=positions,
            users_soa=positions.permute(2, 0, 1),
            payload=rows(res["payload"]),
            max_power=max_power,
            resolution=resolution,
            obs_resources=torch.stack([resolution.to(self.dtype) / self._j_max, power / max_power], dim=-1),
            serving=rows(res["serving"], torch.int64),
            per_user=torch.stack(
                [power, rows(users["bandwidth_hz"]), rows(res["processing"]), rows(users["downlink_s"])]
            ),
        )

    # ------------------------------------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """The dynamic state (episodes under way, their parameters, the last slot's channel), tensors cloned;
        with :meth:`load_state_dict` an env built from the same scenario and settings continues bitwise."""
        return {
            "format": STATE_FORMAT,
            "base_seed": self._base_seed,
            "state": {name: value.clone() for name, value in self.state.tensors().items()},
            "params": {name: value.clone() for name, value in self.params.tensors().items()},
            "trajectory": None if self.trajectory is None else self.trajectory.clone(),
            "global_state": self.global_state.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`; a state of another version is refused with one line."""
        if state.get("format") != STATE_FORMAT:
            found = state.get("format", "laenet-env-state/1")
            raise ValueError(f"environment state {found} is of another version (this laenet reads {STATE_FORMAT})")

        def restored(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
            return {name: value.to(self.device).clone() for name, value in tensors.items()}

        self._base_seed = int(state["base_seed"])
        self.state = EnvState(**restored(state["state"]))
        self.params = EpisodeParameters(**restored(state["params"]))
        trajectory = state["trajectory"]
        self.trajectory = None if trajectory is None else trajectory.to(self.device).clone()
        self.global_state = state["global_state"].to(self.device).clone()

    # ------------------------------------------------------------------------------------------- reset
    def reset(self, seed: int | None = None) -> torch.Tensor:
        """Start E new episodes; episode i of env i gets seed ``seed + i`` (default: the constructor's seed)."""
        if seed is not None:
            self._base_seed = seed
        e = self.num_envs
        episode_seed = self._env_index + self._base_seed
        batch = torch.zeros(e, dtype=torch.int64, device=self.device)
        params = self._episode_parameters(episode_seed, batch, start=None)
        params.users_soa = (params.users[:1] if self._same_episodes else params.users).permute(2, 0, 1).contiguous()
        fleet_pos = self._start.expand(e, self.num_uavs, 3).clone()
        keys = fading_keys(episode_seed, self.channel)
        t = torch.zeros(e, dtype=torch.int64, device=self.device)
        offset_all = self._offsets(fleet_pos, params.users_soa)
        offset = self._serving_offset(offset_all, params.serving)
        dist, mean_gain, gain = self._slot_channel(offset, keys, t)
        self.params = params
        self.state = EnvState(
            seed=episode_seed,
            batch=batch,
            fading_keys=keys,
            fleet_pos=fleet_pos,
            violations=torch.zeros(e, dtype=torch.int64, device=self.device),
            t=t,
            backlog=params.payload.clone(),
            elapsed=torch.zeros_like(params.payload),
            dist=dist,
            mean_gain=mean_gain,
            gain=gain,
        )
        self.trajectory = (
            torch.zeros(e, self.horizon + 1, *self.pos.shape[1:], dtype=self.dtype, device=self.device)
            if self.record_trajectory
            else None
        )
        if self.trajectory is not None:
            self.trajectory[:, 0] = self.pos
        obs, self.global_state = self.observation.observe(
            offset_all,
            offset,
            fleet_pos,
            params.serving,
            params.obs_resources,
            gain,
            self.state.backlog,
            params.payload,
            t,
        )
        return obs

    # The episodes' state as policies, adapters and tests read it: fields of ``state`` and ``params``.
    seed = _Field("state", "seed")  # (E,) episode seeds
    batch = _Field("state", "batch")  # (E,) the user batch each env serves
    t = _Field("state", "t")  # (E,) the slot each env is about to play
    fleet_pos = _Field("state", "fleet_pos")  # (E, K, 3) UAV positions, m
    backlog = _Field("state", "backlog")  # (E, N) bit left to upload
    elapsed = _Field("state", "elapsed")  # (E, N) s of upload so far
    gain = _Field("state", "gain")  # (E, N) |h_n[t]|^2 of the slot about to be played
    users = _Field("params", "users")  # (E, N, 3) user positions, m
    payload = _Field("params", "payload")  # (E, N) bit each user uploads
    serving = _Field("params", "serving")  # (E, N) long, the UAV serving each user
    power = _Field("params", "power")  # (E, N) transmit power, W
    bandwidth = _Field("params", "bandwidth")  # (E, N) Hz
    processing = _Field("params", "processing")  # (E, N) VLM processing time, s
    downlink = _Field("params", "downlink")  # (E, N) downlink time, s

    def single_or_fleet(self, fleet: ArrayT) -> ArrayT:
        """Per-UAV rows ``(E, K, ...)`` as the single-UAV contract has them: ``(E, ...)`` for one UAV, unchanged for
        a fleet (docs/fleets.md#fleet-k-uavs-beyond-the-paper)."""
        return fleet[:, 0] if self.num_uavs == 1 else fleet

    @property
    def pos(self) -> torch.Tensor:
        """UAV positions: ``(E, 3)`` for one UAV (the single-UAV state), ``(E, K, 3)`` for a fleet."""
        return self.single_or_fleet(self.fleet_pos)

    # ----------------------------------------------------------------------------------------- channel
    @staticmethod
    def _offsets(fleet_pos: torch.Tensor, users_soa: torch.Tensor) -> torch.Tensor:
        """UAV-user offsets ``(q_k - w_n, z_k - h_n)`` ``(R, K, N, 3)`` of UAV positions ``(R, K, 3)`` and users
        stored coordinate-major ``(3, R or 1, N)``; the result is a view of a coordinate-major tensor, so the
        channel code works on contiguous ``(R, N)`` coordinates."""
        coords = fleet_pos.permute(2, 0, 1).contiguous()  # (3, R, K)
        if coords.shape[2] == 1:  # one UAV: a 3-D broadcast, cheaper than the 4-D one
            return (coords - users_soa).unsqueeze(2).permute(1, 2, 3, 0)
        return (coords[..., None] - users_soa[:, :, None, :]).permute(1, 2, 3, 0)

    def _serving_offset(self, offset_all: torch.Tensor, serving: torch.Tensor) -> torch.Tensor:
        """Each user's offset ``(R, N, 3)`` from its serving UAV (``serving`` ``(R or 1, N)``), coordinate-major."""
        if self.num_uavs == 1:
            return offset_all[:, 0]
        rows = offset_all.shape[0]
        index = serving.expand(rows, self.num_users)[None, :, None, :].expand(3, rows, 1, self.num_users)
        return offset_all.permute(3, 0, 1, 2).gather(2, index)[:, :, 0].permute(1, 2, 0)

    def _slot_channel(
        self, offset: torch.Tensor, keys: torch.Tensor, slot: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Distance, mean gain ``beta_bar`` and ``|h_n[t]|^2 = beta_bar g_n[t]`` (eqs. 3-6) of slot ``slot``
        at the UAV-user offsets ``offset``; the fading is keyed by (episode seed, ``slot * N + n``), the episodes'
        part of the key (``keys``, :func:`laenet.model.fading.fading_keys`) computed once per episode."""
        dist, elevation = offset_geometry(offset)  # eq. 3 depends on the offset only
        mean_gain = average_gain(dist, elevation, self.channel)
        if self.channel.fading == "none":
            return dist, mean_gain, mean_gain
        return dist, mean_gain, slot_fading(keys, slot, self.num_users, self.channel, self.dtype).mul_(mean_gain)

    # -------------------------------------------------------------------------------------------- step
    def _joint_action(self, action: torch.Tensor) -> torch.Tensor:
        """Actions as ``(E, K, 3)``; one UAV also takes ``(E, 3)``."""
        a = torch.as_tensor(action, dtype=self.dtype, device=self.device)
        e, k = self.num_envs, self.num_uavs
        if k == 1 and a.shape == (e, 3):
            return a[:, None, :]
        if a.shape != (e, k, 3):
            accepted = f"({e}, 3) or ({e}, 1, 3)" if k == 1 else f"({e}, {k}, 3)"
            raise ValueError(f"actions must have shape {accepted}, got {tuple(a.shape)}")
        return a

    def next_positions(self, action: torch.Tensor) -> torch.Tensor:
        """Where the UAVs ``(E, K, 3)`` end this slot under ``action`` (as :meth:`step` takes it): each action
        clipped to [-1, 1], ``a_xy`` onto the unit disc (C3, C4), scaled to the speed limits and the position
        clipped to the area and altitude range.  :meth:`step` moves the UAVs exactly so."""
        a = self._joint_action(action).clamp(-1.0, 1.0)
        xy_norm = a[..., :2].norm(dim=-1, keepdim=True).clamp_min(1.0)
        move = a / torch.where(self._xy_axes, xy_norm, 1.0) * self._step_max
        return torch.clamp(self.fleet_pos + move, self._lo, self._hi)

    def separation(self, fleet_pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pairwise 3-D UAV distances ``(E, K, K)`` and the pairs closer than ``min_separation_m`` ``(E,)``."""
        if self.num_uavs == 1:
            return self._no_gap, self._no_violations
        gap = (fleet_pos[:, :, None, :] - fleet_pos[:, None, :, :]).norm(dim=-1)
        return gap, ((gap < self.min_separation_m) & self._pairs).sum(dim=(1, 2))

    def step(self, action: torch.Tensor) -> StepOutput:
        """Advance every episode by one slot with actions ``(E, K, 3)`` (``(E, 3)`` for one UAV) in [-1, 1]
        (clipped), each UAV's move clipped to the area and its altitude range.

        The phases of a slot (docs/mdp.md#trajectory-mdp-and-environment): the users upload at the slot-t
        channel (eqs. 10-11), the UAVs move (eqs. 42-43), the episodes that end are found, the channel and
        observation of slot t+1 are made (for the episodes that end: of the next episode's first slot,
        computed together on E + k rows), the reward is given on the slot's context, and the ended envs
        continue with their next episodes.
        """
        before = self.state
        backlog_before, dist_before, fleet_before, slot = before.backlog, before.dist, before.fleet_pos, before.t
        slot_rate, bits_sent, backlog_after = self._upload()
        gap, violations = self._move(action)
        finished = backlog_after <= 0
        terminated = finished.all(dim=1)
        truncated = (self.state.t >= self.horizon) & ~terminated
        index = (terminated | truncated).nonzero()[:, 0]
        new = self._next_episodes(index) if index.shape[0] > 0 else None
        channel, obs_rows, state_rows = self._next_slot(new)
        e = self.num_envs
        obs, global_state = obs_rows[:e], state_rows[:e]
        if self.trajectory is not None:
            self.trajectory[self._env_index, self.state.t] = self.pos
        ctx = RewardContext(
            backlog_before=backlog_before,
            backlog_after=backlog_after,
            bits_sent=bits_sent,
            rate=slot_rate,
            payload=self.params.payload,
            finished=finished,
            uav_before=self.single_or_fleet(fleet_before),
            uav_after=self.pos,
            users=self.params.users,
            dist_before=dist_before,
            dist_after=self.state.dist,
            slot=slot,
            slot_s=self.slot_s,
            horizon_slots=self.horizon,
            max_speed_xy=self.max_speed_xy,
            max_speed_z=self.max_speed_z,
            num_uavs=self.num_uavs,
            min_separation_m=self.min_separation_m,
            separation_penalty=self.scenario.separation_penalty,
            serving=self.params.serving,
            uav_gap=gap,
            separation_violations=violations,
        )
        components: dict[str, torch.Tensor] = {}
        if self.reward_fn is None:
            reward = torch.zeros(self.num_envs, dtype=self.dtype, device=self.device)
        else:
            reward, components = split_reward(self.reward_fn(ctx), self.num_envs, num_uavs=self.num_uavs)
        episodes = last_obs = last_state = ended = None
        if new is not None:
            episodes, ended = self._finish(index), index
            last_obs, last_state = self._continue_ended(index, new, channel, obs, global_state, obs_rows, state_rows)
        self.global_state = global_state
        return StepOutput(
            obs=obs,
            reward=reward,
            components=components,
            terminated=terminated,
            truncated=truncated,
            ctx=ctx,
            episodes=episodes,
            state=global_state,
            ended=ended,
            last_obs=last_obs,
            last_state=last_state,
        )

    def _upload(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Phase 1: every user sends ``min(d_n[t], alpha R_n[t])`` at the slot-t channel (eqs. 10-11); the rates,
        bits sent and backlogs after the slot (the state's backlog and elapsed upload time are updated)."""
        state, params = self.state, self.params
        slot_rate = rate(params.power, state.gain, params.bandwidth, self.channel.sigma2)
        bits_sent, backlog_after, used = slot_transmission(state.backlog, slot_rate, self.slot_s)
        state.backlog, state.elapsed = backlog_after, state.elapsed + used
        return slot_rate, bits_sent, backlog_after

    def _move(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Phase 2: every UAV moves (:meth:`next_positions`, eqs. 42-43) and the slot advances; the UAVs' gaps
        and the separation violations of the move, which the state also counts."""
        state = self.state
        state.fleet_pos, state.t = self.next_positions(action), state.t + 1
        gap, violations = self.separation(state.fleet_pos)
        state.violations = state.violations + violations
        return gap, violations

    def _next_slot(
        self, new: tuple[EnvState, EpisodeParameters | None] | None
    ) -> tuple[tuple[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor, torch.Tensor]:
        """Phase 4: the channel (distance, mean gain, gain) and the observation and global state of slot t+1 on
        E rows, followed by the first slot of the ``new`` episodes (k rows) when some end; the state gets its E
        rows of the channel."""
        state, params = self.state, self.params
        fleet_pos, keys, t, backlog = state.fleet_pos, state.fading_keys, state.t, state.backlog
        users_soa, payload, obs_resources, serving = (
            params.users_soa,
            params.payload,
            params.obs_resources,
            params.serving,
        )
        if self._same_episodes:  # the same in every row: broadcast one
            payload, obs_resources, serving = payload[:1], obs_resources[:1], serving[:1]
        if new is not None:
            new_state, new_params = new
            fleet_pos = torch.cat([fleet_pos, new_state.fleet_pos])
            t = torch.cat([t, new_state.t])
            backlog = torch.cat([backlog, new_state.backlog])
            keys = torch.cat([keys, new_state.fading_keys], dim=1)
            if new_params is not None:
                users_soa = torch.cat([users_soa, new_params.users_soa], dim=1)
                payload = torch.cat([payload, new_params.payload])
                obs_resources = torch.cat([obs_resources, new_params.obs_resources])
                serving = torch.cat([serving, new_params.serving])
        offset_all = self._offsets(fleet_pos, users_soa)
        offset = self._serving_offset(offset_all, serving)
        dist, mean_gain, gain = self._slot_channel(offset, keys, t)
        obs_rows, state_rows = self.observation.observe(
            offset_all, offset, fleet_pos, serving, obs_resources, gain, backlog, payload, t
        )
        e = self.num_envs
        state.dist, state.mean_gain, state.gain = dist[:e], mean_gain[:e], gain[:e]
        return (dist, mean_gain, gain), obs_rows, state_rows

    def _continue_ended(
        self,
        index: torch.Tensor,
        new: tuple[EnvState, EpisodeParameters | None],
        channel: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
        obs: torch.Tensor,
        global_state: torch.Tensor,
        obs_rows: torch.Tensor,
        state_rows: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Phase 6, the automatic reset: the envs ``index`` continue with the ``new`` episodes, whose first rows
        go into this step's own observation and state tensors; the ended episodes' last observations (and, for
        a fleet, global states)."""
        e = self.num_envs
        last_obs = obs.index_select(0, index)
        obs.index_copy_(0, index, obs_rows[e:])
        last_state = None
        if self.num_uavs > 1:  # one UAV's global state is its observation (the same tensor), written above
            last_state = global_state.index_select(0, index)
            global_state.index_copy_(0, index, state_rows[e:])
        new_state, new_params = new
        dist, mean_gain, gain = channel
        new_state.dist, new_state.mean_gain, new_state.gain = dist[e:], mean_gain[e:], gain[e:]
        self._start_next(index, new_state, new_params)
        return last_obs, last_state

    def _finish(self, index: torch.Tensor) -> EpisodeResults:
        """Per-user latencies of the episodes ``index`` (eq. 18 and the unfinished rule of
        docs/model.md#23-uplink-iii-c-uplink-transmission-time)."""
        state, params = self.state, self.params
        backlog = state.backlog.index_select(0, index)
        finished = backlog <= 0
        power, bandwidth, processing, downlink = params.per_user.index_select(1, index).unbind(0)
        uplink = state.elapsed.index_select(0, index)
        if not bool(finished.all()):  # the ergodic tail only when some user has data left
            mean_gain = state.mean_gain.index_select(0, index)
            ergodic = torch.as_tensor(  # numpy: the same function without the torch path's autograd wrapper
                ergodic_rate(power.cpu().numpy(), mean_gain.cpu().numpy(), bandwidth.cpu().numpy(), self.channel),
                dtype=self.dtype,
                device=self.device,
            )
            uplink = torch.where(finished, uplink, unfinished_uplink_time(backlog, ergodic, self.horizon, self.slot_s))
        total = total_latency(uplink, processing, downlink)
        latency = total.max(dim=1).values
        sum_power = power.sum(dim=1)
        length = state.t.index_select(0, index)
        trajectory = None
        if self.trajectory is not None:
            trajectory = [self.trajectory[i, : int(n) + 1].clone() for i, n in zip(index.tolist(), length.tolist())]
        serving = params.serving.index_select(0, index)
        per_uav = torch.zeros(serving.shape[0], self.num_uavs, dtype=total.dtype, device=self.device)
        return EpisodeResults(
            env_index=index,
            seed=state.seed.index_select(0, index),
            batch_index=state.batch.index_select(0, index),
            latency_s=latency,
            uplink_s=uplink,
            total_s=total,
            finished=finished,
            unfinished=(~finished).sum(dim=1),
            sum_power_w=sum_power,
            objective=latency + self.zeta * sum_power,
            resolution_index=params.resolution.index_select(0, index),
            power_w=power,
            users=params.users.index_select(0, index),
            length=length,
            trajectory=trajectory,
            separation_violations=state.violations.index_select(0, index),
            serving=serving,
            uav_latency_s=per_uav.scatter_reduce(1, serving, total, "amax"),
            uav_users=per_uav.to(torch.int64).scatter_add(1, serving, torch.ones_like(serving)),
        )

    def _next_episodes(self, index: torch.Tensor) -> tuple[EnvState, EpisodeParameters | None]:
        """First state of the episodes that follow the ones ending in the envs ``index`` (k rows; their channel is
        filled in by :meth:`step`), and their parameters (None where every episode has the same).

        Env e plays the episodes with seeds ``seed + e``, ``seed + e + E``, ``seed + e + 2E``, ... whatever
        the order in which its episodes end, so every method sees the same episodes.  With ``batches:``, the
        next batch is served from the last position.
        """
        k = int(index.shape[0])
        state = self.state
        seed = state.seed.index_select(0, index) + self.num_envs
        batch = state.batch.index_select(0, index)
        start = None
        params = None
        if self._same_episodes:
            payload = self.params.payload[:1].expand(k, -1)
        else:
            if self._num_batches > 1:
                batch = (batch + 1) % self._num_batches
                if bool((batch > 0).any()):
                    start = torch.where((batch > 0)[:, None, None], state.fleet_pos.index_select(0, index), self._start)
            params = self._episode_parameters(seed, batch, start)
            payload = params.payload
        zeros = torch.zeros_like(payload)
        new = EnvState(
            seed=seed,
            batch=batch,
            fading_keys=fading_keys(seed, self.channel),
            fleet_pos=self._start.expand(k, self.num_uavs, 3) if start is None else start,
            violations=torch.zeros_like(seed),
            t=torch.zeros_like(seed),
            backlog=payload,
            elapsed=zeros,
            dist=zeros,  # the channel of the first slot: computed by step with the other rows
            mean_gain=zeros,
            gain=zeros,
        )
        return new, params

    def _start_next(self, index: torch.Tensor, new: EnvState, params: EpisodeParameters | None) -> None:
        """Automatic reset: the envs ``index`` continue with the episodes ``new`` at their first slot."""
        self.state.index_copy_(index, new)
        if params is not None:
            self.params.index_copy_(index, params)
        if self.trajectory is not None:
            self.trajectory[index, 0] = self.single_or_fleet(new.fleet_pos)
