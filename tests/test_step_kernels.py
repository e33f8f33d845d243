"""The faster forms of the env step's pieces against their plain definitions: the block of the counter-based
streams against :func:`laenet.model.streams.uniform` at the same counters, the slot fading against the per-key one,
and the reward check on values whose sum overflows."""

from __future__ import annotations

import math

import pytest
import torch

from laenet.errors import LaenetError
from laenet.model import streams
from laenet.model.channel import ChannelParams
from laenet.model.fading import episode_fading, fading_keys, slot_fading
from laenet.model.rewards import split_reward
from laenet.model.scenario import load_scenario


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_stream_block_is_uniform_at_first_plus_j(dtype: torch.dtype) -> None:
    seed = torch.tensor([0, 1, 7, 2**40 + 3, -5])
    first = torch.tensor([0, 4, 196, 12, 2**35])
    keys = streams.seed_keys(seed, (streams.FADING, streams.FADING_AUX, streams.LAYOUT))
    block = streams.uniform_block(keys, first, 6, dtype)
    assert block.shape == (3, 5, 6) and block.dtype == dtype
    for s, stream in enumerate((streams.FADING, streams.FADING_AUX, streams.LAYOUT)):
        for row in range(5):
            for j in range(6):
                expected = streams.uniform(seed[row], stream, first[row] + j, dtype)
                assert torch.equal(block[s, row, j], expected)


@pytest.mark.parametrize("fading", ["rayleigh", "rician", "none"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_slot_fading_is_the_fading_at_slot_times_n_plus_user(fading: str, dtype: torch.dtype) -> None:
    scenario = load_scenario("dist-i")
    channel = ChannelParams.from_config(scenario.channel.model_copy(update={"fading": fading}))
    seed = torch.arange(9) * 13 + 2
    slot = torch.tensor([0, 1, 2, 49, 3, 17, 0, 8, 30])
    key = slot[:, None] * 4 + torch.arange(4)
    keys = fading_keys(seed, channel)
    assert keys.shape == ({"none": 0, "rayleigh": 1, "rician": 2}[fading], 9)
    assert torch.equal(slot_fading(keys, slot, 4, channel, dtype), episode_fading(seed[:, None], key, channel, dtype))


def test_reward_check_rejects_nan_and_inf_but_not_a_sum_that_overflows() -> None:
    huge = torch.full((4,), 3.0e38, dtype=torch.float32)  # finite values whose float32 sum is inf
    assert math.isinf(huge.sum().item())
    assert torch.equal(split_reward(huge, 4)[0], huge)
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(LaenetError, match="NaN or inf"):
            split_reward(torch.tensor([0.0, bad, 1.0]), 3)
    with pytest.raises(LaenetError, match="NaN or inf"):
        split_reward(torch.tensor([math.inf, -math.inf]), 2)
