"""The permutation-invariant set network (docs/fleets.md#set-network) and the separation shield
(docs/fleets.md#separation-shield): invariance under user order, one set of weights for any N and K, the
untrained actor's mean against ARPO-GH, the population's PPO gradient against each member's alone, training,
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
from laenet.experiments import fleet
from laenet.experiments.common import BUDGETS, Context
from laenet.experiments.executor import Executor
from laenet.experiments.fleet import fleet_scenario
from laenet.model.rewards import load_reward
from laenet.rl.config import NET_DEFAULTS, PPOConfig
from laenet.rl.loss import Minibatch, ppo_loss
from laenet.rl.policy_io import PPOPolicy, load_policy
from laenet.rl.population import PopulationAgent
from laenet.rl.ppo import PPOTrainer
from laenet.rl.set_agent import SetActor, SetAgent, SetLayout
from laenet.rl.trainer import train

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
    assert rollout.values.shape == rollout.advantages.shape == (SMALL.num_steps, 1, SMALL.num_envs, 3)
    assert not torch.equal(rollout.advantages[..., 0], rollout.advantages[..., 1])  # credit per UAV
    result = train(fleet_scenario(3, 6), load_reward("uav_bottleneck"), SMALL, out_dir=tmp_path / "run", progress=False)
    latency = evaluate_policy(fleet_scenario(2, 11), load_policy(tmp_path / "run"), 3, 0).latency_s
    np.testing.assert_array_equal(latency, evaluate_policy(fleet_scenario(2, 11), result.policy, 3, 0).latency_s)
    assert np.isfinite(latency).all()


def test_population_of_set_agents_gives_each_member_its_own_ppo_gradient() -> None:
    # the set network's layers are batched over the members; the reference is each member's module on its own
    # rows, CleanRL's loss written with torch.distributions.Normal
    env = BatchedUAVEnv(fleet_scenario(2, 5), 16, seed=3)
    obs = env.reset()
    for _ in range(4):
        obs = env.step(GeometricHeuristicPolicy(env.scenario).act(obs, env)).obs
    layout, p, n = SetLayout.of(env), 3, 16
    agents = [SetAgent(layout, 3, hidden=8, seed=s, per_uav=True) for s in (1, 2, 3)]
    gen = torch.Generator().manual_seed(4)
    with torch.no_grad():  # move the zero-initialised heads away from zero, so that every weight has a gradient
        for agent in agents:
            for param in agent.parameters():
                param.add_(0.1 * torch.randn(param.shape, generator=gen))
    population = PopulationAgent(agents)
    rows = obs.reshape(-1, obs.shape[-1]).float().expand(p, -1, -1)
    state = env.global_state.float().expand(p, -1, -1)
    actions = torch.randn(p, n * 2, 3, generator=gen)
    with torch.no_grad():
        _, logprobs, _, values = population.get_action_and_value(rows, actions, state=state)
    old_logprobs = logprobs + 0.3 * torch.randn(logprobs.shape, generator=gen)
    old_values = values + 0.3 * torch.randn(values.shape, generator=gen)
    returns = old_values + torch.randn(values.shape, generator=gen)
    minibatch = Minibatch(rows, actions, old_logprobs, torch.randn(p, n * 2, generator=gen), returns, old_values, state)
    config = PPOConfig(policy_net="set")
    terms = ppo_loss(population, minibatch, config, population.parameters(grad=True))
    (grad,) = torch.autograd.grad(terms.loss.sum(), population.flat)
    for m, agent in enumerate(agents):
        mean = agent.action_mean(rows[m])
        dist = torch.distributions.Normal(mean, agent.actor_logstd.expand_as(mean).exp())
        ratio = (dist.log_prob(actions[m]).sum(1) - old_logprobs[m]).exp()
        adv = minibatch.advantages[m]
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        policy_loss = torch.max(-adv * ratio, -adv * ratio.clamp(0.8, 1.2)).mean()
        value = agent.get_value(state[m])
        clipped = old_values[m] + (value - old_values[m]).clamp(-0.2, 0.2)
        value_loss = 0.5 * torch.max((value - returns[m]) ** 2, (clipped - returns[m]) ** 2).mean()
        loss = policy_loss + 0.5 * value_loss
        torch.testing.assert_close(terms.loss[m], loss.detach())
        expected = torch.autograd.grad(loss, list(agent.parameters()))
        for (name, _), want, got in zip(
            agent.named_parameters(), expected, population.views(grad).values(), strict=True
        ):
            torch.testing.assert_close(got[m], want, rtol=1e-4, atol=1e-6, msg=name)


def reference_actor(actor: SetActor, obs: torch.Tensor, layout: SetLayout) -> torch.Tensor:
    """The set actor written out for one network on rows ``(B, obs_dim)`` with its ``nn.Linear`` layers (the
    docstring of :class:`SetActor`), the reference for its batched form."""
    users, others, progress = layout.split_obs(obs)
    rows, n = users.shape[:2]
    tokens = torch.cat([users, progress[:, None].expand(rows, n, 1)], dim=2)
    phi = actor.user_hidden(actor.user_in(tokens).tanh()).tanh()
    own = users[..., FEATURES_PER_USER] > 0.5
    own_mean = (phi * own[..., None]).sum(dim=1) / own.sum(dim=1, keepdim=True).clamp_min(1)
    uavs = actor.uav_in(others).tanh()

    def mean_max(t: torch.Tensor) -> torch.Tensor:
        return (
            torch.cat([t.mean(dim=1), t.max(dim=1).values], dim=1) if t.shape[1] else t.new_zeros(rows, 2 * t.shape[2])
        )

    context = actor.context(torch.cat([own_mean, mean_max(phi), mean_max(uavs), progress], dim=1)).tanh()
    remaining = users[..., FEATURES_PER_USER - 1]
    logits = actor.score((actor.attend(phi) + context[:, None]).tanh())[..., 0]
    logits = logits + actor.remaining_power * remaining.clamp_min(1e-30).log()
    active = own & (remaining > 0)
    has_own, several = active.any(dim=1, keepdim=True), active.sum(dim=1, keepdim=True) > 1
    weight = torch.softmax(logits.masked_fill(~active & has_own, -float("inf")), dim=1)
    target = (weight[..., None] * users[..., :3]).sum(dim=1)
    residual = actor.out(actor.head(torch.cat([context, (weight[..., None] * phi).sum(dim=1)], dim=1)).tanh())
    geometry = layout.geometry.repeat(rows // layout.num_uavs, 1)
    toward = -target[:, :2] * geometry[:, :1]
    toward = toward / toward.norm(dim=1, keepdim=True).clamp_min(1.0)
    if actor.residual == "along":
        heading = toward / toward.norm(dim=1, keepdim=True).clamp_min(1e-12)
        residual = torch.cat([residual[:, :1] * heading, residual[:, 1:]], dim=1)
    descend = ((geometry[:, 2:] - target[:, 2:]) * geometry[:, 1:2]).clamp(-1.0, 1.0)
    return torch.cat([toward, descend], dim=1) * has_own + residual * several


@pytest.mark.parametrize("uavs, residual", [(1, "free"), (3, "free"), (3, "along")])
def test_the_batched_set_network_is_its_written_out_form_and_each_member_its_own(uavs: int, residual: str) -> None:
    # 8 envs: every member's rows start 16-byte aligned, as at the trainer's sizes (laenet.rl.agent.linear)
    env = BatchedUAVEnv(fleet_scenario(uavs, 7), 8, seed=5)
    obs = env.reset()
    for _ in range(3):
        obs = env.step(GeometricHeuristicPolicy(env.scenario).act(obs, env)).obs
    layout = SetLayout.of(env)
    agents = [SetAgent(layout, 3, hidden=8, seed=s, residual=residual) for s in (0, 1, 2)]
    gen = torch.Generator().manual_seed(6)
    with torch.no_grad():  # every weight away from its initial zero
        for agent in agents:
            for param in agent.parameters():
                param.add_(0.2 * torch.randn(param.shape, generator=gen))
    rows = obs.reshape(-1, obs.shape[-1]).float()
    for agent in agents:
        actor: SetActor = agent.actor_mean  # type: ignore[assignment]  # a SetAgent's actor is a SetActor
        torch.testing.assert_close(agent.action_mean(rows), reference_actor(actor, rows, layout))
    population = PopulationAgent(agents)
    inputs = torch.stack([rows, rows.flip(0), rows * 0.5])  # each member its own rows
    state = env.global_state.float()
    states = torch.stack([state, state.flip(0), state * 0.5])
    with torch.no_grad():  # bit for bit each member alone
        means = population.action_mean(inputs, population.parameters(False))
        values = population.get_value(states)
        for m, agent in enumerate(agents):
            assert torch.equal(means[m], agent.action_mean(inputs[m]))
            assert torch.equal(values[m], agent.get_value(states[m]))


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
    # the tuned ones of the set network's ablation (docs/results/set-network.md), not the trainer's 64 and 2e-3
    assert PPOConfig.for_net(policy_net="set").to_dict() == {
        **PPOConfig().to_dict(),
        "policy_net": "set",
        "hidden": 32,
        "learning_rate": 5e-4,
        "init_log_std": -1.0,
    }
    with pytest.raises(LaenetError, match="policy_net must be one of"):
        PPOConfig.for_net(policy_net="cnn")


def test_set_policy_trains_with_one_uav() -> None:
    # no other UAVs: their encoder gets a zero gradient and stays as it was
    trainer = PPOTrainer(fleet_scenario(1, 5), load_reward("bottleneck"), SMALL)
    weights = trainer.agent.parameters(grad=False)
    uav, user = weights["actor_mean.uav_in.weight"], weights["actor_mean.user_in.weight"]
    uav_before, user_before = uav.clone(), user.clone()
    trainer.run_iteration()
    assert torch.equal(uav, uav_before) and not torch.equal(user, user_before)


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
    # ... the very settings the fleet experiment trains its set network with, at every budget and point
    for budget in BUDGETS.values():
        ctx = Context(tmp_path / budget.name, budget, Executor(tmp_path / budget.name / "cache"), seeds=1)
        for run in (*fleet.mappo_runs(ctx).values(), fleet.one_policy_run(ctx), fleet.untrained_run(ctx, (1, 16))):
            experiment = run.params["ppo"]
            fields = ("policy_net", "hidden", "learning_rate", "init_log_std", "set_residual")
            assert {k: experiment[k] for k in fields} == {k: saved[k] for k in fields}
    code, out, err = run_cli(capsys, "evaluate", "fleet-random", "--policy", str(run_dir), "--episodes", "2", "--json")
    assert code == 0, err
    assert "warning" not in err  # other users, UAVs and area: all read off the scenario by the set network
    summary = json.loads(out)
    assert summary["latency_mean_s"] > 0
    (algorithm, runs), *others = summary["marl_eval"]["laenet"]["fleet-random"].items()
    assert not others and algorithm == summary["policy"].lower() and list(runs) == ["0"]  # run: its training seed
    assert runs["0"]["step_0"]["step_count"] == 512  # logged at the slots it was trained for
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
