"""Fleets of K UAVs (docs/fleets.md#fleet-k-uavs-beyond-the-paper): the shipped scenarios, K = 1 written with ``uavs:``
bit for bit the single-UAV system, and the batched fleet environment against a plain per-episode loop."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from test_env import reference_fading, scripted_action, with_fading

from laenet.env.core import BatchedUAVEnv
from laenet.env.evaluation import evaluate_policy
from laenet.env.policies import GeometricHeuristicPolicy, HoverPolicy, RandomPolicy
from laenet.errors import LaenetError
from laenet.experiments.fleet import fleet_scenario
from laenet.model.channel import ChannelParams, average_gain, ergodic_rate, gain_at, geometry, rate
from laenet.model.rewards import load_reward, split_reward
from laenet.model.scenario import Scenario, load_scenario, users_to_arrays
from laenet.offline import OfflinePolicy, OptimiserSettings, latency_bound, plan_fleet
from laenet.optim.arpo import ResourceProblem, arpo
from laenet.optim.association import associate
from laenet.optim.resources import gh_path, path_rates

H = {"queries": 2, "min_accuracy": 0.67}
L = {"queries": 1, "min_accuracy": 0.60}


def as_fleet_of_one(scenario: Scenario) -> Scenario:
    """The same scenario written with ``uavs:`` (one entry giving every field) and a default ``uav:``."""
    data = scenario.model_dump()
    data["uavs"] = [dict(data["uav"])]
    data["uav"] = {"start": data["uav"]["start"]}  # only the start is needed for validation of `uav:` itself
    return Scenario.model_validate(data)


def fleet_actions(env: BatchedUAVEnv) -> torch.Tensor:
    """Reproducible joint actions ``(E, K, 3)`` of (episode seed, slot), partly outside [-1, 1]."""
    return torch.tensor(
        np.stack(
            [
                np.random.default_rng([int(s), int(t), 7]).uniform(-1.3, 1.3, (env.num_uavs, 3))
                for s, t in zip(env.seed, env.t)
            ]
        )
    )


# ------------------------------------------------------------------------------------------------ scenarios
def test_shipped_fleet_scenarios() -> None:
    two = load_scenario("fleet-2")
    assert two.num_uavs == 2 and [u.start for u in two.fleet] == [(-500.0, -500.0, 150.0), (500.0, -500.0, 150.0)]
    assert two.min_separation_m == 10.0 and two.association == "kmeans"
    want = [
        ((-400, 350), H),
        ((-250, 450), H),
        ((-350, -300), L),
        ((-200, -400), L),
        ((350, -300), H),
        ((200, -400), H),
        ((300, 400), L),
        ((400, 250), L),
    ]
    assert [(u.position, u.queries, u.min_accuracy) for u in two.users or ()] == [
        ((float(x), float(y), 0.0), d["queries"], d["min_accuracy"]) for (x, y), d in want
    ]
    rnd = load_scenario("fleet-random")
    assert (rnd.area.x, rnd.area.y) == ((-1000.0, 1000.0), (-1000.0, 1000.0))
    assert sorted(u.start for u in rnd.fleet) == sorted(
        (x, y, 150.0) for x in (-1000.0, 1000.0) for y in (-1000.0, 1000.0)
    )
    assert (rnd.layout, rnd.num_users, rnd.high_demand_fraction, rnd.horizon_slots) == ("random", 16, 0.5, 80)


def test_fleet_fields_default_to_uav() -> None:
    data = load_scenario("fleet-2").model_dump()
    data["uav"] = {**data["uav"], "altitude": (60.0, 250.0), "max_speed_xy": 50.0}
    data["uavs"] = [{"start": (0.0, 0.0, 100.0)}, {"start": (10.0, 0.0, 280.0), "altitude": (80.0, 290.0)}]
    fleet = Scenario.model_validate(data).fleet
    assert fleet[0].altitude == (60.0, 250.0) and fleet[0].max_speed_xy == 50.0
    assert fleet[1].altitude == (80.0, 290.0) and fleet[1].max_speed_xy == 50.0 and fleet[1].max_speed_z == 20.0
    assert load_scenario("dist-i").fleet == (load_scenario("dist-i").uav,)


# ------------------------------------------------------------------------------------ K = 1 is the single UAV
def _run(env: BatchedUAVEnv, steps: int, joint: bool) -> list[Any]:
    torch.manual_seed(0)
    outputs = [env.reset(seed=5).clone()]
    for _ in range(steps):
        action = torch.tensor(np.stack([scripted_action(int(s), int(t)) for s, t in zip(env.seed, env.t)]))
        out = env.step(action[:, None, :] if joint else action)
        outputs.append(out)
    return outputs


@pytest.mark.parametrize("name", ["dist-i", "dist-ii", "random", "multi-batch"])
@pytest.mark.parametrize("resources", ["arpo", "random"])
def test_one_uav_written_as_a_fleet_is_bit_for_bit_the_single_uav(name: str, resources: str) -> None:
    single = load_scenario(name)
    fleet = as_fleet_of_one(single)
    assert fleet.num_uavs == 1 and fleet.uavs is not None
    for reward in ("bottleneck", "risk_aware"):
        envs = [
            BatchedUAVEnv(
                sc,
                5,
                seed=5,
                reward_fn=load_reward(reward),
                resources=resources,  # type: ignore[arg-type]
                record_trajectory=True,
            )
            for sc in (single, fleet, single)
        ]
        runs = [_run(env, 3 * single.horizon_slots // 2 + 7, joint) for env, joint in zip(envs, (False, False, True))]
        assert envs[1].obs_dim == 7 * single.num_users_per_episode + 1 == envs[1].state_dim
        ended = 0
        for first, *others in zip(*runs):
            for other in others:
                if isinstance(first, torch.Tensor):
                    assert first.shape == (5, envs[0].obs_dim) and torch.equal(first, other)
                    continue
                for field in ("obs", "reward", "terminated", "truncated", "final_obs", "state"):
                    assert torch.equal(getattr(first, field), getattr(other, field)), field
                assert first.components.keys() == other.components.keys()
                assert all(torch.equal(first.components[k], other.components[k]) for k in first.components)
                for field in ("uav_before", "uav_after", "dist_before", "dist_after", "rate", "backlog_after"):
                    assert torch.equal(getattr(first.ctx, field), getattr(other.ctx, field)), field
                assert (first.episodes is None) == (other.episodes is None)
                if first.episodes is not None:
                    ended += len(first.episodes)
                    for field in (
                        "latency_s",
                        "uplink_s",
                        "total_s",
                        "objective",
                        "power_w",
                        "resolution_index",
                        "length",
                        "seed",
                        "batch_index",
                    ):
                        assert torch.equal(getattr(first.episodes, field), getattr(other.episodes, field)), field
                    assert all(
                        torch.equal(a, b)
                        for a, b in zip(
                            first.episodes.trajectory,  # type: ignore[arg-type]
                            other.episodes.trajectory,
                        )
                    )  # type: ignore[arg-type]
                    assert int(other.episodes.separation_violations.sum()) == 0
        assert ended >= 5


def test_one_uav_rejects_wrong_action_shapes() -> None:
    env = BatchedUAVEnv(load_scenario("dist-i"), 2)
    with pytest.raises(ValueError, match=r"\(2, 3\) or \(2, 1, 3\)"):
        env.step(torch.zeros(2, 2, 3))
    fleet = BatchedUAVEnv(load_scenario("fleet-2"), 2)
    with pytest.raises(ValueError, match=r"\(2, 2, 3\)"):
        fleet.step(torch.zeros(2, 3))


# ------------------------------------------------------------------------------- the fleet against a loop
def crowded_fleet(fading: str = "rayleigh") -> Scenario:
    """Three UAVs, two starting 30 m apart with a 60 m separation rule, different altitude ranges and speeds."""
    data = load_scenario("fleet-2").model_dump()
    data["uavs"] = [
        {"start": (-300.0, -300.0, 150.0)},
        {"start": (-270.0, -300.0, 150.0), "altitude": (80.0, 200.0), "max_speed_xy": 60.0},
        {"start": (400.0, 400.0, 250.0), "max_speed_z": 10.0},
    ]
    data["min_separation_m"] = 60.0
    data["horizon_slots"] = 30
    return with_fading(Scenario.model_validate(data), fading)


def reference_fleet_episode(scenario: Scenario, seed: int) -> dict[str, Any]:
    """One fleet episode with scalars: the association of :mod:`laenet.optim.association`, ARPO with every user's gain
    from its serving UAV's start, each user's channel from its serving UAV, per-UAV moves and clipping, and one
    separation violation per pair and slot closer than ``min_separation_m`` after the move."""
    channel = ChannelParams.from_config(scenario.channel)
    profile = scenario.profile()
    users = list(scenario.fixed_user_sets[0])
    arrays = users_to_arrays(users)
    fleet = scenario.fleet
    starts = np.array([u.start for u in fleet])
    feasible = profile.feasible(arrays.min_accuracy)
    demand = profile.payload_bits(arrays.queries)[np.arange(len(users)), feasible.argmax(axis=1)]
    serving = associate(
        scenario.association, arrays.position[None], demand[None], starts[None], np.zeros(1, dtype=np.int64)
    )[0].tolist()
    problem = ResourceProblem.at_pose(arrays, profile, scenario.vlm.output_tokens, channel, starts[0])
    gains = np.array(
        [float(gain_at(starts[serving[n]][None], arrays.position[n : n + 1], channel)[0]) for n in range(len(users))]
    )
    alloc = arpo(dataclasses.replace(problem, gain=gains), scenario.objective.zeta)
    resolution, power = alloc.resolution_index.tolist(), alloc.power_w.tolist()
    payload = [8.0 * u.queries * float(profile.payload_bytes[j]) for u, j in zip(users, resolution)]
    remaining, uplink = list(payload), [None] * len(users)
    pos = [list(s) for s in starts]
    alpha, horizon, slot, violations = scenario.slot_s, scenario.horizon_slots, 0, 0
    while slot < horizon and any(t is None for t in uplink):
        for n, user in enumerate(users):
            if uplink[n] is not None:
                continue
            dist, elevation = geometry(np.array(pos[serving[n]]), np.array(user.position))
            fading = reference_fading(channel, seed, slot * len(users) + n)
            gain = float(average_gain(dist, elevation, channel)) * fading
            r = float(rate(power[n], gain, user.bandwidth_hz, channel.sigma2))
            if remaining[n] <= alpha * r:
                uplink[n], remaining[n] = alpha * slot + remaining[n] / r, 0.0
            else:
                remaining[n] -= alpha * r
        actions = np.random.default_rng([seed, slot, 7]).uniform(-1.3, 1.3, (len(fleet), 3))
        for k, uav in enumerate(fleet):
            a = [min(max(float(v), -1.0), 1.0) for v in actions[k]]
            scale = max(1.0, math.hypot(a[0], a[1]))
            x, y, z = pos[k]
            x = min(max(x + a[0] / scale * alpha * uav.max_speed_xy, scenario.area.x[0]), scenario.area.x[1])
            y = min(max(y + a[1] / scale * alpha * uav.max_speed_xy, scenario.area.y[0]), scenario.area.y[1])
            z = min(max(z + a[2] * alpha * uav.max_speed_z, uav.altitude[0]), uav.altitude[1])
            pos[k] = [x, y, z]
        violations += sum(
            math.dist(pos[i], pos[j]) < scenario.min_separation_m
            for i in range(len(fleet))
            for j in range(i + 1, len(fleet))
        )
        slot += 1
    for n, user in enumerate(users):
        if uplink[n] is None:
            mean_gain = float(gain_at(np.array(pos[serving[n]]), np.array(user.position), channel))
            uplink[n] = alpha * horizon + remaining[n] / float(
                ergodic_rate(np.array(power[n]), np.array(mean_gain), user.bandwidth_hz, channel)
            )
    processing = profile.processing_time(scenario.vlm.output_tokens)
    total = [t + float(processing[j]) + u.downlink_s for t, j, u in zip(uplink, resolution, users)]
    per_uav = [max([total[n] for n in range(len(users)) if serving[n] == k], default=0.0) for k in range(len(fleet))]
    return {
        "latency": max(total),
        "uplink": uplink,
        "length": slot,
        "end": pos,
        "violations": violations,
        "serving": serving,
        "resolution": resolution,
        "power": power,
        "per_uav": per_uav,
    }


@pytest.mark.parametrize("fading", ["rayleigh", "none"])
def test_fleet_env_equals_reference_loop(fading: str) -> None:
    scenario = crowded_fleet(fading)
    env = BatchedUAVEnv(scenario, 3, seed=40, record_trajectory=True)
    found: dict[int, list[tuple[Any, int]]] = {e: [] for e in range(3)}
    total_violations = 0
    for _ in range(2 * scenario.horizon_slots + 1):
        out = env.step(fleet_actions(env))
        if out.episodes is not None:
            for row, e in enumerate(out.episodes.env_index.tolist()):
                found[e].append((out.episodes, row))
    for e, runs in found.items():
        for i, (res, row) in enumerate(runs[:2]):
            ref = reference_fleet_episode(scenario, 40 + e + 3 * i)
            assert res.serving[row].tolist() == ref["serving"]
            assert res.resolution_index[row].tolist() == ref["resolution"]
            assert res.power_w[row].tolist() == pytest.approx(ref["power"], rel=1e-12)
            assert res.latency_s[row].item() == pytest.approx(ref["latency"], rel=1e-9)
            assert res.uplink_s[row].tolist() == pytest.approx(ref["uplink"], rel=1e-9)
            assert int(res.length[row]) == ref["length"]
            assert int(res.separation_violations[row]) == ref["violations"]
            assert res.uav_latency_s[row].tolist() == pytest.approx(ref["per_uav"], rel=1e-9)
            assert res.uav_users[row].tolist() == [ref["serving"].count(k) for k in range(3)]
            np.testing.assert_allclose(res.trajectory[row][-1].numpy(), ref["end"], rtol=1e-12, atol=1e-9)
            total_violations += ref["violations"]
    assert total_violations > 0  # the crowded start makes the separation rule bite
    assert len(set(found[0][0][0].serving[found[0][0][1]].tolist())) > 1  # users are split between the UAVs


def test_fleet_observation_state_and_context() -> None:
    scenario = crowded_fleet()
    env = BatchedUAVEnv(scenario, 4, seed=1, reward_fn=load_reward("bottleneck"))
    n, k = env.num_users, env.num_uavs
    assert (env.obs_dim, env.state_dim) == (8 * n + 3 * (k - 1) + 1, (7 + k) * n + 3 * k + 1)
    for _ in range(5):
        out = env.step(fleet_actions(env))
    ctx, fleet_pos = out.ctx, env.fleet_pos.clone()
    assert ctx.uav_before.shape == ctx.uav_after.shape == ctx.fleet_after.shape == (4, k, 3)
    assert torch.equal(ctx.uav_after, fleet_pos)
    serving_pos = fleet_pos.gather(1, env.serving[..., None].expand(4, n, 3))
    torch.testing.assert_close(ctx.dist_after, (serving_pos - ctx.users).norm(dim=-1))
    torch.testing.assert_close(ctx.uav_gap, torch.cdist(fleet_pos, fleet_pos))
    pairs = sum((ctx.uav_gap[:, i, j] < scenario.min_separation_m).long() for i in range(k) for j in range(i + 1, k))
    assert torch.equal(ctx.separation_violations, pairs)
    assert torch.equal(out.reward, -ctx.backlog_after.max(dim=-1).values / 1e6 - pairs.double())
    size = scenario.area.size
    gain_db = ((10 * torch.log10(env.gain) - env.channel.reference_gain_db()) / 10).float()
    for u in range(k):
        scale = torch.tensor([size, size, env.fleet[u].altitude[1]], dtype=torch.float64)
        per_user = out.obs[:, u, : 8 * n].view(4, n, 8)
        torch.testing.assert_close(per_user[..., :3], ((fleet_pos[:, u, None] - ctx.users) / scale).float())
        torch.testing.assert_close(per_user[..., 5], gain_db, rtol=1e-5, atol=1e-5)
        assert torch.equal(per_user[..., 7], (env.serving == u).float())
        others = [j for j in range(k) if j != u]
        torch.testing.assert_close(
            out.obs[:, u, 8 * n : -1].view(4, k - 1, 3),
            ((fleet_pos[:, others] - fleet_pos[:, u, None]) / scale).float(),
        )
        assert torch.equal(out.obs[:, u, -1], (env.t / scenario.horizon_slots).float())
    state = out.state[:, : (7 + k) * n].view(4, n, 7 + k)
    scale = torch.tensor([[size, size, uav.altitude[1]] for uav in env.fleet], dtype=torch.float64)
    torch.testing.assert_close(state[..., :3], ((serving_pos - ctx.users) / scale[env.serving]).float())
    assert torch.equal(state[..., 7:], torch.nn.functional.one_hot(env.serving, k).float())
    torch.testing.assert_close(out.state[:, (7 + k) * n : -1], (fleet_pos / scale).reshape(4, 3 * k).float())
    assert torch.equal(out.state, env.global_state)


def test_rewards_per_uav_and_the_separation_penalty() -> None:
    env = BatchedUAVEnv(crowded_fleet(), 3, seed=2, reward_fn=lambda ctx: -ctx.uav_gap.sum(-1))
    out = env.step(fleet_actions(env))
    assert out.reward.shape == (3, 3)
    with pytest.raises(LaenetError, match=r"expected \(3,\) or \(3, 3\)"):
        split_reward(torch.zeros(3, 4), 3, num_uavs=3)
    with pytest.raises(LaenetError, match=r"expected \(3,\)$"):
        split_reward(torch.zeros(3, 1), 3)
    for name in ("bottleneck", "risk_aware"):
        doubled = BatchedUAVEnv(
            crowded_fleet().with_updates(separation_penalty=3.0), 3, seed=2, reward_fn=load_reward(name)
        )
        base = BatchedUAVEnv(crowded_fleet(), 3, seed=2, reward_fn=load_reward(name))
        for _ in range(4):
            action = fleet_actions(base)
            a, b = base.step(action), doubled.step(action)
            torch.testing.assert_close(b.reward - a.reward, -2.0 * a.ctx.separation_violations.double())
            assert torch.equal(a.components["separation"], -a.ctx.separation_violations.double())
            assert b.ctx.separation_penalty == 3.0


def test_uav_bottleneck_gives_each_uav_its_own_users_worst_backlog_and_its_violations() -> None:
    scenario = crowded_fleet().with_updates(separation_penalty=2.5)
    env = BatchedUAVEnv(scenario, 3, seed=2, reward_fn=load_reward("uav_bottleneck"))
    obs, violations = env.reset(), 0
    for slot in range(6):  # hovering, UAVs 0 and 1 are 30 m apart under the 60 m rule
        out = env.step(fleet_actions(env) if slot % 2 else HoverPolicy().act(obs, env))
        obs, ctx = out.obs, out.ctx
        violations += int(ctx.separation_violations.sum())
        assert out.reward.shape == (3, 3)
        for e in range(3):
            for k in range(3):
                mine = [float(ctx.backlog_after[e, n]) for n in range(env.num_users) if int(ctx.serving[e, n]) == k]
                near = sum(float(ctx.uav_gap[e, k, j]) < 60.0 for j in range(3) if j != k)
                expected = -max(mine, default=0.0) / 1e6 - 2.5 * near
                assert float(out.reward[e, k]) == pytest.approx(expected, rel=1e-12, abs=1e-12)
        team = load_reward("bottleneck")(ctx)[1]["max_backlog"]
        torch.testing.assert_close(out.components["max_backlog"].amin(dim=1), team)  # the team's worst UAV
        assert torch.equal(-out.components["separation"].sum(dim=1) / 2.5, 2 * ctx.separation_violations.double())
    assert violations > 0
    single = BatchedUAVEnv(load_scenario("dist-i"), 2, seed=0, reward_fn=load_reward("uav_bottleneck"))
    action = torch.zeros(2, 3, dtype=torch.float64)
    expected = BatchedUAVEnv(load_scenario("dist-i"), 2, seed=0, reward_fn=load_reward("bottleneck")).step(action)
    assert torch.equal(single.step(action).reward, expected.reward)  # one UAV: the bottleneck reward


def test_the_ablation_s_uplink_time_rewards_sum_to_the_episode_s_upload_times() -> None:
    # benchmarks/fleet_rewards.py: -1 per slot while some user uploads, the used part of the last slot
    rewards = Path(__file__).parents[1] / "benchmarks" / "fleet_rewards.py"
    scenario = fleet_scenario(3, 10)
    team_env, uav_env = (
        BatchedUAVEnv(scenario, 4, seed=5, reward_fn=load_reward(f"{rewards}:{name}"))
        for name in ("uplink_time", "uplink_time_per_uav")
    )
    team, per_uav, ended = torch.zeros(4, dtype=torch.float64), torch.zeros(4, 3, dtype=torch.float64), []
    obs = team_env.reset()
    uav_env.reset()
    while len(ended) < 4:
        action = GeometricHeuristicPolicy(scenario).act(obs, team_env)
        a, b = team_env.step(action), uav_env.step(action)
        obs, team, per_uav = a.obs, team + a.reward, per_uav + b.reward
        done = a.episodes
        if done is not None:
            for i, e in enumerate(done.env_index.tolist()):
                assert bool(done.finished[i].all()) and int(done.separation_violations[i]) == 0
                uplink = done.uplink_s[i] / scenario.slot_s
                own = [
                    float(uplink[done.serving[i] == k].max()) if (done.serving[i] == k).any() else 0.0 for k in range(3)
                ]
                assert float(team[e]) == pytest.approx(-float(uplink.max()), rel=1e-9)
                np.testing.assert_allclose(per_uav[e].numpy(), -np.array(own), rtol=1e-9)
                ended.append(e)
                team[e], per_uav[e] = 0.0, 0.0


# ------------------------------------------------------------------------------------ baselines, evaluator
def first_uav_only(scenario: Scenario) -> Scenario:
    data = scenario.model_dump()
    data["uavs"] = data["uavs"][:1]
    return Scenario.model_validate(data)


def test_gh_flies_each_uav_to_its_own_users_and_idle_uavs_hover() -> None:
    scenario = load_scenario("fleet-2")
    env = BatchedUAVEnv(scenario, 2)
    action = GeometricHeuristicPolicy(scenario).act(env.reset(), env)
    users = np.array([u.position for u in scenario.users or ()])
    for k in range(2):
        mine = users[env.serving[0].numpy() == k]
        offset = mine[:, :2].mean(axis=0) - np.array(scenario.fleet[k].start[:2])
        np.testing.assert_allclose(action[0, k, :2].numpy(), offset / np.linalg.norm(offset), rtol=1e-12)
        assert float(action[0, k, 2]) == -1.0  # (50 - 150) / 20 is beyond full descent speed
    data = scenario.model_dump()
    data["association"] = [0] * 8
    lonely = Scenario.model_validate(data)
    env = BatchedUAVEnv(lonely, 2)
    action = GeometricHeuristicPolicy(lonely).act(env.reset(), env)
    assert torch.equal(action[:, 1], torch.zeros(2, 3, dtype=torch.float64))
    centre = users[:, :2].mean(axis=0) - np.array(scenario.fleet[0].start[:2])
    np.testing.assert_allclose(action[0, 0, :2].numpy(), centre / np.linalg.norm(centre), rtol=1e-12)


def test_rp_and_hover_for_a_fleet() -> None:
    env = BatchedUAVEnv(load_scenario("fleet-random"), 3, resources="random")
    rp = RandomPolicy().act(env.reset(), env)
    assert rp.shape == (3, 4, 3) and bool((rp.abs() <= 1).all())
    assert len({tuple(row.tolist()) for row in rp.reshape(-1, 3)}) == 12  # independent per UAV and episode
    assert torch.equal(HoverPolicy().act(env.reset(), env), torch.zeros(3, 4, 3, dtype=torch.float64))


def test_two_uavs_beat_the_first_alone_with_gh_on_fleet_2() -> None:
    scenario = load_scenario("fleet-2")
    both = evaluate_policy(scenario, GeometricHeuristicPolicy(scenario), episodes=30, seed=0)
    alone_scenario = first_uav_only(scenario)
    alone = evaluate_policy(alone_scenario, GeometricHeuristicPolicy(alone_scenario), episodes=30, seed=0)
    assert both.latency_mean_s + both.latency_ci95_s < alone.latency_mean_s - alone.latency_ci95_s
    summary = both.summary()
    assert summary["num_uavs"] == 2 and summary["separation_violations"] == 0
    assert [u["users_mean"] for u in summary["per_uav"]] == both.uav_users.mean(axis=0).tolist()
    assert sum(u["users_mean"] for u in summary["per_uav"]) == 8.0
    assert max(u["latency_mean_s"] for u in summary["per_uav"]) == pytest.approx(both.latency_mean_s, rel=1e-12)
    assert np.array(summary["trajectory"]).shape[1:] == (2, 3)
    assert all(u["distance_mean_m"] > 100 for u in summary["per_uav"])
    assert alone.summary()["per_uav"][0]["users_mean"] == 8.0


def test_separation_violations_are_reported_by_the_evaluator() -> None:
    """Hovering UAVs 30 m apart under a 60 m rule: one violation in every slot of every episode."""
    scenario = crowded_fleet()
    env = BatchedUAVEnv(scenario, 3, seed=0)
    obs, lengths, violations = env.reset(), [], []
    while len(lengths) < 3:
        out = env.step(HoverPolicy().act(obs, env))
        obs = out.obs
        if out.episodes is not None:
            lengths += out.episodes.length.tolist()
            violations += out.episodes.separation_violations.tolist()
    assert violations == lengths and min(lengths) > 0
    result = evaluate_policy(scenario, HoverPolicy(scenario), episodes=3, seed=0)
    assert sorted(result.separation_violations.tolist()) == sorted(lengths[:3])
    assert result.summary()["separation_violations"] == sum(lengths[:3])


def test_single_uav_adapters_refuse_a_fleet_and_point_to_pettingzoo() -> None:
    import gymnasium

    from laenet.env.sb3 import SB3UAVVecEnv
    from laenet.env.vector import UAVVectorEnv

    for make in (
        lambda: gymnasium.make("laenet/UAVInference-v0", scenario="fleet-2"),
        lambda: SB3UAVVecEnv("fleet-2", num_envs=2),
        lambda: UAVVectorEnv("fleet-random", num_envs=2),
    ):
        with pytest.raises(LaenetError, match=r"fleet of \d; use the PettingZoo adapter laenet\.env\.pettingzoo"):
            make()
    one = as_fleet_of_one(load_scenario("dist-i"))
    env = gymnasium.make("laenet/UAVInference-v0", scenario=one)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (29,)


# ------------------------------------------------------------------------------------ offline plan, bound
def test_fleet_bound_holds_for_every_method_and_sample() -> None:
    for scenario in (load_scenario("fleet-2"), crowded_fleet()):
        bound = latency_bound(scenario, 12, seed=3)
        for policy in (GeometricHeuristicPolicy(scenario), HoverPolicy(scenario), RandomPolicy()):
            result = evaluate_policy(scenario, policy, episodes=12, seed=3)
            assert (bound <= result.latency_s).all()
    alone = latency_bound(first_uav_only(load_scenario("fleet-2")), 12, seed=3)
    assert not np.array_equal(alone, latency_bound(load_scenario("fleet-2"), 12, seed=3))


def converging_fleet() -> Scenario:
    """Two UAVs 600 m apart, each serving one of two users 10 m apart under a 60 m rule: apart, each would end
    right above its own user."""
    data = load_scenario("fleet-2").model_dump()
    far = {"queries": 2, "min_accuracy": 0.67, "bandwidth_hz": 1e6, "max_power_w": 0.1, "downlink_s": 0.1}
    data.update(
        uavs=[{"start": (-300.0, 0.0, 150.0)}, {"start": (300.0, 0.0, 150.0)}],
        association=[0, 1],
        users=[{"position": (-5.0, 0.0, 0.0), **far}, {"position": (5.0, 0.0, 0.0), **far}],
        min_separation_m=60.0,
        horizon_slots=30,
        channel={**data["channel"], "fading": "none"},
    )
    return Scenario.model_validate(data)


def test_fleet_offline_plan_replays_in_the_env_and_refines_the_separation() -> None:
    scenario = converging_fleet()
    settings = OptimiserSettings(iterations=40)
    plan = plan_fleet(scenario, scenario.users or (), settings)
    assert plan.positions.shape == (scenario.horizon_slots + 1, 2, 3) and plan.actions.shape[1:] == (2, 3)
    before, after = (int(v) for v in re.search(r"refinement \((\d+) -> (\d+) violations\)", plan.start_name).groups())
    assert after == plan.separation_violations and after < before
    policy = OfflinePolicy([plan], 0.0)
    result = evaluate_policy(scenario, policy, episodes=1, seed=0)
    np.testing.assert_allclose(result.trajectory, plan.positions[: len(result.trajectory)].numpy(), atol=1e-9)
    assert int(result.separation_violations[0]) == plan.separation_violations
    assert result.latency_s[0] == pytest.approx(plan.planned_latency_s, rel=1e-6)  # no fading: the plan's own


def test_path_aware_resources_for_a_fleet() -> None:
    scenario = load_scenario("fleet-2").with_updates(objective={"zeta": 500.0})
    arrays = users_to_arrays(scenario.users or ())
    users = {name: value[None] for name, value in vars(arrays).items()}
    starts = np.array([[u.start for u in scenario.fleet]])
    serving = BatchedUAVEnv(scenario, 1).serving.numpy()
    path = gh_path(scenario, users["position"], starts, serving=serving)
    assert path.shape == (1, scenario.horizon_slots + 1, 2, 3)
    for k in range(2):
        centroid = arrays.position[serving[0] == k, :2].mean(axis=0)
        np.testing.assert_allclose(path[0, -1, k], [*centroid, scenario.fleet[k].altitude[0]], atol=1e-9)
    rates = path_rates(scenario, {**users, "serving": serving}, path)
    channel = ChannelParams.from_config(scenario.channel)
    for n in range(arrays.n):
        for t in (0, 3, scenario.horizon_slots):
            gain = float(gain_at(path[0, t, serving[0, n]][None], arrays.position[n : n + 1], channel)[0])
            got = rates.slot_gain[0, n, t] if t < scenario.horizon_slots else rates.tail_gain[0, n]
            assert got == pytest.approx(gain, rel=1e-12)
    calm = scenario.with_updates(channel={**scenario.channel.model_dump(), "fading": "none"})
    objective = {
        mode: evaluate_policy(
            calm.with_resources(mode), GeometricHeuristicPolicy(calm.with_resources(mode)), episodes=1, seed=0
        ).objective[0]
        for mode in ("start", "path")
    }
    assert objective["path"] < objective["start"]  # (r, P) for the path gh flies beat those of the start


def test_fleet_batches_continue_from_where_every_uav_ended() -> None:
    data = load_scenario("multi-batch").model_dump()
    data["uavs"] = [{"start": (-500.0, -500.0, 150.0)}, {"start": (500.0, 500.0, 150.0)}]
    data["association"] = "nearest"
    scenario = Scenario.model_validate(data)
    env = BatchedUAVEnv(scenario, 2, seed=0, record_trajectory=True)
    runs: dict[int, list[Any]] = {0: [], 1: []}
    for _ in range(4 * scenario.horizon_slots):
        out = env.step(fleet_actions(env))
        if out.episodes is not None:
            for row, e in enumerate(out.episodes.env_index.tolist()):
                runs[e].append((out.episodes.trajectory[row], out.episodes.serving[row], out.episodes.users[row]))
        if min(len(r) for r in runs.values()) >= 3:
            break
    for episodes in runs.values():
        for (path, _, _), (next_path, serving, users) in zip(episodes, episodes[1:3]):
            assert torch.equal(next_path[0], path[-1])  # the next batch starts where every UAV ended
            nearest = (users[:, None, :] - path[-1][None]).norm(dim=-1).argmin(dim=1)
            assert torch.equal(serving, nearest)  # and is associated from there
