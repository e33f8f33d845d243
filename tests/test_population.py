"""A population trained at once (docs/llara.md#a-population-trained-at-once): members do not interact, a member
is its training alone, a population of one is the trainer before the population axis (within float tolerance:
autograd replaced a hand-derived backward), a crash or Ctrl-C resumes bit for bit, a member whose reward fails
stops alone; the env's seed groups and the per-member statistics underneath."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from cli_runner import ctrl_c_at_iteration, run_cli
from hypothesis import given, settings
from hypothesis import strategies as st

from laenet.design.config import EvaluationConfig
from laenet.design.evaluation import TrainingJob
from laenet.design.round_training import split_round
from laenet.env.core import BatchedUAVEnv
from laenet.env.evaluation import evaluate_policy
from laenet.env.state import group_state, stack_group_states
from laenet.errors import LaenetError
from laenet.experiments.common import BUDGETS, Context
from laenet.experiments.executor import Executor, RunFailed
from laenet.model.rewards import RewardContext, bottleneck_reward, risk_aware_reward
from laenet.model.scenario import load_scenario
from laenet.rl.config import PPOConfig
from laenet.rl.normalize import RewardScaler, RunningMeanStd
from laenet.rl.ppo import PPOTrainer
from laenet.rl.rollout import Member
from laenet.rl.rundir import CHECKPOINT_FILE, POLICY_FILE, STOPPED_FILE
from laenet.rl.trainer import MemberStopped, TrainResult, train, train_population

TINY = PPOConfig(
    total_steps=4 * 8 * 16,
    num_envs=8,
    num_steps=16,
    num_minibatches=4,
    update_epochs=2,
    eval_every=2,
    eval_episodes=8,
    checkpoint_every=1,
)
TIMING_KEYS = {"wall_s", "rollout_s", "update_s", "steps_per_s"}


@pytest.fixture(autouse=True)
def one_thread() -> None:
    torch.set_num_threads(1)


def curve(history: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in TIMING_KEYS} for row in history]


def assert_same_training(a: TrainResult | MemberStopped, b: TrainResult | MemberStopped) -> None:
    assert isinstance(a, TrainResult) and isinstance(b, TrainResult)
    sa, sb = a.policy.actor_mean.state_dict(), b.policy.actor_mean.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    if a.policy.obs_rms is not None:
        assert b.policy.obs_rms is not None and torch.equal(a.policy.obs_rms.mean, b.policy.obs_rms.mean)
    assert curve(a.history) == curve(b.history)


def approach(ctx: RewardContext) -> torch.Tensor:
    """Another reward: the decrease of the distance to the users (m)."""
    return (ctx.dist_before - ctx.dist_after).sum(dim=1)


@pytest.mark.parametrize(
    "name, config",
    [
        ("dist-i", TINY),
        ("random", PPOConfig(**{**TINY.to_dict(), "target_kl": 0.002})),  # KL early stop, per member
        ("fleet-2", TINY),
        ("fleet-2", PPOConfig.for_net(**{**TINY.to_dict(), "policy_net": "set", "hidden": 16})),
    ],
)
def test_members_do_not_interact_and_each_is_its_training_alone(name: str, config: PPOConfig) -> None:
    scenario = load_scenario(name)
    first = [Member(bottleneck_reward, 0), Member(risk_aware_reward, 1), Member(bottleneck_reward, 2)]
    second = [first[0], Member(approach, 7, "approach"), first[2]]  # member 1: another reward and seed
    a, b = (
        train_population(scenario, first, config, progress=False),
        train_population(scenario, second, config, progress=False),
    )
    assert_same_training(a[0], b[0])
    assert_same_training(a[2], b[2])
    assert isinstance(a[1], TrainResult) and isinstance(b[1], TrainResult)
    assert curve(a[1].history) != curve(b[1].history)
    # and member 2 is the run of its seed and reward alone, bit for bit (one thread)
    assert_same_training(
        a[2], train(scenario, bottleneck_reward, PPOConfig(**{**config.to_dict(), "seed": 2}), progress=False)
    )


def test_a_population_of_one_is_the_trainer_before_the_population_axis() -> None:
    # dist-i, TINY, bottleneck, seed 0, one thread: two iterations of the trainer at 7675984 (a hand-derived
    # backward, fused Adam on one vector); autograd and the batched products change the last bits only
    before = [
        {"policy_loss": -0.015794871374964714, "value_loss": 10.110401153564453, "approx_kl": 0.006124633364379406},
        {"policy_loss": -0.006931116804480553, "value_loss": 1.8144571781158447, "approx_kl": 0.001367106568068266},
    ]
    evaluated = [18.379807106395383, 18.18224983920623]
    last_bias = [0.000755409593693912, -0.003799322061240673, -0.0008008440490812063]
    trainer = PPOTrainer(load_scenario("dist-i"), bottleneck_reward, TINY)
    for expected, latency in zip(before, evaluated, strict=True):
        (row,) = trainer.run_iteration()
        for key, value in expected.items():
            assert row[key] == pytest.approx(value, rel=1e-5), key
        assert trainer.evaluate() == pytest.approx(latency, rel=1e-7)
    bias = trainer.policy().actor_mean.state_dict()["4.bias"].tolist()
    assert bias == pytest.approx(last_bias, rel=1e-4)


class Killed(BaseException):
    """A kill -9: no handler runs, nothing more is written."""


@pytest.mark.parametrize("stop", [KeyboardInterrupt, Killed])
def test_a_stopped_population_resumes_bit_for_bit(stop: type[BaseException], tmp_path: Path) -> None:
    scenario = load_scenario("random").with_updates(horizon_slots=12)  # resets inside every rollout
    members = [Member(bottleneck_reward, 0), Member(risk_aware_reward, 3), Member(approach, 4, "approach")]
    straight = train_population(scenario, members, TINY, progress=False)
    dirs = [tmp_path / f"seed-{m.seed}" for m in members]

    def stop_member_0_at_3(member: int, row: dict) -> None:
        # a Ctrl-C saves every member's iteration 3; a kill leaves member 0 at 3 and the others at 2
        if member == 0 and row["iteration"] == 3:
            raise stop

    with pytest.raises(stop):
        train_population(scenario, members, TINY, out_dirs=dirs, progress=False, on_iteration=stop_member_0_at_3)
    iterations = [torch.load(d / CHECKPOINT_FILE, weights_only=True)["iteration"] for d in dirs]
    assert iterations == ([3, 3, 3] if stop is KeyboardInterrupt else [3, 2, 2])
    assert not any((d / POLICY_FILE).exists() for d in dirs)
    resumed = train_population(scenario, members, TINY, out_dirs=dirs, progress=False, resume=True)
    for a, b, run_dir in zip(straight, resumed, dirs, strict=True):
        assert_same_training(a, b)
        assert (run_dir / POLICY_FILE).is_file()
        assert (run_dir / "metrics.csv").read_text().count("\n") == 1 + 5
    # a member resumes alone too: its checkpoint is that of a run alone
    alone = train(scenario, risk_aware_reward, PPOConfig(**{**TINY.to_dict(), "seed": 3}), progress=False)
    assert_same_training(alone, resumed[1])


def test_a_member_whose_reward_turns_nan_stops_alone(tmp_path: Path) -> None:
    scenario = load_scenario("dist-i")

    calls = {"n": 0}

    def nan_late(ctx: RewardContext) -> torch.Tensor:
        calls["n"] += 1  # one check, then one call per slot: the 20th call is in the second iteration
        return bottleneck_reward(ctx)[0] * (math.nan if calls["n"] >= 20 else 1.0)

    members = [Member(bottleneck_reward, 0), Member(nan_late, 1, "nan_late"), Member(risk_aware_reward, 2)]
    dirs = [tmp_path / str(m) for m in range(3)]
    results = train_population(scenario, members, TINY, out_dirs=dirs, progress=False)
    stopped = results[1]
    assert isinstance(stopped, MemberStopped) and "returned NaN or inf" in stopped.reason
    assert stopped.iterations == 1 and [row["iteration"] for row in stopped.history] == [0, 1]
    assert "nan_late" in (dirs[1] / STOPPED_FILE).read_text()
    assert torch.load(dirs[1] / CHECKPOINT_FILE, weights_only=True)["iteration"] == 1
    assert not (dirs[1] / POLICY_FILE).exists()
    others = train_population(scenario, [members[0], members[2]], TINY, progress=False)
    assert_same_training(results[0], others[0])
    assert_same_training(results[2], others[1])
    assert (dirs[0] / POLICY_FILE).is_file() and not (dirs[0] / STOPPED_FILE).exists()
    calls["n"] = 0
    with pytest.raises(LaenetError, match="returned NaN or inf"):  # a run alone ends with the reason
        train(scenario, nan_late, TINY, out_dir=tmp_path / "alone", progress=False, label="nan_late")
    assert torch.load(tmp_path / "alone" / CHECKPOINT_FILE, weights_only=True)["iteration"] == 1


def test_members_of_a_population_share_their_settings_but_seed_and_reward() -> None:
    per_uav = Member(lambda ctx: -ctx.per_uav_max(ctx.backlog_after) / 1e6, 1, "per_uav")
    with pytest.raises(LaenetError, match="all give team rewards or all rewards per UAV"):
        train_population(load_scenario("fleet-2"), [Member(bottleneck_reward, 0), per_uav], TINY, progress=False)


# ------------------------------------------------------------------------------------- the parts below
@pytest.mark.parametrize("name", ["dist-i", "random", "multi-batch", "fleet-random"])
def test_each_seed_group_of_the_env_plays_the_episodes_of_its_own_env(name: str) -> None:
    scenario = load_scenario(name).with_updates(horizon_slots=9)  # several automatic resets
    seeds, rows = [11, 500, 11], 4
    together = BatchedUAVEnv(scenario, rows * len(seeds), seed=seeds)
    alone = [BatchedUAVEnv(scenario, rows, seed=s) for s in seeds]
    generator = torch.Generator().manual_seed(0)
    for step in range(25):
        action = torch.rand(rows * len(seeds), together.num_uavs, 3, generator=generator, dtype=torch.float64) * 2 - 1
        out = together.step(action)
        for g, env in enumerate(alone):
            part = env.step(action[g * rows : (g + 1) * rows])
            assert torch.equal(out.obs[g * rows : (g + 1) * rows], part.obs), (step, g)
            assert torch.equal(together.seed[g * rows : (g + 1) * rows], env.seed)
        if step == 12:  # a group's state is that of its env alone, and the stack of them the whole
            state = together.state_dict()
            for g, env in enumerate(alone):
                env.load_state_dict(group_state(state, g, len(seeds)))
            together.load_state_dict(stack_group_states([group_state(state, g, len(seeds)) for g in range(3)]))
    with pytest.raises(ValueError, match="do not divide"):
        BatchedUAVEnv(scenario, 10, seed=[1, 2, 3])


@settings(max_examples=25, deadline=None)
@given(
    members=st.integers(1, 4),
    rows=st.integers(1, 9),
    batches=st.integers(1, 4),
    seed=st.integers(0, 2**31 - 1),
)
def test_per_member_statistics_are_each_members_own(members: int, rows: int, batches: int, seed: int) -> None:
    generator = torch.Generator().manual_seed(seed)
    device = torch.device("cpu")
    together = RunningMeanStd((3,), device, members)
    alone = [RunningMeanStd((3,), device) for _ in range(members)]
    scaler = RewardScaler((members, rows), 0.9, 10.0, device, members)
    scalers = [RewardScaler((rows,), 0.9, 10.0, device) for _ in range(members)]
    for _ in range(batches):
        x = torch.randn(members, rows, 3, generator=generator, dtype=torch.float64) * 5 + 2
        reward = torch.randn(members, rows, generator=generator, dtype=torch.float64)
        done = torch.rand(members, rows, generator=generator) < 0.3
        together.update(x)
        scaled = scaler(reward, done)
        for m in range(members):
            alone[m].update(x[m])
            assert torch.equal(scaled[m], scalers[m](reward[m], done[m]))
    for m in range(members):
        state = together.member_state(m)
        assert torch.equal(state["mean"], alone[m].mean) and torch.equal(state["var"], alone[m].var)
        assert state["count"] == alone[m].count
    restacked = RunningMeanStd((3,), device, members)
    restacked.load_member_states([together.member_state(m) for m in range(members)])
    assert torch.equal(restacked.mean, together.mean) and torch.equal(restacked.count, together.count)


# ------------------------------------------------------------------------------------------ laenet train
def test_cli_trains_seeds_together_and_one_after_the_other_to_the_same_files(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    args = ["train", "dist-i", "--reward", "bottleneck", "--steps", "384", "--envs", "8", "--quiet", "--json"]
    code, out, _ = run_cli(capsys, *args, "--seeds", "0-1,5", "--out", str(tmp_path / "together"))
    summary = json.loads(out)
    assert code == 0 and summary["population"] is True and [r["seed"] for r in summary["runs"]] == [0, 1, 5]
    code, _, _ = run_cli(capsys, *args, "--seeds", "0-1,5", "--population", "off", "--out", str(tmp_path / "apart"))
    assert code == 0
    for seed in (0, 1, 5):
        together, apart = tmp_path / "together" / f"seed-{seed}", tmp_path / "apart" / f"seed-{seed}"
        assert (together / POLICY_FILE).read_bytes() == (apart / POLICY_FILE).read_bytes()
        assert json.loads((together / "config.json").read_text())["ppo"]["seed"] == seed
    # an interrupted population resumes from every seed's checkpoint
    with ctrl_c_at_iteration(monkeypatch):
        code, _, err = run_cli(capsys, *args, "--seeds", "0-1,5", "--out", str(tmp_path / "resumed"))
    assert code == 130 and err.count("\n") == 1 and "--resume" in err
    code, _, _ = run_cli(capsys, *args, "--seeds", "0-1,5", "--out", str(tmp_path / "resumed"), "--resume")
    assert code == 0
    for seed in (0, 1, 5):
        resumed = tmp_path / "resumed" / f"seed-{seed}" / POLICY_FILE
        assert resumed.read_bytes() == (tmp_path / "together" / f"seed-{seed}" / POLICY_FILE).read_bytes()
    code, _, err = run_cli(capsys, *args, "--seeds", "0-1", "--seed", "3", "--out", str(tmp_path / "x"))
    assert code == 2 and err.count("\n") == 1 and "--seeds" in err
    code, _, err = run_cli(capsys, *args, "--seeds", "3-1", "--out", str(tmp_path / "x"))
    assert code == 2 and "FIRST-LAST" in err


def test_cli_a_seed_whose_reward_fails_stops_alone_with_exit_status_2(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    reward = tmp_path / "late_nan.py"
    reward.write_text(  # the members' calls alternate (seed 0, seed 1) after one check each: call 20 is seed 1's
        "from laenet.model.rewards import bottleneck_reward\n\n"
        "CALLS = [0]\n\n"
        "def reward(ctx):\n"
        "    CALLS[0] += 1\n"
        "    value = bottleneck_reward(ctx)[0]\n"
        "    return value * float('nan') if CALLS[0] == 20 else value\n"
    )
    out = tmp_path / "runs"
    args = ["--steps", "256", "--envs", "8", "--seeds", "0-1", "--out", str(out), "--quiet"]
    code, _, err = run_cli(capsys, "train", "dist-i", "--reward", f"{reward}:reward", *args)
    assert code == 2 and err.count("\n") == 1 and "seed(s) 1 stopped" in err and "NaN" in err
    assert (out / "seed-0" / POLICY_FILE).is_file() and not (out / "seed-0" / STOPPED_FILE).exists()
    assert not (out / "seed-1" / POLICY_FILE).exists() and "NaN" in (out / "seed-1" / STOPPED_FILE).read_text()


# --------------------------------------------------------------------------------------- laenet reproduce
def test_the_executor_trains_the_runs_of_one_configuration_as_one_population(tmp_path: Path) -> None:
    def context(name: str, population: bool, llara: str = "risk_aware") -> Context:
        executor = Executor(tmp_path / name / "cache", workers=1, population=population)
        return Context(out=tmp_path / name, budget=BUDGETS["tiny"], executor=executor, seeds=2, llara_reward=llara)

    scenario = load_scenario("dist-ii")
    together = context("together", True)
    runs = list(together.training_runs(scenario).values())  # ppo and llara, seeds 0 and 1
    assert [len(unit) for unit in together.executor.units(runs)] == [4]
    assert [len(unit) for unit in Executor(tmp_path / "two", workers=2).units(runs)] == [2, 2]  # both workers busy
    apart = context("apart", False)
    assert [len(unit) for unit in apart.executor.units(runs)] == [1, 1, 1, 1]
    for a, b in zip(together.map(runs), apart.map(list(apart.training_runs(scenario).values())), strict=True):
        assert a["files"]["policy.pt"] == b["files"]["policy.pt"]
        assert a["evaluation"] == b["evaluation"]
        assert [r["eval_latency_s"] for r in a["history"]] == [r["eval_latency_s"] for r in b["history"]]
    # a reward that fails its check fails its own runs; the others of the population are cached
    broken = tmp_path / "broken.py"
    broken.write_text("def reward(ctx):\n    raise ValueError('no reward here')\n")
    failing = context("failing", True, f"{broken}:reward")
    with pytest.raises(RunFailed, match=r"2 run\(s\) failed; .*no reward here"):
        failing.map(list(failing.training_runs(scenario).values()))
    assert failing.executor.executed == 2


@pytest.mark.parametrize("name, net", [("dist-i", "mlp"), ("fleet-2", "mlp"), ("fleet-2", "set")])
def test_the_learning_curve_is_the_evaluator_of_the_policy_it_saves(name: str, net: str) -> None:
    # the curve evaluates the members side by side on one env; each number is its policy's on the evaluator
    scenario = load_scenario(name)
    config = PPOConfig.for_net(**{**TINY.to_dict(), "policy_net": net, "hidden": 16})
    results = train_population(
        scenario, [Member(bottleneck_reward, 0), Member(risk_aware_reward, 1)], config, progress=False
    )
    for result in results:
        assert isinstance(result, TrainResult)
        alone = evaluate_policy(scenario, result.policy, config.eval_episodes, config.eval_seed)
        assert result.final_eval_latency_s == alone.latency_mean_s


def test_a_round_splits_into_populations_of_one_scenario_and_configuration() -> None:
    dist_i, dist_ii = (load_scenario(name).model_dump(mode="json") for name in ("dist-i", "dist-ii"))
    config, other = EvaluationConfig(), EvaluationConfig(train_steps=4096)

    def job(key: str, scenario: dict, evaluation: EvaluationConfig) -> TrainingJob:
        return TrainingJob(key, key, 0, "bottleneck", scenario, evaluation)

    jobs = [job(f"a{i}", dist_i, config) for i in range(5)] + [job("b", dist_ii, config), job("c", dist_i, other)]
    keys = [[j.key for j in part] for part in split_round(jobs, 2)]
    assert keys == [["a0", "a1", "a2"], ["a3", "a4"], ["b"], ["c"]]
    assert [[j.key for j in part] for part in split_round(jobs, 1)] == [["a0", "a1", "a2", "a3", "a4"], ["b"], ["c"]]
