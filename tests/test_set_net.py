"""The permutation-invariant set network (docs/fleets.md#set-network) and the separation shield
(docs/fleets.md#separation-shield): invariance under user order, one set of weights for any N and K, the
untrained actor's mean against ARPO-GH, the autograd PPO gradient against the hand-written one, training,
saving and transfer of a set policy, and a shield that leaves no pair of UAVs too close."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_runner import run_cli
from hypothesis import given, settings
from hypothesis import strategies as st

from laenet.env.core import BatchedUAVEnv
from laenet.env.evaluation import evaluate_policy
from laenet.env.observation import FEATURES_PER_USER
from laenet.env.policies import GeometricHeuristicPolicy
from laenet.env.safety import separation_shield
from laenet.errors import LaenetError
from laenet.experiments.fleet import fleet_scenario
from laenet.model.rewards import load_reward
from laenet.rl.agent import Agent
from laenet.rl.config import NET_DEFAULTS, PPOConfig
from laenet.rl.fast_grad import autograd_gradients, ppo_gradients
from laenet.rl.loss import Minibatch
from laenet.rl.policy_io import PPOPolicy, load_policy
from laenet.rl.set_agent import SetActor, SetAgent, SetLayout
from laenet.rl.trainer import PPOTrainer, train

SMALL = PPOConfig(
    total_steps=2 * 8 * 8,
    num_envs=8,
    num_steps=8,
    num_minibatches=2,
    update_epochs=1,
    eval_every=2,
    eval_episodes=4,
    checkpoint_every=1,
    policy_net="set",
    hidden=16,
)


@pytest.fixture(autouse=True)
def one_thread() -> None:
    torch.set_num_threads(1)


def permute_users(rows: torch.Tensor, n: int, width: int, order: torch.Tensor) -> torch.Tensor:
    """``rows`` ``(B, n * width + rest)`` with their n user blocks reordered."""
    users = rows[:, : n * width].reshape(rows.shape[0], n, width)[:, order]
    return torch.cat([users.reshape(rows.shape[0], -1), rows[:, n * width :]], dim=1)


@pytest.mark.parametrize("uavs", [1, 3])
def test_actor_and_critic_ignore_the_order_of_the_users(uavs: int) -> None:
    n = 7
    env = BatchedUAVEnv(fleet_scenario(uavs, n), 5, seed=3)
    obs = env.reset()
    for _ in range(4):  # away from the start, with some data sent
        obs = env.step(GeometricHeuristicPolicy(env.scenario).act(obs, env)).obs
    agent = SetAgent(SetLayout.of(env), 3, hidden=8, seed=1)
    with torch.no_grad():  # scores and residual away from their zero start, so that attention is not uniform
        for p in agent.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
    rows = obs.reshape(-1, env.obs_dim)
    width = FEATURES_PER_USER + (uavs > 1)
    order = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    mean = agent.action_mean(rows)
    torch.testing.assert_close(agent.action_mean(permute_users(rows, n, width, order)), mean)
    assert not torch.allclose(mean, agent.action_mean(rows.flip(0)))  # rows of other UAVs/envs do differ
    state = env.global_state
    value = agent.get_value(state)
    torch.testing.assert_close(
        agent.get_value(permute_users(state, n, FEATURES_PER_USER + (uavs > 1) * uavs, order)), value
    )


def remaining_weighted_action(env: BatchedUAVEnv) -> torch.Tensor:
    """``(E, K, 3)`` from the env's state: each UAV at full speed toward its users with data left, weighted by
    the square of their remaining share, descending to ``altitude_min``; 0 where none is left."""
    remaining = env.backlog / env.payload.expand_as(env.backlog)
    own = env.serving[:, None, :] == torch.arange(env.num_uavs)[None, :, None]  # (E, K, N)
    weight = (own & (remaining[:, None] > 0)) * remaining[:, None] ** 2
    total = weight.sum(dim=2, keepdim=True)
    target = torch.einsum("ekn,end->ekd", weight / total.clamp_min(1e-300), env.users)
    uav = env.fleet[0]
    move = (target[..., :2] - env.fleet_pos[..., :2]) / (env.scenario.slot_s * uav.max_speed_xy)
    move = move / move.norm(dim=2, keepdim=True).clamp_min(1.0)
    descend = (uav.altitude[0] - env.fleet_pos[..., 2:] + target[..., 2:]) / (env.scenario.slot_s * uav.max_speed_z)
    return torch.cat([move, descend.clamp(-1.0, 1.0)], dim=2) * (total > 0)


@pytest.mark.parametrize(("uavs", "users"), [(1, 4), (1, 16), (2, 8), (4, 16), (4, 64), (3, 5)])
def test_one_set_of_weights_for_any_n_and_k_starts_at_the_remaining_weighted_centroid(uavs: int, users: int) -> None:
    # the same actor for every (K, N); untrained (its residual's output layer starts at zero) its mean is
    # remaining_weighted_action (float32), which at the first slot is ARPO-GH's action
    actor = SetActor(16, 3, torch.Generator().manual_seed(0))
    assert not actor.out.weight.any() and not actor.out.bias.any()
    env = BatchedUAVEnv(fleet_scenario(uavs, users), 6, seed=11)
    obs = env.reset()
    gh = GeometricHeuristicPolicy(env.scenario)
    np.testing.assert_allclose(
        env.single_or_fleet(remaining_weighted_action(env)).numpy(), gh.act(obs, env).numpy(), atol=1e-12
    )
    for _ in range(40):
        with torch.no_grad():
            mean = actor(obs.reshape(-1, env.obs_dim), SetLayout.of(env)).view(*obs.shape[:-1], 3)
        expected = env.single_or_fleet(remaining_weighted_action(env))
        np.testing.assert_allclose(mean.double().numpy(), expected.numpy(), atol=5e-5)
        obs = env.step(expected).obs


@pytest.mark.parametrize("seed", [1, 2])
def test_with_one_user_left_any_weights_fly_arpo_gh_s_move(seed: int) -> None:
    # K = 4, N = 4: one user per UAV, so the residual is off and any actor flies ARPO-GH's move while the
    # user has data left (afterwards ARPO-GH flies on to the centroid and the set actor hovers)
    env = BatchedUAVEnv(fleet_scenario(4, 4), 16, seed=seed)
    assert int(torch.stack([(env.serving == k).sum(dim=1) for k in range(4)]).max()) == 1
    agent = SetAgent(SetLayout.of(env), 3, hidden=8, seed=seed)
    with torch.no_grad():  # far from the untrained start: residual, scores and exponent all moved
        for p in agent.parameters():
            p.add_(0.5 * torch.randn(p.shape, generator=torch.Generator().manual_seed(seed + p.numel())))
    gh = GeometricHeuristicPolicy(env.scenario)
    obs = env.reset()
    for _ in range(30):
        action = gh.act(obs, env)
        with torch.no_grad():
            mean = agent.action_mean(obs.reshape(-1, env.obs_dim)).view(action.shape)
        own = env.serving[:, None, :] == torch.arange(4)[None, :, None]
        left = (own & (env.backlog[:, None] > 0)).any(dim=2)
        np.testing.assert_allclose(mean.double()[left].numpy(), action[left].numpy(), atol=1e-6)
        np.testing.assert_array_equal(mean[~left].numpy(), 0.0)
        obs = env.step(action).obs


def test_an_along_residual_changes_the_speed_of_the_move_and_never_turns_it(tmp_path: Path) -> None:
    env = BatchedUAVEnv(fleet_scenario(3, 12), 6, seed=5)
    obs = env.reset()
    for _ in range(5):
        obs = env.step(remaining_weighted_action(env)).obs
    rows, layout = obs.reshape(-1, env.obs_dim), SetLayout.of(env)
    base = env.single_or_fleet(remaining_weighted_action(env)).reshape(-1, 3).float()
    actors = {}
    for residual in ("free", "along"):
        actor = SetActor(16, 3, torch.Generator().manual_seed(0), residual)
        assert actor.out.out_features == (3 if residual == "free" else 2)
        with torch.no_grad():  # a residual well away from its zero start
            for p in (actor.out.weight, actor.out.bias):
                p.add_(0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
            actors[residual] = actor(rows, layout) - base
    across = lambda change: change[:, 0] * base[:, 1] - change[:, 1] * base[:, 0]  # noqa: E731
    moving = base[:, :2].norm(dim=1) > 0.5
    assert bool(moving.any()) and float(across(actors["free"])[moving].abs().max()) > 1e-3
    np.testing.assert_allclose(across(actors["along"])[moving].numpy(), 0.0, atol=1e-5)
    assert float(actors["along"][moving, :2].norm(dim=1).max()) > 1e-3  # it does change the speed
    config = PPOConfig(**{**SMALL.to_dict(), "set_residual": "along"})
    result = train(fleet_scenario(2, 5), load_reward("bottleneck"), config, out_dir=tmp_path / "run", progress=False)
    loaded = load_policy(tmp_path / "run")
    assert loaded.actor_mean.residual == "along"
    np.testing.assert_array_equal(
        evaluate_policy(fleet_scenario(3, 9), loaded, 3, 0).latency_s,
        evaluate_policy(fleet_scenario(3, 9), result.policy, 3, 0).latency_s,
    )
    with pytest.raises(LaenetError, match="set_residual must be one of free, along"):
        PPOConfig(set_residual="sideways")
    trainer = PPOTrainer(fleet_scenario(2, 5), load_reward("bottleneck"), SMALL)
    checkpoint = trainer.state_dict()
    del checkpoint["config"]["set_residual"]  # written before the residual could be restricted: free
    PPOTrainer(fleet_scenario(2, 5), load_reward("bottleneck"), SMALL).load_state_dict(checkpoint)
    with pytest.raises(LaenetError, match=r"other PPO settings \(set_residual\)"):
        PPOTrainer(fleet_scenario(2, 5), load_reward("bottleneck"), config).load_state_dict(checkpoint)


def permute_uavs(state: torch.Tensor, n: int, k: int, order: torch.Tensor) -> torch.Tensor:
    """Global-state rows ``(B, state_dim)`` of a K-UAV fleet with the UAVs renumbered: UAV ``order[j]`` becomes
    UAV ``j`` (the users' one-hot serving columns and the UAV position blocks reordered)."""
    rows = state.shape[0]
    users = state[:, : (FEATURES_PER_USER + k) * n].reshape(rows, n, FEATURES_PER_USER + k)
    users = torch.cat([users[..., :FEATURES_PER_USER], users[..., FEATURES_PER_USER:][..., order]], dim=2)
    uavs = state[:, (FEATURES_PER_USER + k) * n : -1].reshape(rows, k, 3)[:, order]
    return torch.cat([users.reshape(rows, -1), uavs.reshape(rows, -1), state[:, -1:]], dim=1)


def test_per_uav_critic_follows_the_uavs_and_ignores_the_order_of_the_users() -> None:
    n, k = 9, 3
    env = BatchedUAVEnv(fleet_scenario(k, n), 5, seed=4)
    obs = env.reset()
    for _ in range(3):
        obs = env.step(GeometricHeuristicPolicy(env.scenario).act(obs, env)).obs
    agent = SetAgent(SetLayout.of(env), 3, hidden=8, seed=2, per_uav=True)
    state = env.global_state
    value = agent.get_value(state)
    assert value.shape == (5, k)
    assert not torch.allclose(value[:, 0], value[:, 1])  # each UAV its own value
    order = torch.tensor([2, 0, 1])
    torch.testing.assert_close(agent.get_value(permute_uavs(state, n, k, order)), value[:, order])
    users = torch.randperm(n, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(agent.get_value(permute_users(state, n, FEATURES_PER_USER + k, users)), value)


def test_set_net_trains_on_a_reward_per_uav_and_its_policy_flies_any_fleet(tmp_path: Path) -> None:
    trainer = PPOTrainer(fleet_scenario(3, 6), load_reward("uav_bottleneck"), SMALL)
    rollout = trainer.collect_rollout()
    assert rollout.values.shape == rollout.advantages.shape == (SMALL.num_steps, SMALL.num_envs, 3)
    assert not torch.equal(rollout.advantages[..., 0], rollout.advantages[..., 1])  # credit per UAV
    result = train(fleet_scenario(3, 6), load_reward("uav_bottleneck"), SMALL, out_dir=tmp_path / "run", progress=False)
    latency = evaluate_policy(fleet_scenario(2, 11), load_policy(tmp_path / "run"), 3, 0).latency_s
    np.testing.assert_array_equal(latency, evaluate_policy(fleet_scenario(2, 11), result.policy, 3, 0).latency_s)
    assert np.isfinite(latency).all()


def test_autograd_path_gives_the_hand_written_ppo_gradient() -> None:
    # the set network trains through autograd_gradients; on the MLP agent it must match ppo_gradients
    n, k, obs_dim, state_dim = 48, 2, 9, 6
    gen = torch.Generator().manual_seed(4)
    randn = lambda *shape: torch.randn(*shape, generator=gen, dtype=torch.float64)  # noqa: E731
    agent = Agent(obs_dim, 3, seed=2, state_dim=state_dim).to(torch.float64)
    obs, state, actions = randn(n * k, obs_dim), randn(n, state_dim), randn(n * k, 3)
    with torch.no_grad():
        old_logprobs = agent.get_action_and_value(obs, actions, state=state)[1] + 0.3 * randn(n * k)
        old_values = agent.get_value(state) + 0.3 * randn(n)
    minibatch = Minibatch(obs, actions, old_logprobs, randn(n * k), old_values + randn(n), old_values, state)
    grads, diagnostics = autograd_gradients(agent, minibatch, PPOConfig())
    with torch.no_grad():
        expected, expected_diagnostics = ppo_gradients(agent, minibatch, PPOConfig())
    for grad, ref in zip(grads, expected, strict=True):
        torch.testing.assert_close(grad, ref.reshape(grad.shape), rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(diagnostics, expected_diagnostics, rtol=1e-12, atol=1e-14)


def test_set_policy_trains_saves_and_flies_other_fleets(tmp_path: Path) -> None:
    result = train(fleet_scenario(2, 6), load_reward("bottleneck"), SMALL, out_dir=tmp_path / "run", progress=False)
    loaded = load_policy(tmp_path / "run")
    assert loaded.policy_net == "set" and loaded.obs_rms is None
    state = result.policy.state_dict()
    assert state.pop("set_residual") == "free"  # a file written before the residual could be restricted
    assert PPOPolicy.from_state_dict(state).actor_mean.residual == "free"
    for uavs, users in ((1, 3), (2, 6), (4, 20)):
        scenario = fleet_scenario(uavs, users)
        a = evaluate_policy(scenario, result.policy, 3, 0)
        b = evaluate_policy(scenario, loaded, 3, 0)
        np.testing.assert_array_equal(a.latency_s, b.latency_s)
        assert np.isfinite(a.latency_s).all() and int(a.separation_violations.sum()) == 0
    mlp = train(
        fleet_scenario(2, 6),
        load_reward("bottleneck"),
        PPOConfig(**{**SMALL.to_dict(), "policy_net": "mlp"}),
        progress=False,
    ).policy
    with pytest.raises(LaenetError, match="policy-net set"):
        evaluate_policy(fleet_scenario(2, 7), mlp, 2, 0)


def test_each_net_gets_its_own_defaults_under_the_given_fields() -> None:
    assert PPOConfig.for_net() == PPOConfig()  # the MLP: the class defaults, as before
    assert PPOConfig.for_net(policy_net="mlp", seed=3) == PPOConfig(seed=3)
    config = PPOConfig.for_net(policy_net="set", learning_rate=1e-3)
    assert (config.hidden, config.learning_rate, config.init_log_std) == (32, 1e-3, -1.0)
    with pytest.raises(LaenetError, match="policy_net must be one of"):
        PPOConfig.for_net(policy_net="cnn")


def test_set_policy_trains_with_one_uav() -> None:
    # no other UAVs: their encoder gets a zero gradient and stays as it was
    trainer = PPOTrainer(fleet_scenario(1, 5), load_reward("bottleneck"), SMALL)
    actor = trainer.agent.actor_mean
    uav_before, user_before = actor.uav_in.weight.detach().clone(), actor.user_in.weight.detach().clone()
    trainer.run_iteration()
    assert torch.equal(actor.uav_in.weight, uav_before) and not torch.equal(actor.user_in.weight, user_before)


def test_policy_files_without_a_net_name_load_as_mlp(tmp_path: Path) -> None:
    mlp = PPOConfig(**{**SMALL.to_dict(), "policy_net": "mlp"})
    policy = train(fleet_scenario(1, 3), load_reward("bottleneck"), mlp, progress=False).policy
    state = policy.state_dict()
    del state["policy_net"]
    assert PPOPolicy.from_state_dict(state).policy_net == "mlp"


def test_cli_trains_a_set_policy_and_evaluates_it_on_other_users_and_uavs(tmp_path: Path, capsys) -> None:
    run_dir = tmp_path / "run"
    code, _, err = run_cli(
        capsys,
        "train",
        "fleet-2",
        "--reward",
        "bottleneck",
        "--policy-net",
        "set",
        "--steps",
        "512",
        "--envs",
        "16",
        "--out",
        str(run_dir),
        "--quiet",
    )
    assert code == 0, err
    saved = json.loads((run_dir / "config.json").read_text())["ppo"]
    assert {k: saved[k] for k in ("policy_net", "hidden", "learning_rate", "init_log_std")} == {
        "policy_net": "set",
        **NET_DEFAULTS["set"],
    }  # the set network's own defaults, not the MLP's
    code, out, err = run_cli(capsys, "evaluate", "fleet-random", "--policy", str(run_dir), "--episodes", "2", "--json")
    assert code == 0, err
    assert "warning" not in err  # other users, UAVs and area: all read off the scenario by the set network
    assert json.loads(out)["latency_mean_s"] > 0
    code, _, err = run_cli(
        capsys, "train", "fleet-2", "--reward", "bottleneck", "--policy-net", "cnn", "--out", str(tmp_path / "bad")
    )
    assert code == 2 and "cnn" in err


def close_fleet(seed: int, uavs: int) -> BatchedUAVEnv:
    """A fleet whose UAVs start a few metres apart at random (at least the minimum separation)."""
    scenario = fleet_scenario(uavs, 8)
    env = BatchedUAVEnv(scenario, 64, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    d = scenario.min_separation_m
    pos = torch.tensor([0.0, 0.0, 150.0]) + torch.rand(64, uavs, 3, generator=gen, dtype=torch.float64) * torch.tensor(
        [3 * d, 3 * d, 2 * d]
    )
    pos = torch.where((env.separation(pos)[1] == 0)[:, None, None], pos, env.fleet_pos)  # else the corners
    env.fleet_pos = pos
    return env


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), uavs=st.integers(2, 4))
def test_shield_keeps_every_pair_apart_and_passes_safe_actions(seed: int, uavs: int) -> None:
    env = close_fleet(seed, uavs)
    gen = torch.Generator().manual_seed(seed + 1)
    for _ in range(5):
        action = 2 * torch.rand(64, uavs, 3, generator=gen, dtype=torch.float64) - 1
        safe = separation_shield(env, action)
        _, unshielded = env.separation(env.next_positions(action))
        in_conflict = unshielded > 0
        # envs without a conflict keep their actions exactly; the shield only ever shrinks an action
        torch.testing.assert_close(safe[~in_conflict], action[~in_conflict], rtol=0, atol=0)
        assert bool((safe.abs() <= action.abs()).all())
        out = env.step(safe)
        assert int(out.ctx.separation_violations.sum()) == 0


def test_shield_leaves_a_single_uav_alone() -> None:
    env = BatchedUAVEnv(fleet_scenario(1, 4), 3, seed=0)
    action = torch.full((3, 3), 0.7)
    assert separation_shield(env, action) is action
