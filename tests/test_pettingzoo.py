"""PettingZoo adapter of the batched core: PettingZoo's own API, seed and state checks, and equality with the
core stepped directly (fleet-2 and single-UAV scenarios)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test
from pettingzoo.test.state_test import test_parallel_env as check_parallel_state

from laenet.env.core import BatchedUAVEnv
from laenet.env.evaluation import evaluate_policy
from laenet.env.gym_env import UAVInferenceEnv
from laenet.env.pettingzoo import FleetParallelEnv, parallel_env
from laenet.model.rewards import RewardContext, load_reward
from laenet.model.scenario import load_scenario
from laenet.rl.config import PPOConfig
from laenet.rl.trainer import train


@pytest.mark.parametrize("scenario", ["fleet-2", "dist-i", "fleet-random"])
def test_parallel_api_test_passes(scenario: str) -> None:
    env = parallel_env(scenario=scenario)
    parallel_api_test(env, num_cycles=env.core.horizon + 5)
    assert env.possible_agents == [f"uav_{k}" for k in range(env.scenario.num_uavs)]


@pytest.mark.parametrize("scenario", ["fleet-2", "dist-ii"])
def test_seeded_episodes_are_deterministic(scenario: str) -> None:
    parallel_seed_test(lambda: parallel_env(scenario=scenario, reward="risk_aware"), num_cycles=20)


@pytest.mark.parametrize("scenario", ["fleet-2", "dist-i"])
def test_state_lies_in_the_state_space(scenario: str) -> None:
    env = parallel_env(scenario=scenario)
    check_parallel_state(env, seed=3)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=3)
    while env.agents:
        for agent, row in obs.items():
            assert env.observation_space(agent).contains(row), agent
        assert env.state_space.contains(env.state())
        obs, *_ = env.step({a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.agents})
    assert env.state_space.contains(env.state())


def test_the_adapter_plays_the_core_episodes() -> None:
    """Observations, rewards, ends and the episode outcome are those of the core stepped with the same joint
    actions; the next ``reset()`` is the following episode, which the core had already begun."""
    scenario = load_scenario("fleet-2")
    env = FleetParallelEnv(scenario, reward="bottleneck")
    k, rng = scenario.num_uavs, np.random.default_rng(1)
    for seed in (11, 12):
        core = BatchedUAVEnv(scenario, 1, seed=seed, reward_fn=load_reward("bottleneck"))
        obs, infos = env.reset(seed=11) if seed == 11 else env.reset()
        expected = core.reset(seed=seed).reshape(1, k, core.obs_dim)[0].numpy()
        assert infos["uav_0"]["episode_seed"] == seed
        np.testing.assert_array_equal(np.stack([obs[f"uav_{j}"] for j in range(k)]), expected)
        np.testing.assert_array_equal(env.state(), core.global_state[0].numpy())
        while env.agents:
            joint = rng.uniform(-1, 1, (k, 3))
            out = core.step(torch.as_tensor(joint[None]))
            obs, rewards, terminated, truncated, infos = env.step({f"uav_{j}": joint[j] for j in range(k)})
            np.testing.assert_array_equal(
                np.stack([obs[f"uav_{j}"] for j in range(k)]), out.final_obs.reshape(1, k, core.obs_dim)[0].numpy()
            )
            np.testing.assert_array_equal(env.state(), out.final_state[0].numpy())
            assert set(rewards.values()) == {float(out.reward[0])}
            assert set(terminated.values()) == {bool(out.terminated[0])}
            assert set(truncated.values()) == {bool(out.truncated[0])}
        assert out.episodes is not None and env.agents == []
        assert infos["uav_1"]["latency_s"] == float(out.episodes.latency_s[0])
        assert infos["uav_0"]["separation_violations"] == int(out.episodes.separation_violations[0])
        with pytest.raises(RuntimeError, match="reset"):
            env.step({})


def test_single_uav_is_the_gymnasium_env() -> None:
    """K = 1: one agent whose observations, rewards and outcome are those of ``UAVInferenceEnv``."""
    pz, gym = parallel_env(scenario="dist-ii", reward="risk_aware"), UAVInferenceEnv("dist-ii", reward="risk_aware")
    obs, _ = pz.reset(seed=5)
    first, _ = gym.reset(seed=5)
    assert pz.possible_agents == ["uav_0"] and pz.observation_space("uav_0") == gym.observation_space
    np.testing.assert_array_equal(obs["uav_0"], first)
    np.testing.assert_array_equal(pz.state(), first)
    rng = np.random.default_rng(2)
    while pz.agents:
        action = rng.uniform(-1, 1, 3).astype(np.float32)
        obs, rewards, terminated, truncated, infos = pz.step({"uav_0": action})
        g_obs, g_reward, g_terminated, g_truncated, g_info = gym.step(action)
        np.testing.assert_array_equal(obs["uav_0"], g_obs)
        assert (rewards["uav_0"], terminated["uav_0"], truncated["uav_0"]) == (g_reward, g_terminated, g_truncated)
    assert infos["uav_0"]["latency_s"] == g_info["latency_s"]


def per_uav_reward(ctx: RewardContext) -> torch.Tensor:
    """Minus each UAV's horizontal distance to the centre of the area: a reward per UAV, (E, K)."""
    return -ctx.fleet_after[..., :2].norm(dim=-1) / 1000.0


def test_rewards_per_uav_go_to_their_own_agent() -> None:
    env = parallel_env(scenario="fleet-2", reward=per_uav_reward)
    env.reset(seed=0)
    _, rewards, *_ = env.step({"uav_0": np.zeros(3, np.float32), "uav_1": np.zeros(3, np.float32)})
    starts = np.array([uav.start for uav in env.scenario.fleet])
    np.testing.assert_allclose([rewards["uav_0"], rewards["uav_1"]], -np.linalg.norm(starts[:, :2], axis=1) / 1000.0)


def test_bad_actions_are_refused() -> None:
    env = parallel_env(scenario="fleet-2")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="missing uav_1"):
        env.step({"uav_0": np.zeros(3)})
    with pytest.raises(ValueError, match="unknown uav_7"):
        env.step({"uav_0": np.zeros(3), "uav_1": np.zeros(3), "uav_7": np.zeros(3)})
    with pytest.raises(KeyError, match="no agent"):
        env.observation_space("uav_2")


def test_a_short_mappo_run_flies_through_the_adapter() -> None:
    """MAPPO (one actor shared by the UAVs, a centralised critic) trained for two iterations on fleet-2, then
    flown through the adapter, the actor applied to every agent's observation: the episode is the evaluator's
    episode of the same seed, to the last digit."""
    scenario = load_scenario("fleet-2")
    config = PPOConfig(
        total_steps=2 * 8 * 16,
        num_envs=8,
        num_steps=16,
        num_minibatches=2,
        update_epochs=2,
        eval_every=100,
        eval_episodes=2,
    )
    result = train(scenario, load_reward("bottleneck"), config, progress=False)
    assert result.history[-1]["iteration"] == 2
    expected = evaluate_policy(scenario, result.policy, episodes=1, seed=4)
    env = FleetParallelEnv(scenario)
    obs, _ = env.reset(seed=4)
    moves = []
    while env.agents:
        joint = result.policy.act(torch.as_tensor(np.stack([obs[a] for a in env.possible_agents]))[None], env.core)
        moves.append(joint[0].numpy())
        obs, _, _, _, infos = env.step(dict(zip(env.possible_agents, joint[0].numpy())))
    assert infos["uav_0"]["latency_s"] == expected.latency_s[0]
    assert infos["uav_0"]["separation_violations"] == expected.separation_violations[0]
    assert not np.array_equal(moves[0][0], moves[0][1])  # one actor, but each UAV acts on its own view
