"""The batched environment (docs/model.md section 2.3, docs/mdp.md: the MDP and the evaluator) against a plain
per-episode loop, closed forms and bounds.

The reference loop below plays one episode with Python floats, slot by slot: the channel of
:mod:`laenet.model.channel` on single values, the fading from :func:`laenet.model.streams.uniform` with the documented
keys (episode seed, ``slot * N + user``), and its own partial-slot rule for ``T_up`` (eq. 11).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from properties import examples

from laenet.env.core import BatchedUAVEnv
from laenet.model import streams
from laenet.model.channel import ChannelParams, average_gain, ergodic_rate, gain_at, geometry, rate
from laenet.model.fading import fading_from_uniforms
from laenet.model.rewards import load_reward
from laenet.model.scenario import HIGH_DEMAND, LOW_DEMAND, Scenario, User, load_scenario, users_to_arrays
from laenet.optim.arpo import ResourceProblem, arpo

REL = 1e-9


def with_fading(scenario: Scenario, fading: str) -> Scenario:
    return scenario.with_updates(channel={**scenario.channel.model_dump(), "fading": fading})


def scripted_action(seed: int, slot: int) -> np.ndarray:
    """A reproducible action of (episode seed, slot), partly outside [-1, 1] (the env clips)."""
    return np.random.default_rng([seed, slot]).uniform(-1.3, 1.3, size=3)


def batched_actions(env: BatchedUAVEnv) -> torch.Tensor:
    return torch.tensor(np.stack([scripted_action(int(s), int(t)) for s, t in zip(env.seed, env.t)]))


# ------------------------------------------------------------------------------------------ reference loop
@dataclass
class Episode:
    latency_s: float
    uplink_s: list[float]
    finished: list[bool]
    length: int
    end: tuple[float, float, float]


def reference_users(scenario: Scenario, seed: int, batch: int) -> list[User]:
    """docs/scenario.md: the fixed users, or for ``layout: random`` users uniform in the area from the LAYOUT stream."""
    if scenario.layout != "random":
        return list(scenario.fixed_user_sets[batch])
    n = scenario.num_users
    n_high = round(scenario.high_demand_fraction * n)
    users = []
    for i in range(n):
        ux = float(streams.uniform(torch.tensor(seed), streams.LAYOUT, torch.tensor(2 * i)))
        uy = float(streams.uniform(torch.tensor(seed), streams.LAYOUT, torch.tensor(2 * i + 1)))
        (x0, x1), (y0, y1) = scenario.area.x, scenario.area.y
        users.append(
            User(
                position=(x0 + (x1 - x0) * ux, y0 + (y1 - y0) * uy, 0.0), **(HIGH_DEMAND if i < n_high else LOW_DEMAND)
            )
        )
    return users


def reference_resources(
    scenario: Scenario, users: list[User], start: tuple[float, float, float], seed: int, resources: str
) -> tuple[list[int], list[float]]:
    """ARPO at the start pose, or RP's uniform feasible resolution and power in (0, P_max]
    (docs/mdp.md#policies-and-the-evaluator)."""
    if resources == "arpo":
        alloc = arpo(
            ResourceProblem.from_scenario(scenario, users=tuple(users), pose=np.array(start)), scenario.objective.zeta
        )
        return [int(j) for j in alloc.resolution_index], [float(p) for p in alloc.power_w]
    profile = scenario.profile()
    picks, powers = [], []
    for n, user in enumerate(users):
        u_res = float(streams.uniform(torch.tensor(seed), streams.RESOURCES, torch.tensor(2 * n)))
        u_pow = float(streams.uniform(torch.tensor(seed), streams.RESOURCES, torch.tensor(2 * n + 1)))
        feasible = [j for j in range(profile.num_resolutions) if profile.accuracy[j] >= user.min_accuracy - 1e-12]
        picks.append(feasible[min(int(u_res * len(feasible)), len(feasible) - 1)])
        powers.append(user.max_power_w * (1.0 - u_pow))
    return picks, powers


def reference_fading(channel: ChannelParams, seed: int, key: int) -> float:
    if channel.fading == "none":
        return 1.0
    u1 = streams.uniform(torch.tensor(seed), streams.FADING, torch.tensor(key))
    u2 = streams.uniform(torch.tensor(seed), streams.FADING_AUX, torch.tensor(key))
    return float(fading_from_uniforms(u1, u2 if channel.fading == "rician" else u1, channel))


def reference_episode(
    scenario: Scenario, seed: int, start: tuple[float, float, float], batch: int = 0, resources: str = "arpo"
) -> Episode:
    """One episode played slot by slot with scalars (docs/model.md section 2.3 and docs/mdp.md)."""
    channel = ChannelParams.from_config(scenario.channel)
    profile = scenario.profile()
    users = reference_users(scenario, seed, batch)
    resolution, power = reference_resources(scenario, users, start, seed, resources)
    alpha, horizon, n_users = scenario.slot_s, scenario.horizon_slots, len(users)
    payload = [8.0 * user.queries * float(profile.payload_bytes[j]) for user, j in zip(users, resolution)]
    remaining = list(payload)
    uplink: list[float | None] = [None] * n_users
    x, y, z = start
    slot = 0
    while slot < horizon and any(t is None for t in uplink):
        for n, user in enumerate(users):
            if uplink[n] is not None:
                continue
            dist, elevation = geometry(np.array([x, y, z]), np.array(user.position))
            gain = float(average_gain(dist, elevation, channel)) * reference_fading(channel, seed, slot * n_users + n)
            r = float(rate(power[n], gain, user.bandwidth_hz, channel.sigma2))
            if remaining[n] <= alpha * r:
                uplink[n] = alpha * slot + remaining[n] / r  # the partial last slot of eq. 11
                remaining[n] = 0.0
            else:
                remaining[n] -= alpha * r
        a = [min(max(float(v), -1.0), 1.0) for v in scripted_action(seed, slot)]
        scale = max(1.0, math.hypot(a[0], a[1]))
        step_xy = alpha * scenario.uav.max_speed_xy
        x = min(max(x + a[0] / scale * step_xy, scenario.area.x[0]), scenario.area.x[1])
        y = min(max(y + a[1] / scale * step_xy, scenario.area.y[0]), scenario.area.y[1])
        z = min(max(z + a[2] * alpha * scenario.uav.max_speed_z, scenario.uav.altitude[0]), scenario.uav.altitude[1])
        slot += 1
    finished = [t is not None for t in uplink]
    for n, user in enumerate(users):
        if uplink[n] is None:  # docs/model.md section 2.3: alpha T + d_n[T] / R_bar_n at the final position
            mean_gain = float(gain_at(np.array([x, y, z]), np.array(user.position), channel))
            ergodic = float(ergodic_rate(np.array(power[n]), np.array(mean_gain), user.bandwidth_hz, channel))
            uplink[n] = alpha * horizon + remaining[n] / ergodic
    processing = profile.processing_time(scenario.vlm.output_tokens)
    total = [t + float(processing[j]) + user.downlink_s for t, j, user in zip(uplink, resolution, users)]
    return Episode(max(total), [float(t) for t in uplink], finished, slot, (x, y, z))


def batched_episodes(
    scenario: Scenario,
    num_envs: int,
    seed: int,
    count: int,
    resources: str = "arpo",
    dtype: torch.dtype = torch.float64,
) -> dict[int, list]:
    """The first ``count`` episodes of every env, in order: env -> [EpisodeResults row, ...]."""
    env = BatchedUAVEnv(scenario, num_envs, seed=seed, resources=resources, record_trajectory=True, dtype=dtype)
    found: dict[int, list] = {e: [] for e in range(num_envs)}
    for _ in range(scenario.horizon_slots * count + 1):
        out = env.step(batched_actions(env))
        if out.episodes is not None:
            for row, e in enumerate(out.episodes.env_index.tolist()):
                found[e].append((out.episodes, row))
        if all(len(v) >= count for v in found.values()):
            return found
    raise AssertionError("episodes did not end within the horizon")


def assert_same(ep: Episode, results: object, row: int, rel: float = REL) -> None:
    assert results.latency_s[row].item() == pytest.approx(ep.latency_s, rel=rel)
    assert results.uplink_s[row].tolist() == pytest.approx(ep.uplink_s, rel=rel)
    assert results.finished[row].tolist() == ep.finished
    assert int(results.length[row]) == ep.length
    assert results.trajectory[row][-1].tolist() == pytest.approx(list(ep.end), rel=rel, abs=1e-9)


@pytest.mark.parametrize("fading", ["rayleigh", "rician", "none"])
@pytest.mark.parametrize("name", ["dist-i", "dist-ii"])
def test_batched_env_equals_reference_loop(name: str, fading: str) -> None:
    scenario = with_fading(load_scenario(name), fading)
    start = scenario.uav.start
    for e, runs in batched_episodes(scenario, num_envs=3, seed=11, count=2).items():
        for k, (results, row) in enumerate(runs):
            assert_same(reference_episode(scenario, 11 + e + 3 * k, start), results, row)


@pytest.mark.parametrize("fading", ["rayleigh", "rician", "none"])
def test_random_layout_and_random_resources_equal_reference(fading: str) -> None:
    scenario = with_fading(load_scenario("random"), fading)
    for resources in ("arpo", "random"):
        for e, runs in batched_episodes(scenario, num_envs=4, seed=5, count=2, resources=resources).items():
            for k, (results, row) in enumerate(runs):
                episode_seed = 5 + e + 4 * k
                assert int(results.seed[row]) == episode_seed
                ref_users = reference_users(scenario, episode_seed, 0)
                np.testing.assert_allclose(results.users[row].numpy(), [u.position for u in ref_users], rtol=1e-12)
                assert_same(
                    reference_episode(scenario, episode_seed, scenario.uav.start, resources=resources), results, row
                )


@pytest.mark.parametrize("fading", ["rayleigh", "none"])
def test_multi_batch_chains_batches_from_the_last_position(fading: str) -> None:
    """Batch b of env e has seed ``seed + e + b E``, its users, ARPO at the position where batch b-1 ended."""
    scenario = with_fading(load_scenario("multi-batch"), fading)
    num_envs, seed = 2, 3
    for e, runs in batched_episodes(scenario, num_envs, seed, count=4).items():
        start = scenario.uav.start
        for k, (results, row) in enumerate(runs):
            batch = k % 3
            start = scenario.uav.start if batch == 0 else start
            assert int(results.batch_index[row]) == batch
            ep = reference_episode(scenario, seed + e + num_envs * k, start, batch=batch)
            assert_same(ep, results, row)
            start = ep.end


def test_hover_without_fading_is_the_closed_form() -> None:
    """docs/model.md#23-uplink-iii-c-uplink-transmission-time with the UAV at its start and no fading: ``T_up = D /
    R``, ``T_total = T_up + T_proc + T_down``."""
    for name in ("dist-i", "dist-ii"):
        scenario = with_fading(load_scenario(name), "none")
        env = BatchedUAVEnv(scenario, 2, seed=0)
        users = users_to_arrays(scenario.users)
        channel = ChannelParams.from_config(scenario.channel)
        alloc = arpo(ResourceProblem.from_scenario(scenario), scenario.objective.zeta)
        profile = scenario.profile()
        payload = 8.0 * users.queries * profile.payload_bytes[alloc.resolution_index]
        r = rate(
            alloc.power_w,
            gain_at(np.array(scenario.uav.start)[None], users.position, channel),
            users.bandwidth_hz,
            channel.sigma2,
        )
        total = (
            payload / r + profile.processing_time(scenario.vlm.output_tokens)[alloc.resolution_index] + users.downlink_s
        )
        for _ in range(scenario.horizon_slots):
            out = env.step(torch.zeros(2, 3, dtype=torch.float64))
            if out.episodes is not None:
                break
        assert out.episodes is not None and len(out.episodes) == 2
        np.testing.assert_allclose(out.episodes.total_s.numpy(), np.stack([total, total]), rtol=1e-12)
        assert out.episodes.latency_s.tolist() == pytest.approx([alloc.tau_s] * 2, rel=1e-12)
        assert bool(out.episodes.finished.all())


@pytest.mark.parametrize("name", ["dist-i", "random"])
def test_results_do_not_depend_on_num_envs(name: str) -> None:
    """Episode ``seed + i`` is the same whether it runs in a batch of 8 or alone."""
    scenario = load_scenario(name)
    batch8 = batched_episodes(scenario, 8, seed=20, count=2)
    for i in (0, 3, 7):
        for k in range(2):
            alone = batched_episodes(scenario, 1, seed=20 + i + 8 * k, count=1)[0][0]
            big, row = batch8[i][k]
            small, small_row = alone
            for field in ("latency_s", "uplink_s", "total_s", "sum_power_w", "length"):
                assert getattr(big, field)[row].tolist() == pytest.approx(
                    getattr(small, field)[small_row].tolist(), rel=1e-12
                )
            np.testing.assert_allclose(big.trajectory[row].numpy(), small.trajectory[small_row].numpy(), rtol=1e-12)


finite_or_wild = st.floats(min_value=-50.0, max_value=50.0) | st.sampled_from([math.inf, -math.inf, 1e300, -1e300])


@settings(max_examples=examples(40), deadline=None)
@given(
    actions=st.lists(st.tuples(finite_or_wild, finite_or_wild, finite_or_wild), min_size=60, max_size=60),
    name=st.sampled_from(["dist-i", "multi-batch", "random"]),
)
def test_no_trajectory_breaks_c2_c4_or_leaves_the_area(actions: list[tuple[float, float, float]], name: str) -> None:
    scenario = load_scenario(name)
    env = BatchedUAVEnv(scenario, 2, seed=1)
    (x0, x1), (y0, y1), (h0, h1) = scenario.area.x, scenario.area.y, scenario.uav.altitude
    step_xy = scenario.slot_s * scenario.uav.max_speed_xy
    step_z = scenario.slot_s * scenario.uav.max_speed_z
    for a in actions:
        out = env.step(torch.tensor([a, a[::-1]], dtype=torch.float64))
        before, after = out.ctx.uav_before, out.ctx.uav_after
        assert torch.isfinite(after).all()
        assert ((after[:, 0] >= x0) & (after[:, 0] <= x1) & (after[:, 1] >= y0) & (after[:, 1] <= y1)).all()
        assert ((after[:, 2] >= h0) & (after[:, 2] <= h1)).all()  # C2
        assert ((after[:, :2] - before[:, :2]).norm(dim=1) <= step_xy * (1 + 1e-12)).all()  # C3
        assert ((after[:, 2] - before[:, 2]).abs() <= step_z * (1 + 1e-12)).all()  # C4
        assert torch.isfinite(out.obs).all() and torch.isfinite(out.reward).all()


@pytest.mark.parametrize("name", ["dist-i", "multi-batch", "random"])
def test_step_outputs_are_never_changed_afterwards(name: str) -> None:
    """Automatic resets must not write into tensors a returned RewardContext, obs or result refers to."""
    env = BatchedUAVEnv(
        load_scenario(name),
        6,
        seed=2,
        reward_fn=load_reward("risk_aware"),
        resources="random" if name == "dist-i" else "arpo",
    )
    kept, resets = [], 0
    for _ in range(120):
        out = env.step(batched_actions(env))
        resets += out.episodes is not None
        ctx = out.ctx  # consistent in itself, also in the envs that were reset in this step
        assert torch.equal(ctx.backlog_after, torch.where(ctx.finished, 0.0, ctx.backlog_before - ctx.bits_sent))
        torch.testing.assert_close(ctx.dist_before, (ctx.uav_before[:, None] - ctx.users).norm(dim=-1))
        torch.testing.assert_close(ctx.dist_after, (ctx.uav_after[:, None] - ctx.users).norm(dim=-1))
        assert torch.equal(out.terminated, ctx.finished.all(dim=1))
        tensors = [value for value in vars(out.ctx).values() if isinstance(value, torch.Tensor)]
        tensors += [out.obs, out.final_obs, out.reward, out.terminated, out.truncated]
        if out.episodes is not None:
            tensors += [value for value in vars(out.episodes).values() if isinstance(value, torch.Tensor)]
        kept.append([(t, t.clone()) for t in tensors])
    assert resets > 0
    for step in kept:
        for tensor, copy in step:
            assert torch.equal(tensor, copy)


def test_final_obs_is_the_terminal_observation() -> None:
    """At an automatic reset ``final_obs`` is the last slot's observation, ``obs`` the next episode's first."""
    scenario = load_scenario("dist-ii")
    env = BatchedUAVEnv(scenario, 3, seed=4)
    while True:
        out = env.step(batched_actions(env))
        if out.episodes is not None:
            break
    ended = (out.terminated | out.truncated).nonzero()[:, 0]
    fresh = BatchedUAVEnv(scenario, 1, seed=int(env.seed[ended[0]]))
    assert out.obs[ended[0]].tolist() == pytest.approx(fresh.reset()[0].tolist(), rel=1e-6)
    assert not torch.equal(out.final_obs[ended[0]], out.obs[ended[0]])
    assert torch.equal(out.final_obs[~(out.terminated | out.truncated)], out.obs[~(out.terminated | out.truncated)])
    backlog_feature = out.final_obs[ended[0], 6:-1:7]  # d_n / D_n of every user
    assert backlog_feature.tolist() == pytest.approx(
        (out.ctx.backlog_after[ended[0]] / out.ctx.payload[ended[0]]).tolist()
    )


@pytest.mark.parametrize("name", ["dist-i", "fleet-2"])
def test_final_obs_read_late_is_the_one_read_at_once(name: str) -> None:
    """``final_obs`` / ``final_state`` are assembled when first read: reading them steps later gives what an
    identical env gives when they are read in the step itself."""
    scenario = load_scenario(name)
    late, prompt = BatchedUAVEnv(scenario, 6, seed=2), BatchedUAVEnv(scenario, 6, seed=2)
    kept, read, generator = [], [], torch.Generator().manual_seed(0)
    for _ in range(3 * scenario.horizon_slots):
        action = 2.0 * torch.rand(6, late.num_uavs, 3, generator=generator, dtype=torch.float64) - 1.0
        out, ref = late.step(action), prompt.step(action)
        read.append((ref.final_obs.clone(), ref.final_state.clone(), ref.obs.clone()))
        kept.append(out)
    assert any(out.ended is not None for out in kept)
    for out, (final_obs, final_state, obs) in zip(kept, read):
        assert torch.equal(out.final_obs, final_obs) and torch.equal(out.final_state, final_state)
        assert torch.equal(out.obs, obs)


def test_float32_matches_float64() -> None:
    scenario = load_scenario("dist-i")
    single = batched_episodes(scenario, 4, seed=0, count=1, dtype=torch.float32)
    double = batched_episodes(scenario, 4, seed=0, count=1)
    for e in range(4):
        (a, i), (b, j) = single[e][0], double[e][0]
        assert a.latency_s.dtype == torch.float32
        assert float(a.latency_s[i]) == pytest.approx(float(b.latency_s[j]), rel=1e-4)


def splitmix64_uniform(seed: int, stream: int, index: int) -> float:
    """:func:`laenet.model.streams.uniform` on Python integers modulo 2**64 (SplitMix64's finaliser)."""
    mask = (1 << 64) - 1
    golden = 0x9E3779B97F4A7C15

    def mix(x: int) -> int:
        x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9 & mask
        x = (x ^ (x >> 27)) * 0x94D049BB133111EB & mask
        return x ^ (x >> 31)

    key = (mix((seed * golden + stream * 0x632BE59BD9B4E019) & mask) + index * golden) & mask
    return ((mix(key) >> 11) + 0.5) * 2.0**-53


def test_streams_are_splitmix64_on_unsigned_integers() -> None:
    seeds, index = torch.tensor([[0], [1], [123_456_789], [2**40 + 7]]), torch.arange(6)[None, :]
    values = streams.uniform(seeds, streams.FADING, index)
    for row, seed in enumerate(seeds[:, 0].tolist()):
        for i in range(6):
            assert float(values[row, i]) == splitmix64_uniform(seed, streams.FADING, i)
