"""Synthetic reward contexts for checking candidate rewards without an environment.

The values are plausible for the paper's setting (1000 m x 1000 m area, 1 MHz, 0.1 W, beta0 = -50 dB,
-100 dBm noise, Rayleigh fading, LLaVA-HR payloads), not an exact simulation: they only have to exercise a
reward the way training will, including the corner cases that break careless code (finished users with zero
backlog, the last upload where every backlog becomes zero, a UAV on top of a user).
"""

from __future__ import annotations

import math

import torch

from laenet.model.rewards import RewardContext

AREA_HALF_M = 500.0
ALTITUDE_M = (50.0, 300.0)
SLOT_S = 1.0
HORIZON_SLOTS = 50
MAX_SPEED_XY = 100.0
MAX_SPEED_Z = 20.0
BANDWIDTH_HZ = 1.0e6
POWER_W = 0.1
BETA0 = 10.0 ** (-50.0 / 10.0)
SIGMA2_W = 10.0 ** (-100.0 / 10.0) / 1000.0
SIDES = (384, 768, 1024, 1536)


def sample_contexts(
    num_envs: int = 8, num_users: int = 4, seed: int = 0, dtype: torch.dtype = torch.float64
) -> dict[str, RewardContext]:
    """Three batched contexts of ``num_envs`` episodes and ``num_users`` users, keyed by what they show.

    ``"first slot"``: every user still has its whole payload (slot 0); ``"mid-episode"``: some users have
    finished, the UAV of env 0 hovers right above user 0; ``"last uploads"``: every remaining backlog is sent
    in this slot, so ``backlog_after`` is all zero and every user is finished.  Same seed, same values.
    """
    if num_envs < 1 or num_users < 1:
        raise ValueError(f"need at least one env and one user, got num_envs={num_envs}, num_users={num_users}")
    gen = torch.Generator().manual_seed(seed)

    def uniform(low: float, high: float, *shape: int) -> torch.Tensor:
        return low + (high - low) * torch.rand(*shape, generator=gen, dtype=dtype)

    e, n = num_envs, num_users
    users = torch.cat([uniform(-AREA_HALF_M, AREA_HALF_M, e, n, 2), torch.zeros(e, n, 1, dtype=dtype)], dim=-1)
    side = torch.tensor(SIDES, dtype=dtype)[torch.randint(len(SIDES), (e, n), generator=gen)]
    queries = torch.randint(1, 3, (e, n), generator=gen).to(dtype)
    payload = 8.0 * 3.0 * side**2 * queries
    contexts = {}
    for phase in ("first slot", "mid-episode", "last uploads"):
        uav_before = torch.cat([uniform(-AREA_HALF_M, AREA_HALF_M, e, 2), uniform(*ALTITUDE_M, e, 1)], dim=-1)
        if phase == "first slot":
            uav_before[:, :2] = -AREA_HALF_M
        if phase == "mid-episode":
            uav_before[0, :2] = users[0, 0, :2]
        heading = uniform(-math.pi, math.pi, e)
        speed = uniform(0.0, 1.0, e) * SLOT_S * MAX_SPEED_XY
        move = torch.stack(
            [speed * heading.cos(), speed * heading.sin(), uniform(-1.0, 1.0, e) * SLOT_S * MAX_SPEED_Z], dim=-1
        )
        low = torch.tensor([-AREA_HALF_M, -AREA_HALF_M, ALTITUDE_M[0]], dtype=dtype)
        high = torch.tensor([AREA_HALF_M, AREA_HALF_M, ALTITUDE_M[1]], dtype=dtype)
        uav_after = torch.minimum(torch.maximum(uav_before + move, low), high)
        dist_before = (uav_before[:, None, :] - users).norm(dim=-1)
        dist_after = (uav_after[:, None, :] - users).norm(dim=-1)
        fading = -torch.log1p(-torch.rand(e, n, generator=gen, dtype=dtype))  # Exp(1)
        rate = BANDWIDTH_HZ * torch.log2(1.0 + POWER_W * BETA0 * dist_before**-2 * fading / SIGMA2_W)
        if phase == "first slot":
            backlog_before, slot = payload.clone(), torch.zeros(e, dtype=torch.int64)
        elif phase == "mid-episode":
            done_before = torch.rand(e, n, generator=gen) < 0.3
            done_before[:, 0] = False  # an episode that is still running has a user with data left
            backlog_before = torch.where(done_before, 0.0, payload * uniform(0.05, 1.0, e, n))
            slot = torch.randint(1, HORIZON_SLOTS - 1, (e,), generator=gen)
        else:
            backlog_before = torch.minimum(payload, SLOT_S * rate * uniform(0.0, 1.0, e, n))
            slot = torch.randint(1, HORIZON_SLOTS, (e,), generator=gen)
        bits_sent = torch.minimum(backlog_before, SLOT_S * rate)
        backlog_after = backlog_before - bits_sent
        contexts[phase] = RewardContext(
            backlog_before=backlog_before,
            backlog_after=backlog_after,
            bits_sent=bits_sent,
            rate=rate,
            payload=payload,
            finished=backlog_after <= 0,
            uav_before=uav_before,
            uav_after=uav_after,
            users=users,
            dist_before=dist_before,
            dist_after=dist_after,
            slot=slot,
            slot_s=SLOT_S,
            horizon_slots=HORIZON_SLOTS,
            max_speed_xy=MAX_SPEED_XY,
            max_speed_z=MAX_SPEED_Z,
        )
    return contexts
