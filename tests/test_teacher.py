"""The offline plan as a teacher of the set network (docs/fleets.md#a-teacher-for-the-set-network): the re-plan
from a state against the planner run by hand, cloning that reaches the teacher's actions, DAgger relabelling the
learner's own states, the keep rule, the run folder, resuming, and ``laenet train --teacher``."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_runner import run_cli

from laenet.env.core import BatchedUAVEnv
from laenet.env.evaluation import evaluate_policy
from laenet.env.policies import GeometricHeuristicPolicy
from laenet.errors import LaenetError
from laenet.experiments.fleet import fleet_scenario
from laenet.model import seeds
from laenet.model.rewards import load_reward
from laenet.offline import OptimiserSettings, episode_layout, plan_batch
from laenet.offline.replan import replan_moves, state_problem
from laenet.rl import teacher as teacher_module
from laenet.rl.config import PPOConfig, TeacherConfig
from laenet.rl.set_agent import SetAgent, SetLayout
from laenet.rl.teacher import (
    Demonstrations,
    as_policy,
    clone,
    dagger_demonstrations,
    plan_demonstrations,
    round_seed,
    train_with_teacher,
)

FEW = OptimiserSettings(iterations=20)


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """One torch thread, as the trainer's and the planner's runs have (two shared cores contend otherwise)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


SMALL = PPOConfig.for_net(
    policy_net="set", total_steps=256, num_envs=8, num_steps=32, num_minibatches=2, update_epochs=2, eval_episodes=2
)
TINY = TeacherConfig(
    episodes=2,
    dagger_rounds=1,
    dagger_episodes=1,
    plan_iterations=10,
    replan_iterations=5,
    clone_steps=20,
    validation_episodes=4,
)


def untrained_actor(env: BatchedUAVEnv) -> torch.nn.Module:
    return SetAgent(SetLayout.of(env), 3, 32, -1.0, 0).actor_mean


def test_the_replan_of_the_first_slot_is_the_episode_s_plan_per_uav() -> None:
    # at slot 0 a UAV's re-plan is the single-UAV plan of its own users from its start: plan_batch on the problem
    # that the fixed layout of the episode gives, made by hand from the scenario
    scenario = fleet_scenario(2, 6)
    env = BatchedUAVEnv(scenario, 1, seed=5)
    moves, active, cost = replan_moves(env, torch.tensor([0]), FEW)
    fixed = episode_layout(scenario, 5)
    users = fixed.fixed_user_sets[0]
    serving = np.asarray(fixed.association)
    for k in range(2):
        mine = tuple(u for u, s in zip(users, serving) if s == k)
        assert bool(active[0, k]) == bool(mine)
        if not mine:
            continue
        by_env = state_problem(env, 0, k)
        assert by_env is not None
        np.testing.assert_allclose(by_env.users.numpy(), np.asarray([u.position for u in mine]))
        np.testing.assert_allclose(by_env.payload_bits.numpy(), env.payload[0, serving == k].numpy())
        assert by_env.horizon == scenario.horizon_slots
        plan = plan_batch(by_env, FEW)
        torch.testing.assert_close(moves[0, k], plan.actions[0])
    assert cost.plans == int(active.sum()) and cost.seconds > 0


def test_a_replan_later_in_the_episode_plans_only_the_data_left_from_where_the_uav_is() -> None:
    scenario = fleet_scenario(1, 4)
    env = BatchedUAVEnv(scenario, 1, seed=2)
    gh = GeometricHeuristicPolicy(scenario)
    env.reset()
    for _ in range(4):
        env.step(gh.act(None, env))  # type: ignore[arg-type]  # gh reads the env only
    problem = state_problem(env, 0, 0)
    assert problem is not None
    left = env.backlog[0] > 0
    assert int(left.sum()) == problem.users.shape[0] < 5
    np.testing.assert_allclose(problem.payload_bits.numpy(), env.backlog[0, left].numpy())
    np.testing.assert_allclose(problem.start.numpy(), env.fleet_pos[0, 0].numpy())
    assert problem.horizon == scenario.horizon_slots - 4


def test_cloning_on_a_tiny_case_reaches_the_teacher_s_actions() -> None:
    # the plan of one episode of one UAV and three users, flown in the env; cloned, the actor's mean action at
    # those states is the plan's where the actor can act freely (two or more users left), far closer than at
    # the start
    scenario = fleet_scenario(1, 3)
    data, cost = plan_demonstrations(scenario, 0, 1, FEW, {})
    assert cost.plans == 1
    env = BatchedUAVEnv(scenario, 1)
    layout = SetLayout.of(env)
    tokens = data.obs[:, 0, :-1].reshape(len(data), 3, -1)
    free = (tokens[..., -1] > 0).sum(dim=1) >= 2  # the remaining-data feature of each user token
    assert torch.equal(free, data.active[:, 0]) and int(free.sum()) >= 3
    actor = untrained_actor(env)

    def error() -> float:
        with torch.no_grad():
            mean = actor(data.obs.reshape(-1, data.obs.shape[-1]), layout)
        return float((mean - data.action[:, 0])[free].abs().max())

    before = error()
    loss = clone(actor, [(layout, data)], TeacherConfig(clone_steps=600, learning_rate=1e-2), torch.Generator())
    after = error()
    assert before > 0.2 and after < 0.05 and loss < 1e-3, (before, after, loss)


def test_the_relabelling_uses_the_learner_s_states() -> None:
    # the learner is ARPO-GH: every state of a DAgger round is a state of gh's own flight (observation by
    # observation, the same as an independent gh rollout), labelled with the re-plan from that state
    scenario = fleet_scenario(2, 4)
    gh = GeometricHeuristicPolicy(scenario)
    data, cost = dagger_demonstrations(scenario, gh.act, 7, 1, FEW)
    env = BatchedUAVEnv(scenario, 1, seed=7)
    obs = env.reset()
    observed, labels = [], []
    while True:
        observed.append(obs.reshape(1, 2, -1))
        labels.append(replan_moves(env, torch.tensor([0]), FEW, min_users=2)[0])
        out = env.step(gh.act(obs, env))
        obs = out.obs
        if bool(out.terminated[0] | out.truncated[0]):
            break
    assert len(data) == len(observed) and cost.plans == int(data.active.sum()) > 0
    torch.testing.assert_close(data.obs, torch.cat(observed).float())
    torch.testing.assert_close(data.action, torch.cat(labels).float())
    hover = torch.zeros_like(data.action)
    assert not torch.allclose(data.action, hover)  # the teacher moves where gh's states are
    taught_by_plan, _ = plan_demonstrations(scenario, 7, 1, FEW, {})
    assert len(taught_by_plan) != len(data) or not torch.equal(taught_by_plan.obs, data.obs)  # not the plan's flight


def test_the_teacher_s_episodes_and_the_validation_are_disjoint_from_training_and_evaluation() -> None:
    for seed in (seeds.TRAINING_SEED_MIN, 0, seeds.TRAINING_SEED_MAX):
        first, last = round_seed(seed, 0), round_seed(seed, 99) + 2**20
        start = seeds.training_episode_seed(seed)
        assert start + 2**28 + 16_384 < first and last < start + seeds.TRAINING_EPISODES_PER_SEED
    assert (
        seeds.VALIDATION_SEED >= seeds.training_episode_seed(seeds.TRAINING_SEED_MAX) + seeds.TRAINING_EPISODES_PER_SEED
    )
    assert seeds.VALIDATION_SEED + seeds.VALIDATION_EPISODES_MAX < 2**63


def test_a_taught_run_keeps_the_best_validated_stage_and_resumes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    scenario = fleet_scenario(2, 4)
    run = tmp_path / "run"
    result = train_with_teacher([scenario], load_reward("bottleneck"), SMALL, TINY, out_dir=run, progress=False)
    validation = result.validation_s
    assert set(validation) == {"untrained", "round 0", "round 1", "fine-tuned"}
    start = min(validation["round 0"], validation["round 1"])
    start_name = "cloned" if start < validation["untrained"] else "untrained"
    start = min(start, validation["untrained"])
    assert result.kept == ("fine-tuned" if validation["fine-tuned"] < start else start_name)
    saved = json.loads((run / "config.json").read_text())
    assert saved["teacher_result"]["kept"] == result.kept and saved["ppo"]["policy_net"] == "set"
    assert (run / "policy.pt").is_file() and (run / "ppo" / "policy.pt").is_file()
    assert (run / "teacher" / "cloned" / "policy.pt").is_file()
    metrics = (run / "metrics.csv").read_text().splitlines()
    assert metrics[0].startswith("stage") and metrics[-1].startswith("kept,")
    # a run interrupted in its DAgger round continues from the round before, to the same policy
    assert torch.load(run / "teacher" / "state.pt", weights_only=True)["rounds_done"] == 2
    again = tmp_path / "again"

    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(teacher_module, "dagger_demonstrations", interrupted)
        with pytest.raises(KeyboardInterrupt):
            train_with_teacher([scenario], load_reward("bottleneck"), SMALL, TINY, out_dir=again, progress=False)
    assert torch.load(again / "teacher" / "state.pt", weights_only=True)["rounds_done"] == 1
    resumed = train_with_teacher(
        [scenario], load_reward("bottleneck"), SMALL, TINY, out_dir=again, progress=False, resume=True
    )
    assert resumed.validation_s == validation and resumed.kept == result.kept
    a, b = (torch.load(d / "policy.pt", weights_only=True)["actor_mean"] for d in (run, again))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_teacher_needs_the_set_network_and_valid_settings() -> None:
    mlp = PPOConfig(total_steps=256, num_envs=8)
    with pytest.raises(LaenetError, match="policy-net set"):
        train_with_teacher([fleet_scenario(2, 4)], load_reward("bottleneck"), mlp, TINY, progress=False)
    with pytest.raises(LaenetError, match="episodes"):
        TeacherConfig(episodes=0)
    with pytest.raises(LaenetError, match="teacher must be one of"):
        TeacherConfig(teacher="oracle")


CLI_BASE = ("train", "fleet-2", "--reward", "bottleneck", "--steps", "256", "--envs", "8", "--quiet")


@pytest.mark.slow  # the teacher's default cloning and validation: about 100 s on two shared cores
def test_cli_train_with_a_teacher(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    code, out, err = run_cli(
        capsys,
        *CLI_BASE,
        "--policy-net",
        "set",
        "--teacher",
        "offline",
        "--teacher-episodes",
        "1",
        "--dagger-rounds",
        "0",
        "--out",
        str(run),
        "--json",
    )
    assert code == 0, err
    summary = json.loads(out)
    assert summary["kept"] in ("untrained", "cloned", "fine-tuned") and summary["teacher"] == "offline"
    assert set(summary["validation_latency_s"]) == {"untrained", "round 0", "fine-tuned"}
    saved = json.loads((run / "config.json").read_text())
    assert saved["teacher"]["episodes"] == 1 and saved["teacher_result"]["kept"] == summary["kept"]
    code, out, err = run_cli(capsys, "evaluate", "fleet-2", "--policy", str(run), "--episodes", "2", "--json")
    assert code == 0 and "warning" not in err
    code, _, err = run_cli(capsys, *CLI_BASE, "--resume", "--dagger-rounds", "2", "--out", str(run))
    assert code == 2 and "--dagger-rounds" in err  # --resume keeps the saved teacher


def test_cli_teacher_options_are_checked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(capsys, *CLI_BASE, "--teacher", "offline", "--out", str(tmp_path / "mlp"))
    assert code == 2 and "--policy-net set" in err and err.count("\n") == 1
    code, _, err = run_cli(
        capsys, *CLI_BASE, "--policy-net", "set", "--dagger-rounds", "1", "--out", str(tmp_path / "x")
    )
    assert code == 2 and "--teacher offline" in err
    code, _, err = run_cli(
        capsys, *CLI_BASE, "--policy-net", "set", "--teacher", "offline", "--isolated", "--out", str(tmp_path / "y")
    )
    assert code == 2 and "--isolated" in err
    code, _, err = run_cli(
        capsys, *CLI_BASE, "--policy-net", "set", "--teacher", "offline", "--seeds", "0-1", "--out", str(tmp_path / "z")
    )
    assert code == 2 and "--seeds" in err and err.count("\n") == 1


def test_demonstrations_extend() -> None:
    env = BatchedUAVEnv(fleet_scenario(2, 4), 1)
    empty = Demonstrations.empty(env)
    one = Demonstrations(torch.ones(1, 2, env.obs_dim), torch.ones(1, 2, 3), torch.ones(1, 2, dtype=torch.bool))
    both = empty.extended(one).extended(one)
    assert len(empty) == 0 and len(both) == 2 and both.obs.shape == (2, 2, env.obs_dim)
    assert as_policy("x", untrained_actor(env), env).policy_net == "set"


def test_ppo_fine_tuning_starts_from_the_given_actor() -> None:
    # train(..., initial_actor=...) evaluates and trains the given actor, not the seed's initialisation: its first
    # curve point is the given actor's; given the seed's own initial actor it is the plain run's, bit for bit
    from laenet.rl.trainer import train

    scenario, reward = fleet_scenario(2, 4), load_reward("bottleneck")
    env = BatchedUAVEnv(scenario, 1)
    plain = train(scenario, reward, SMALL, progress=False)
    own = SetAgent(SetLayout.of(env), 3, SMALL.hidden, SMALL.init_log_std, SMALL.seed).actor_mean.state_dict()
    same = train(scenario, reward, SMALL, progress=False, initial_actor=own)
    timing = {"wall_s", "rollout_s", "update_s", "steps_per_s"}

    def untimed(history: list[dict[str, float]]) -> list[dict[str, float]]:
        return [{k: v for k, v in row.items() if k not in timing} for row in history]

    assert untimed(same.history) == untimed(plain.history)
    other = SetAgent(SetLayout.of(env), 3, SMALL.hidden, 2.0, 99).actor_mean
    with torch.no_grad():
        for weight in other.parameters():
            weight.mul_(3.0)  # far from any initialisation
    started = train(scenario, reward, SMALL, progress=False, initial_actor=other.state_dict())
    first = evaluate_policy(scenario, as_policy("start", other, env), SMALL.eval_episodes, SMALL.eval_seed)
    assert started.history[0]["eval_latency_s"] == pytest.approx(first.latency_mean_s, rel=1e-9)
    assert started.history[0]["eval_latency_s"] != plain.history[0]["eval_latency_s"]
