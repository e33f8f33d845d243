"""The observation and the global state of the trajectory MDP (paper eq. 41,
docs/mdp.md#trajectory-mdp-and-environment, docs/fleets.md#fleet-k-uavs-beyond-the-paper): what
:class:`laenet.env.core.BatchedUAVEnv` hands the policy and a centralised critic each slot, built from the
UAV-user offsets, the resources, the channel and the backlogs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from laenet.model.scenario import Scenario

FEATURES_PER_USER = 7
GAIN_FEATURE_BOUND = 30.0  # the gain feature is clipped to +-300 dB around the reference (docs/mdp.md#choices)


@dataclass(frozen=True)
class ObservationLayout:
    """The sizes and scales of a scenario's observation (one per UAV) and global state.

    One UAV: per user its offset from the UAV over the area size and the top altitude, resolution index,
    power share, gain feature and remaining share, then ``t / T`` (``7N + 1`` values; the state is the
    observation).  A fleet: UAV k sees every user relative to itself with a served-by-me flag, the other UAVs
    relative to itself and ``t / T``; the state holds every user relative to its serving UAV with a one-hot of
    that UAV, every UAV's position and ``t / T``.
    """

    num_users: int
    num_uavs: int
    horizon: int
    gain_ref_db: float  # the gain feature's reference, dB
    obs_scale: torch.Tensor  # (K, 3) area size, area size, top altitude of each UAV, m
    centre: torch.Tensor  # (3,) the area's centre, m
    uav_index: torch.Tensor  # (K,) 0 ... K-1
    others: torch.Tensor  # (K, K-1) the other UAVs of each UAV
    dtype: torch.dtype
    device: torch.device

    @classmethod
    def of(cls, scenario: Scenario, gain_ref_db: float, dtype: torch.dtype, device: torch.device) -> ObservationLayout:
        area, fleet = scenario.area, scenario.fleet
        k = len(fleet)

        def tensor(value: object) -> torch.Tensor:
            return torch.as_tensor(value, dtype=dtype, device=device)

        return cls(
            num_users=scenario.num_users_per_episode,
            num_uavs=k,
            horizon=scenario.horizon_slots,
            gain_ref_db=gain_ref_db,
            obs_scale=tensor([[area.size, area.size, uav.altitude[1]] for uav in fleet]),
            centre=tensor([(area.x[0] + area.x[1]) / 2, (area.y[0] + area.y[1]) / 2, 0.0]),
            uav_index=torch.arange(k, device=device),
            others=torch.tensor(
                [[j for j in range(k) if j != i] for i in range(k)], dtype=torch.int64, device=device
            ).reshape(k, k - 1),
            dtype=dtype,
            device=device,
        )

    @property
    def obs_dim(self) -> int:
        n, k = self.num_users, self.num_uavs
        return FEATURES_PER_USER * n + 1 if k == 1 else (FEATURES_PER_USER + 1) * n + 3 * (k - 1) + 1

    @property
    def state_dim(self) -> int:
        n, k = self.num_users, self.num_uavs
        return self.obs_dim if k == 1 else (FEATURES_PER_USER + k) * n + 3 * k + 1

    def observe(
        self,
        offset_all: torch.Tensor,
        offset: torch.Tensor,
        fleet_pos: torch.Tensor,
        serving: torch.Tensor,
        obs_resources: torch.Tensor,
        gain: torch.Tensor,
        backlog: torch.Tensor,
        payload: torch.Tensor,
        t: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Observations ``(R, obs_dim)`` (``(R, K, obs_dim)`` for a fleet) and global states ``(R, state_dim)`` of
        R episodes, float32, from the offsets of every UAV to every user ``offset_all`` ``(R, K, N, 3)``, each
        user's offset from its serving UAV ``offset`` ``(R, N, 3)``, the UAVs' positions ``(R, K, 3)``, the
        serving UAVs ``(R or 1, N)``, the resource features ``(R or 1, N, 2)``, the gains ``|h_n[t]|^2``
        ``(R, N)``, the backlogs and payloads (bit) and the slots ``(R,)``."""
        rows, n, k = offset.shape[0], self.num_users, self.num_uavs
        gain_db = (
            gain.clamp_min(1e-30)
            .log10_()
            .mul_(10.0)
            .sub_(self.gain_ref_db)
            .div_(10.0)
            .clamp_(-GAIN_FEATURE_BOUND, GAIN_FEATURE_BOUND)
        )
        progress = t.to(self.dtype) / self.horizon
        if k == 1:
            obs = torch.empty(rows, self.obs_dim, dtype=torch.float32, device=self.device)
            per_user = obs[:, :-1].view(rows, n, FEATURES_PER_USER)  # each feature rounded once to float32
            for axis in range(3):  # one (rows, N) feature at a time: copies with a short inner axis are slow
                per_user[..., axis] = offset[..., axis] / self.obs_scale[0][axis]
            per_user[..., 3] = obs_resources[..., 0]
            per_user[..., 4] = obs_resources[..., 1]
            per_user[..., 5] = gain_db
            per_user[..., 6] = backlog / payload
            obs[:, -1] = progress
            return obs, obs
        remaining = backlog / payload
        f = FEATURES_PER_USER + 1
        obs = torch.empty(rows, k, self.obs_dim, dtype=torch.float32, device=self.device)
        per_user = obs[..., : f * n].view(rows, k, n, f)
        per_user[..., :3] = offset_all / self.obs_scale[:, None, :]
        per_user[..., 3:5] = obs_resources[:, None]
        per_user[..., 5] = gain_db[:, None]
        per_user[..., 6] = remaining[:, None]
        per_user[..., 7] = serving[:, None, :] == self.uav_index[:, None]
        others = fleet_pos[:, self.others] - fleet_pos[:, :, None, :]  # (R, K, K-1, 3)
        obs[..., f * n : -1] = (others / self.obs_scale[:, None, :]).reshape(rows, k, 3 * (k - 1))
        obs[..., -1] = progress[:, None]
        g = FEATURES_PER_USER + k
        state = torch.empty(rows, self.state_dim, dtype=torch.float32, device=self.device)
        per_user = state[:, : g * n].view(rows, n, g)
        serving_rows = serving.expand(rows, n)
        per_user[..., :3] = offset / self.obs_scale[serving_rows]
        per_user[..., 3:5] = obs_resources
        per_user[..., 5] = gain_db
        per_user[..., 6] = remaining
        per_user[..., 7:] = serving_rows[..., None] == self.uav_index
        state[:, g * n : -1] = ((fleet_pos - self.centre) / self.obs_scale).reshape(rows, 3 * k)
        state[:, -1] = progress
        return obs, state
