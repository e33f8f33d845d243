"""TorchRL adapter of the batched core: TorchRL's own spec check, bitwise equality with the core stepped
directly across automatic resets, laenet's episode seeds, and TorchRL's PPO trained on it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("torchrl", reason="the optional torchrl extra is not installed")

from tensordict import TensorDict  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from laenet.env.core import BatchedUAVEnv  # noqa: E402
from laenet.env.evaluation import evaluate_policy  # noqa: E402
from laenet.env.torchrl import GROUP, TorchRLPolicy, make_env  # noqa: E402
from laenet.model.rewards import load_reward  # noqa: E402
from laenet.model.scenario import load_scenario  # noqa: E402
from laenet.rl.methods import make_policy  # noqa: E402
from laenet.rl.torchrl_ppo import TorchRLPPOConfig, train_ppo  # noqa: E402


@pytest.mark.parametrize("scenario", ["dist-i", "fleet-2", "fleet-random"])
def test_check_env_specs_passes(scenario: str) -> None:
    env = make_env(scenario, num_envs=6, seed=3)
    check_env_specs(env, seed=3)
    k = env.core.num_uavs
    if k > 1:
        assert env.full_observation_spec[GROUP, "observation"].shape == (6, k, env.core.obs_dim)
        assert env.full_observation_spec["state"].shape == (6, env.core.state_dim)
        assert env.full_action_spec[GROUP, "action"].shape == (6, k, 3)
        assert env.full_reward_spec[GROUP, "reward"].shape == (6, k, 1)
        assert env.full_done_spec[GROUP, "done"].shape == (6, k, 1)
    else:
        assert env.full_observation_spec["observation"].shape == (6, env.core.obs_dim)
    assert env.full_done_spec["done"].shape == (6, 1)


class ActionBank(torch.nn.Module):
    """Replays fixed random actions ``(steps, E, ...)``, one per call, whatever it observes."""

    def __init__(self, actions: torch.Tensor) -> None:
        super().__init__()
        self.actions, self.calls = actions, 0

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return self.actions[self.calls - 1]


@pytest.mark.parametrize("scenario", ["dist-ii", "fleet-2", "fleet-random"])
def test_rollout_is_the_core_bitwise(scenario: str) -> None:
    """A TorchRL rollout over several automatic resets: every ``("next", ...)`` observation is the core's
    (the ended episode's last one where an episode ended), every next root observation the core's after its
    reset, rewards the core's in float32 and every flag the core's."""
    sc = load_scenario(scenario)
    e, k, steps = 5, sc.num_uavs, 2 * sc.horizon_slots + 7
    fleet = k > 1
    gen = torch.Generator().manual_seed(4)
    actions = (2 * torch.rand(steps, e, k, 3, generator=gen) - 1).to(torch.float32)
    actions[..., 0] *= 1.5  # some outside the box: clipped alike by both
    env = make_env(sc, num_envs=e, seed=40, reward="risk_aware")
    bank = ActionBank(actions if fleet else actions[:, :, 0])
    data = env.rollout(
        steps,
        TensorDictModule(bank, in_keys=[env.observation_key], out_keys=[env.action_key]),
        break_when_any_done=False,
    )
    core = BatchedUAVEnv(sc, e, seed=40, reward_fn=load_reward("risk_aware"))
    obs_key = (GROUP, "observation") if fleet else "observation"
    assert torch.equal(data[obs_key][:, 0], core.reset(seed=40))
    ended = 0
    for t in range(steps):
        out = core.step(actions[t].to(torch.float64) if fleet else actions[t, :, 0].to(torch.float64))
        step = data[:, t]
        assert torch.equal(step.get(("next", *obs_key) if fleet else ("next", "observation")), out.final_obs)
        if t + 1 < steps:
            assert torch.equal(data[obs_key][:, t + 1], out.obs)
        reward = step["next", GROUP, "reward"] if fleet else step["next", "reward"][:, 0]
        expected = out.reward.to(torch.float32)
        assert torch.equal(reward, expected[:, None, None].expand(e, k, 1) if fleet else expected)
        assert torch.equal(step["next", "terminated"][:, 0], out.terminated)
        assert torch.equal(step["next", "truncated"][:, 0], out.truncated)
        assert torch.equal(step["next", "done"][:, 0], out.terminated | out.truncated)
        if fleet:
            assert torch.equal(step["next", "state"], out.final_state)
            assert torch.equal(
                step["next", GROUP, "done"], (out.terminated | out.truncated)[:, None, None].expand(e, k, 1)
            )
            if t + 1 < steps:
                assert torch.equal(data["state"][:, t + 1], out.state)
        ended += 0 if out.episodes is None else len(out.episodes)
    assert ended >= 2 * e  # every env went through automatic resets
    assert torch.equal(env.core.seed, core.seed)


def linear_actor(env_obs_dim: int, key_in: str | tuple[str, str], key_out: str | tuple[str, str]) -> TensorDictModule:
    """A fixed deterministic policy (tanh of a random linear map) as a TorchRL module."""
    layer = torch.nn.Linear(env_obs_dim, 3)
    torch.nn.init.normal_(layer.weight, std=0.3, generator=torch.Generator().manual_seed(2))
    return TensorDictModule(torch.nn.Sequential(layer, torch.nn.Tanh()), in_keys=[key_in], out_keys=[key_out])


@pytest.mark.parametrize("scenario", ["random", "fleet-2"])
def test_seeds_are_laenet_evaluates(scenario: str) -> None:
    """``make_env(seed=S, num_envs=E)`` plays the episodes of ``laenet evaluate --seed S --episodes E``: the same
    actor flown by a TorchRL rollout and by laenet's evaluator (through :class:`TorchRLPolicy`) ends every
    episode at the same latency; ``set_seed`` replays them and a plain second ``reset()`` moves on."""
    sc = load_scenario(scenario)
    e, seed = 6, 123
    env = make_env(sc, num_envs=e, seed=seed, reward=None)
    fleet = env.fleet
    actor = linear_actor(env.core.obs_dim, env.observation_key, env.action_key)
    evaluated = evaluate_policy(sc, TorchRLPolicy("linear", actor, fleet), episodes=e, seed=seed)
    latencies = torch.full((e,), float("nan"), dtype=torch.float64)

    def record(env_: object, _: TensorDict) -> None:
        ep = env.last_step.episodes if env.last_step is not None else None
        if ep is not None:
            first = torch.isnan(latencies[ep.env_index])
            latencies[ep.env_index[first]] = ep.latency_s[first]

    for _ in range(2):
        env.set_seed(seed)
        latencies.fill_(float("nan"))
        env.rollout(sc.horizon_slots, actor, break_when_any_done=False, callback=record)
        record(env, None)  # the last step's episodes
        assert torch.equal(latencies, torch.as_tensor(evaluated.latency_s))
    begun = int(env.core.seed.max())
    env.reset()
    assert env.core.seed.tolist() == [begun + 1 + i for i in range(e)]


def test_partial_reset_of_a_running_env_is_refused() -> None:
    env = make_env("dist-i", num_envs=3, seed=0)
    data = env.reset()
    data = env.rand_step(data)
    reset = torch.tensor([[True], [False], [False]])
    with pytest.raises(ValueError, match="only when its episode ends"):
        env.reset(TensorDict({"_reset": reset}, batch_size=[3]))
    seeds = env.core.seed.clone()
    env.reset(TensorDict({"_reset": torch.zeros(3, 1, dtype=torch.bool)}, batch_size=[3]))  # nothing to restart
    assert torch.equal(env.core.seed, seeds) and int(env.core.t.min()) == 1


def test_torchrl_ppo_runs_and_changes_its_policy() -> None:
    """Two iterations of TorchRL's PPO (collector, GAE, ClipPPOLoss) on dist-i and on fleet-2: finite losses,
    one per minibatch update, and an actor that acts differently afterwards."""
    for scenario in ("dist-i", "fleet-2"):
        config = TorchRLPPOConfig(total_steps=512, num_envs=32, num_steps=8, update_epochs=2, num_minibatches=2, seed=1)
        result = train_ppo(scenario, config)
        assert result.iterations == 2 and result.steps == 512
        assert len(result.losses) == 2 * config.update_epochs * config.num_minibatches
        assert all(torch.isfinite(torch.tensor(result.losses)))
        sc = load_scenario(scenario)
        trained = evaluate_policy(sc, result.policy, episodes=4, seed=0)
        frozen = train_ppo(
            scenario,
            TorchRLPPOConfig(total_steps=1, num_envs=32, num_steps=1, num_minibatches=2, seed=1, learning_rate=1e-12),
        )
        untrained = evaluate_policy(sc, frozen.policy, episodes=4, seed=0)
        assert not np.array_equal(trained.trajectory, untrained.trajectory)


@pytest.mark.slow
def test_torchrl_ppo_beats_gh_on_dist_i() -> None:
    """TorchRL's PPO with laenet's default budget ends below gh on the evaluator's episodes (laenet's own PPO
    reaches 10.85 s against gh's 12.41 s, docs/results/reproduction.md)."""
    sc = load_scenario("dist-i")
    torch.set_num_threads(1)
    result = train_ppo(sc, TorchRLPPOConfig(total_steps=200_000, seed=0))
    ppo = evaluate_policy(sc, result.policy, episodes=200, seed=0)
    gh = evaluate_policy(sc, make_policy("gh", sc), episodes=200, seed=0)
    assert ppo.latency_mean_s + ppo.latency_ci95_s < gh.latency_mean_s - gh.latency_ci95_s
