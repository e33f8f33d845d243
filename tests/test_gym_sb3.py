"""Gymnasium and Stable-Baselines3 adapters of the batched core: API checks and equality with the core."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import laenet.env
from laenet.env.core import BatchedUAVEnv
from laenet.env.gym_env import ENV_ID, UAVInferenceEnv
from laenet.env.sb3 import SB3UAVVecEnv
from laenet.env.vector import UAVVectorEnv
from laenet.model.rewards import load_reward
from laenet.model.scenario import load_scenario

pytestmark = [
    pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value is"),
    pytest.mark.filterwarnings("ignore:.*Not able to test alternative render modes"),
]


def scripted_actions(steps: int, num_envs: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(steps, num_envs, 3)).astype(np.float32)


@pytest.mark.parametrize(
    ("scenario", "kwargs"),
    [
        ("dist-i", {}),
        ("dist-ii", {"render_mode": "ansi"}),
        ("multi-batch", {"render_mode": "rgb_array"}),
        ("random", {"fading": "rician", "reward": "risk_aware", "resources": "random"}),
    ],
)
def test_check_env_passes(scenario: str, kwargs: dict) -> None:
    env = UAVInferenceEnv(scenario, **kwargs)
    check_env(env)
    if env.render_mode is not None:
        env.reset(seed=0)
        env.step(env.action_space.sample())
        frame = env.render()
        assert isinstance(frame, str) if env.render_mode == "ansi" else frame.shape[-1] == 3


def test_registered_id_makes_the_env() -> None:
    env = gymnasium.make(ENV_ID, scenario="dist-ii", fading="none")
    assert isinstance(env.unwrapped, UAVInferenceEnv)
    assert env.unwrapped.scenario.channel.fading == "none"
    also = gymnasium.make(f"laenet.env:{ENV_ID}")
    assert also.unwrapped.scenario.name == "dist-i"
    laenet.env.register_envs()  # idempotent


def test_single_env_plays_the_core_episodes_and_returns_terminal_observations() -> None:
    """``reset(seed=s)`` plays episode s of the core, the step that ends it returns the terminal observation,
    and the following ``reset()`` is episode s + 1 (the one the core had already begun)."""
    scenario = load_scenario("dist-ii")
    env = UAVInferenceEnv(scenario)
    actions = scripted_actions(2 * scenario.horizon_slots, 1)
    for seed in (7, 8):
        core = BatchedUAVEnv(scenario, 1, seed=seed, reward_fn=load_reward("bottleneck"))
        obs, info = env.reset(seed=7) if seed == 7 else env.reset()
        assert info["episode_seed"] == seed
        np.testing.assert_array_equal(obs, core.reset(seed=seed)[0].numpy())
        for t in range(scenario.horizon_slots):
            out = core.step(torch.as_tensor(actions[t], dtype=torch.float64))
            obs, reward, terminated, truncated, info = env.step(actions[t][0])
            np.testing.assert_array_equal(obs, out.final_obs[0].numpy())
            assert reward == pytest.approx(float(out.reward[0]), rel=1e-12)
            assert (terminated, truncated) == (bool(out.terminated[0]), bool(out.truncated[0]))
            if terminated or truncated:
                break
        assert out.episodes is not None
        assert info["latency_s"] == pytest.approx(float(out.episodes.latency_s[0]), rel=1e-12)
        np.testing.assert_allclose(info["uplink_s"], out.episodes.uplink_s[0].numpy(), rtol=1e-12)
        assert set(info) >= {"uplink_s", "total_s", "finished", "latency_s", "unfinished", "episode_seed"}
        with pytest.raises(gymnasium.error.ResetNeeded):
            env.step(actions[0][0])


def test_single_env_reset_without_seed_is_deterministic_after_a_seeded_reset() -> None:
    env = UAVInferenceEnv("random")
    first = env.reset(seed=3)[0]
    env.step(np.zeros(3, dtype=np.float32))
    following = env.reset()[0]  # mid-episode: the next episode starts anyway
    assert env.episode_seed == 4
    np.testing.assert_array_equal(first, env.reset(seed=3)[0])
    np.testing.assert_array_equal(following, env.reset(seed=4)[0])


def test_vector_env_is_same_step_autoreset_over_the_core() -> None:
    scenario = load_scenario("dist-i")
    venv = UAVVectorEnv(scenario, num_envs=4)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    core = BatchedUAVEnv(scenario, 4, reward_fn=load_reward("bottleneck"))
    obs, info = venv.reset(seed=[10, 11, 12, 13])
    np.testing.assert_array_equal(obs, core.reset(seed=10).numpy())
    np.testing.assert_array_equal(info["episode_seed"], [10, 11, 12, 13])
    ended_any = False
    for actions in scripted_actions(60, 4):
        out = core.step(torch.as_tensor(actions, dtype=torch.float64))
        obs, rewards, terminations, truncations, infos = venv.step(actions)
        np.testing.assert_array_equal(obs, out.obs.numpy())
        np.testing.assert_array_equal(rewards, out.reward.numpy())
        ended = terminations | truncations
        if ended.any():
            ended_any = True
            np.testing.assert_array_equal(infos["_final_obs"], ended)
            np.testing.assert_array_equal(np.stack(infos["final_obs"][ended]), out.final_obs.numpy()[ended])
            assert all(o is None for o in infos["final_obs"][~ended])
            np.testing.assert_array_equal(infos["_latency_s"], ended)
            np.testing.assert_allclose(infos["latency_s"][ended], out.episodes.latency_s.numpy(), rtol=1e-12)
            assert infos["final_info"]["_latency_s"].tolist() == ended.tolist()
    assert ended_any
    with pytest.raises(ValueError, match="base"):
        venv.reset(seed=[1, 5, 2, 3])


def test_vector_env_equals_sync_vector_env_of_single_envs_until_the_first_reset() -> None:
    scenario = load_scenario("dist-ii")
    sync = SyncVectorEnv([lambda: UAVInferenceEnv(scenario) for _ in range(3)], autoreset_mode=AutoresetMode.SAME_STEP)
    venv = UAVVectorEnv(scenario, num_envs=3)
    obs_sync, _ = sync.reset(seed=5)
    obs_batch, _ = venv.reset(seed=5)
    np.testing.assert_array_equal(obs_sync, obs_batch)
    live = np.ones(3, dtype=bool)
    for actions in scripted_actions(scenario.horizon_slots, 3, seed=1):
        a, b = sync.step(actions), venv.step(actions)
        ended = a[2] | a[3]
        np.testing.assert_allclose(b[1][live], a[1][live], rtol=1e-12)
        np.testing.assert_array_equal(b[2][live], a[2][live])
        np.testing.assert_array_equal(b[3][live], a[3][live])
        playing = live & ~ended  # (ended ones begin different episodes: seed + 1 alone, seed + E in a batch)
        np.testing.assert_allclose(b[0][playing], a[0][playing], rtol=1e-6, atol=1e-7)  # float32, E=1 vs E=3
        live &= ~ended
        if not live.any():
            break
    assert not live.any()


def test_sb3_vec_env_api() -> None:
    scenario = load_scenario("dist-ii")
    venv = SB3UAVVecEnv(scenario, num_envs=3, seed=21)
    core = BatchedUAVEnv(scenario, 3, reward_fn=load_reward("bottleneck"))
    np.testing.assert_array_equal(venv.reset(), core.reset(seed=21).numpy())
    assert [info["episode_seed"] for info in venv.reset_infos] == [21, 22, 23]
    done_seen = False
    for actions in scripted_actions(60, 3):
        out = core.step(torch.as_tensor(actions, dtype=torch.float64))
        obs, rewards, dones, infos = venv.step(actions)
        np.testing.assert_array_equal(obs, out.obs.numpy())
        assert rewards.dtype == np.float32 and len(infos) == 3
        for i in np.flatnonzero(dones):
            done_seen = True
            np.testing.assert_array_equal(infos[i]["terminal_observation"], out.final_obs[i].numpy())
            assert infos[i]["TimeLimit.truncated"] == bool(out.truncated[i])
            assert infos[i]["episode"]["l"] == infos[i]["length"] and "latency_s" in infos[i]
        assert all("terminal_observation" not in infos[i] for i in np.flatnonzero(~dones))
    assert done_seen
    assert len(venv.get_attr("pos")) == 3 and venv.get_attr("pos", [1])[0].shape == (3,)
    assert venv.get_attr("horizon", [0, 2]) == [50, 50]
    assert venv.env_is_wrapped(gymnasium.Wrapper) == [False, False, False]
    venv.set_attr("reward_fn", load_reward("risk_aware"))
    assert venv.core.reward_fn is load_reward("risk_aware")
    with pytest.raises(ValueError, match="all envs"):
        venv.set_attr("reward_fn", None, indices=[0])
    assert venv.seed(100) == [100, 101, 102]
    venv.reset()
    assert venv.core.seed.tolist() == [100, 101, 102]


def test_sb3_ppo_trains_on_the_adapter() -> None:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sb3_check_env(UAVInferenceEnv("dist-i"))
    venv = SB3UAVVecEnv("dist-i", num_envs=8, seed=0)
    model = PPO("MlpPolicy", venv, n_steps=128, batch_size=256, n_epochs=2, seed=0, device="cpu")
    model.learn(total_timesteps=2048)
    assert model.num_timesteps >= 2048
    assert len(model.ep_info_buffer) > 0  # SB3 saw the episodes' info["episode"]
    action, _ = model.predict(venv.reset(), deterministic=True)
    assert action.shape == (8, 3)
