"""The batched environment's data: the typed state of the episodes under way (:class:`EnvState`, their
:class:`EpisodeParameters`), what one step returns (:class:`StepOutput`) and the results of the episodes that
ended in it (:class:`EpisodeResults`); rows are episodes, tensors on the env's device."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from functools import cached_property
from typing import Any, ClassVar

import torch

from laenet.model.rewards import RewardContext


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
    trajectory: list[torch.Tensor] | None  # k tensors (length + 1, 3), for K > 1 (length + 1, K, 3), if recording
    separation_violations: torch.Tensor  # (k,) pairs of UAVs closer than min_separation_m, summed over slots
    serving: torch.Tensor  # (k, N) long, the UAV serving each user
    uav_latency_s: torch.Tensor  # (k, K) max T_total over each UAV's users (0 for a UAV serving nobody)
    uav_users: torch.Tensor  # (k, K) long, users served by each UAV

    def __len__(self) -> int:
        return int(self.env_index.shape[0])


@dataclass(frozen=True)
class StepOutput:
    """One step of every env.  ``final_obs`` and ``final_state`` are built when first read, from the last
    observations of the episodes that ended (most steps' readers never need them)."""

    obs: torch.Tensor  # (E, obs_dim) float32 ((E, K, obs_dim) for K > 1), after automatic resets
    reward: torch.Tensor  # (E,) team rewards, or (E, K) per UAV when the reward gives them
    components: dict[str, torch.Tensor]
    terminated: torch.Tensor  # (E,) bool
    truncated: torch.Tensor  # (E,) bool
    ctx: RewardContext
    episodes: EpisodeResults | None
    state: torch.Tensor  # (E, state_dim) float32 global state after automatic resets (= obs for K = 1)
    ended: torch.Tensor | None = None  # (k,) the envs whose episode ended, None if none did
    last_obs: torch.Tensor | None = None  # (k, ...) their episodes' last observations
    last_state: torch.Tensor | None = None  # (k, state_dim) and global states

    @cached_property
    def final_obs(self) -> torch.Tensor:
        """The last observation of episodes that ended (else = obs)."""
        if self.ended is None or self.last_obs is None:
            return self.obs
        return self.obs.index_copy(0, self.ended, self.last_obs)

    @cached_property
    def final_state(self) -> torch.Tensor:
        """``(E, state_dim)``: the last global state of episodes that ended (else = state)."""
        if self.ended is None:
            return self.state
        return self.final_obs if self.last_state is None else self.state.index_copy(0, self.ended, self.last_state)


@dataclass
class _Rows:
    """A dataclass of tensors with one row per episode (on dim 0, or the dim in ``ROW_DIM``) and one reset of rows
    (:meth:`index_copy_`)."""

    IN_CONTEXT: ClassVar[frozenset[str]] = frozenset()
    ROW_DIM: ClassVar[dict[str, int]] = {}

    def index_copy_(self, rows: torch.Tensor, new: _Rows) -> None:
        """Rows ``rows`` of every field become the rows of ``new`` (of the same class, ``len(rows)`` rows).  The
        fields in ``IN_CONTEXT`` (those a step's :class:`RewardContext` and outputs refer to) become new tensors;
        the others are written in place."""
        for field in fields(self):
            name, dim = field.name, self.ROW_DIM.get(field.name, 0)
            value, replacement = getattr(self, name), getattr(new, name)
            if name in self.IN_CONTEXT:
                setattr(self, name, value.index_copy(dim, rows, replacement))
            else:
                value.index_copy_(dim, rows, replacement)

    def tensors(self) -> dict[str, torch.Tensor]:
        """The fields by name."""
        return {field.name: getattr(self, field.name) for field in fields(self)}


@dataclass
class EpisodeParameters(_Rows):
    """What stays fixed during R episodes, drawn when each starts: the users, their serving UAVs and ``(r, P)``."""

    users: torch.Tensor  # (R, N, 3) user positions, m
    users_soa: torch.Tensor  # (3, R, N) the same, coordinate-major (R = 1 when every episode has the same users)
    payload: torch.Tensor  # (R, N) bit
    max_power: torch.Tensor  # (R, N) W
    resolution: torch.Tensor  # (R, N) long, the index of each user's resolution
    obs_resources: torch.Tensor  # (R, N, 2) the observation's resource features: r_n / (J - 1), P_n / P^max
    serving: torch.Tensor  # (R, N) long, the UAV serving each user
    per_user: torch.Tensor  # (4, R, N) power W, bandwidth Hz, processing s, downlink s (gathered at once)

    IN_CONTEXT = frozenset({"users", "payload", "serving"})
    ROW_DIM = {"users_soa": 1, "per_user": 1}

    @property
    def power(self) -> torch.Tensor:
        return self.per_user[0]

    @property
    def bandwidth(self) -> torch.Tensor:
        return self.per_user[1]

    @property
    def processing(self) -> torch.Tensor:
        return self.per_user[2]

    @property
    def downlink(self) -> torch.Tensor:
        return self.per_user[3]


@dataclass
class EnvState(_Rows):
    """The dynamic state of R episodes under way: where each is, what is left to upload and the channel of the
    slot about to be played."""

    seed: torch.Tensor  # (R,) long, the episode seed
    batch: torch.Tensor  # (R,) long, which user batch is served (0 for single layouts)
    fading_keys: torch.Tensor  # (S, R) the episodes' part of the fading streams' keys
    fleet_pos: torch.Tensor  # (R, K, 3) UAV positions, m
    violations: torch.Tensor  # (R,) long, pairs of UAVs closer than min_separation_m, summed over slots
    t: torch.Tensor  # (R,) long, the slot
    backlog: torch.Tensor  # (R, N) bit left to upload
    elapsed: torch.Tensor  # (R, N) s of upload so far
    dist: torch.Tensor  # (R, N) m, each user's distance to its serving UAV
    mean_gain: torch.Tensor  # (R, N) beta_bar
    gain: torch.Tensor  # (R, N) |h_n[t]|^2

    IN_CONTEXT = frozenset({"fleet_pos", "backlog", "dist"})
    ROW_DIM = {"fading_keys": 1}


STATE_FORMAT = "laenet-env-state/2"  # /2: EnvState and EpisodeParameters (/1, unnamed: the state before them)


def _row_dims(part: str) -> dict[str, int]:
    return (EnvState if part == "state" else EpisodeParameters).ROW_DIM


def group_state(state: dict[str, Any], group: int, groups: int) -> dict[str, Any]:
    """The part of a :meth:`~laenet.env.core.BatchedUAVEnv.state_dict` of G = ``groups`` seed groups that is group
    ``group``'s: the state of an env of its E / G rows seeded with its seed (tensors are views).  A field that
    holds one row for every env (the users of identical episodes) is kept whole."""
    num_envs = state["state"]["seed"].shape[0]
    rows = num_envs // groups
    seeds = state["base_seed"]

    def part(tensor: torch.Tensor, dim: int = 0) -> torch.Tensor:
        return tensor.narrow(dim, group * rows, rows) if tensor.shape[dim] == num_envs else tensor

    return {
        "format": state["format"],
        "base_seed": seeds[group] if isinstance(seeds, list) else seeds,
        **{
            name: {key: part(value, _row_dims(name).get(key, 0)) for key, value in state[name].items()}
            for name in ("state", "params")
        },
        "trajectory": None if state["trajectory"] is None else part(state["trajectory"]),
        "global_state": part(state["global_state"]),
    }


def stack_group_states(states: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The state of one env whose seed groups are the envs of ``states`` (the inverse of :func:`group_state`;
    the env re-derives the users' coordinate-major copy on loading)."""
    first = states[0]
    return {
        "format": first["format"],
        "base_seed": [int(s["base_seed"]) for s in states],
        **{
            name: {
                key: torch.cat([s[name][key] for s in states], dim=_row_dims(name).get(key, 0)) for key in first[name]
            }
            for name in ("state", "params")
        },
        "trajectory": None if first["trajectory"] is None else torch.cat([s["trajectory"] for s in states]),
        "global_state": torch.cat([s["global_state"] for s in states]),
    }
