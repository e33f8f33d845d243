"""GAE-PPO trainer, rewards and ``laenet train`` (issue 4)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from cli_runner import ctrl_c_at_iteration, run_cli

from laenet.cli import main
from laenet.commands.common import MAX_EPISODES
from laenet.env.core import BatchedUAVEnv
from laenet.env.evaluation import evaluate_policy
from laenet.errors import LaenetError
from laenet.model.rewards import RewardContext, bottleneck_reward, risk_aware_reward, value_at_risk
from laenet.model.scenario import Scenario, load_scenario
from laenet.model.seeds import (
    EPISODE_SEED_MAX,
    TRAINING_EPISODES_PER_SEED,
    TRAINING_SEED_MAX,
    TRAINING_SEED_MIN,
    training_episode_seed,
)
from laenet.rl.agent import Agent
from laenet.rl.config import PPOConfig
from laenet.rl.gae import compute_gae
from laenet.rl.loss import DIAGNOSTICS, Minibatch, ppo_loss
from laenet.rl.methods import make_policy
from laenet.rl.policy_io import POLICY_FILE, PPOPolicy, load_policy
from laenet.rl.population import PopulationAgent
from laenet.rl.ppo import PPOTrainer
from laenet.rl.reward_check import POLICY_NAMES
from laenet.rl.rollout import RolloutBatch
from laenet.rl.rundir import CHECKPOINT_FILE
from laenet.rl.trainer import train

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


@pytest.fixture(scope="module")
def dist_i():
    return load_scenario("dist-i")


def curve(history: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in TIMING_KEYS} for row in history]


def assert_same_parameters(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for key in sa:
        assert torch.equal(sa[key], sb[key]), key


# ---------------------------------------------------------------------------------------------- GAE
GAMMA, LAM = 0.9, 0.8
REWARDS = [1.0, 2.0, 3.0]
VALUES = [0.5, 1.0, 1.5]


def gae(rewards: list[float], dones: list[bool], next_value: float) -> tuple[torch.Tensor, torch.Tensor]:
    column = lambda xs, dtype=torch.float64: torch.tensor(xs, dtype=dtype)[:, None]  # noqa: E731
    return compute_gae(
        column(rewards),
        column(VALUES),
        column(dones, torch.bool),
        torch.tensor([next_value], dtype=torch.float64),
        GAMMA,
        LAM,
    )


def test_gae_terminal_chain_does_not_bootstrap() -> None:
    # delta2 = 3 - 1.5 = 1.5 (terminal: next_value 10 ignored)      A2 = 1.5
    # delta1 = 2 + 0.9 * 1.5 - 1.0 = 2.35                           A1 = 2.35 + 0.72 * 1.5 = 3.43
    # delta0 = 1 + 0.9 * 1.0 - 0.5 = 1.4                            A0 = 1.4 + 0.72 * 3.43 = 3.8696
    adv, ret = gae(REWARDS, [False, False, True], next_value=10.0)
    torch.testing.assert_close(adv[:, 0], torch.tensor([3.8696, 3.43, 1.5], dtype=torch.float64))
    torch.testing.assert_close(ret[:, 0], torch.tensor([4.3696, 4.43, 3.0], dtype=torch.float64))


def test_gae_truncated_chain_bootstraps_through_the_reward() -> None:
    # truncated at step 2 with V(final_obs) = 2: the trainer's reward is 3 + 0.9 * 2 = 4.8
    # delta2 = 4.8 - 1.5 = 3.3                                      A2 = 3.3
    # delta1 = 2.35                                                 A1 = 2.35 + 0.72 * 3.3 = 4.726
    # delta0 = 1.4                                                  A0 = 1.4 + 0.72 * 4.726 = 4.80272
    adv, ret = gae([1.0, 2.0, 3.0 + GAMMA * 2.0], [False, False, True], next_value=10.0)
    torch.testing.assert_close(adv[:, 0], torch.tensor([4.80272, 4.726, 3.3], dtype=torch.float64))
    torch.testing.assert_close(ret[:, 0], torch.tensor([5.30272, 5.726, 4.8], dtype=torch.float64))


def test_gae_episode_boundary_inside_the_rollout() -> None:
    # episode ends after step 0; steps 1-2 continue into next_value = 2
    # delta2 = 3 + 0.9 * 2 - 1.5 = 3.3  A2 = 3.3;  A1 = 2.35 + 0.72 * 3.3 = 4.726;  A0 = delta0 = 1 - 0.5 = 0.5
    adv, _ = gae(REWARDS, [True, False, False], next_value=2.0)
    torch.testing.assert_close(adv[:, 0], torch.tensor([0.5, 4.726, 3.3], dtype=torch.float64))


def test_gae_on_reward_columns_is_gae_of_each_column() -> None:
    # per-UAV rewards (T, E, W) share their env's dones: each column is the single-reward GAE of that column
    gen = torch.Generator().manual_seed(0)
    rewards, values = torch.randn(6, 3, 2, generator=gen), torch.randn(6, 3, 2, generator=gen)
    dones, next_value = torch.rand(6, 3, generator=gen) < 0.3, torch.randn(3, 2, generator=gen)
    adv, ret = compute_gae(rewards, values, dones, next_value, GAMMA, LAM)
    for w in range(2):
        adv_w, ret_w = compute_gae(rewards[..., w], values[..., w], dones, next_value[:, w], GAMMA, LAM)
        assert torch.equal(adv[..., w], adv_w) and torch.equal(ret[..., w], ret_w)


def test_rollout_bootstraps_truncated_and_not_terminated_episodes(dist_i) -> None:
    scenario = dist_i.with_updates(horizon_slots=17)  # some episodes end before slot 17, others are cut
    config = PPOConfig(num_envs=16, num_steps=40, num_minibatches=4, norm_reward=False)
    trainer = PPOTrainer(scenario, lambda ctx: torch.ones(ctx.slot.shape[0], dtype=torch.float64), config)
    weights = trainer.agent.parameters(grad=False)
    with torch.no_grad():  # V == 0.25 everywhere
        weights["critic.4.weight"].zero_()
        weights["critic.4.bias"].fill_(0.25)
    rollout = trainer.collect_rollout()
    bootstrapped = rollout.rewards == torch.tensor(1.0 + config.gamma * 0.25, dtype=torch.float32)
    assert bool(((rollout.rewards == 1.0) | bootstrapped).all())
    assert bool(rollout.dones[bootstrapped].all())
    assert int(bootstrapped.sum()) > 0 and int((rollout.dones & ~bootstrapped).sum()) > 0


def test_ratio_is_exactly_one_on_the_first_minibatch(dist_i) -> None:
    config = PPOConfig(num_envs=16, num_steps=32, num_minibatches=4)
    trainer = PPOTrainer(dist_i, bottleneck_reward, config)
    rollout = trainer.collect_rollout()
    order = torch.randperm(config.batch_size, generator=torch.Generator().set_state(trainer.generators[0].get_state()))
    mb = order[: config.minibatch_size]
    batch = RolloutBatch(rollout, trainer.env.obs_dim, trainer.env.act_dim, trainer.num_uavs)
    terms = ppo_loss(trainer.agent, batch.minibatch(mb[None]), config)
    assert bool((terms.ratio == 1.0).all())
    assert float(terms.approx_kl) == 0.0 and float(terms.clip_fraction) == 0.0


# ------------------------------------------------------------------------------------------- rewards
def tiny_context() -> RewardContext:
    """E = 2 episodes, N = 4 users, backlogs in Mbit, distances in m."""
    mbit = 1.0e6
    before = torch.tensor([[10.0, 20.0, 30.0, 40.0], [5.0, 0.0, 12.0, 3.0]], dtype=torch.float64) * mbit
    sent = torch.tensor([[2.0, 4.0, 6.0, 8.0], [5.0, 0.0, 2.0, 1.0]], dtype=torch.float64) * mbit
    dist_before = torch.tensor([[100.0, 200.0, 300.0, 500.0], [400.0, 50.0, 300.0, 80.0]], dtype=torch.float64)
    dist_after = torch.tensor([[90.0, 210.0, 280.0, 420.0], [390.0, 60.0, 310.0, 70.0]], dtype=torch.float64)
    zeros2 = torch.zeros(2, 4, dtype=torch.float64)
    return RewardContext(
        backlog_before=before,
        backlog_after=before - sent,
        bits_sent=sent,
        rate=sent,
        payload=before.max() + zeros2,
        finished=(before - sent) <= 0,
        uav_before=torch.zeros(2, 3, dtype=torch.float64),
        uav_after=torch.zeros(2, 3, dtype=torch.float64),
        users=torch.zeros(2, 4, 3, dtype=torch.float64),
        dist_before=dist_before,
        dist_after=dist_after,
        slot=torch.zeros(2, dtype=torch.int64),
        slot_s=1.0,
        horizon_slots=50,
        max_speed_xy=100.0,
        max_speed_z=20.0,
    )


def test_value_at_risk_is_the_empirical_quantile() -> None:
    values = torch.tensor([[32.0, 8.0, 24.0, 16.0]])
    # inf{tau: #{v <= tau} / 4 >= q}: the ceil(4 q)-th smallest value
    for q, expected in [(0.25, 8.0), (0.26, 16.0), (0.5, 16.0), (0.75, 24.0), (0.76, 32.0), (1.0, 32.0)]:
        assert float(value_at_risk(values, q)[0]) == expected, q


def test_risk_aware_reward_by_hand() -> None:
    reward, parts = risk_aware_reward(tiny_context())
    # env 0: after = [8, 16, 24, 32] -> VaR_0.75 = 24; 0.5 * (2+4+6+8) = 10; worst before = user 3: 0.1 * (500-420) = 8
    # env 1: after = [0, 0, 10, 2]   -> VaR_0.75 = 2;  0.5 * (5+0+2+1) = 4;  worst before = user 2: 0.1 * (300-310) = -1
    torch.testing.assert_close(parts["tail_backlog"], torch.tensor([-24.0, -2.0], dtype=torch.float64))
    torch.testing.assert_close(parts["throughput"], torch.tensor([10.0, 4.0], dtype=torch.float64))
    torch.testing.assert_close(parts["approach"], torch.tensor([8.0, -1.0], dtype=torch.float64))
    torch.testing.assert_close(reward, torch.tensor([-6.0, 1.0], dtype=torch.float64))


def test_bottleneck_reward_by_hand() -> None:
    reward, _ = bottleneck_reward(tiny_context())
    torch.testing.assert_close(reward, torch.tensor([-32.0, -10.0], dtype=torch.float64))


# ------------------------------------------------------------------------------------------ training
def test_short_training_beats_the_untrained_policy(dist_i) -> None:
    config = PPOConfig(total_steps=8 * 32 * 64, num_envs=32, num_steps=64, num_minibatches=8, eval_every=8)
    result = train(dist_i, bottleneck_reward, config, progress=False)
    assert result.iterations == 8
    assert result.final_eval_latency_s < result.initial_eval_latency_s - 2.0
    assert result.policy.name == "ppo"


def test_same_seed_gives_the_same_policy_and_another_seed_does_not(dist_i) -> None:
    a = train(dist_i, risk_aware_reward, TINY, progress=False)
    b = train(dist_i, risk_aware_reward, TINY, progress=False)
    assert_same_parameters(a.policy.actor_mean, b.policy.actor_mean)
    assert torch.equal(a.policy.obs_rms.mean, b.policy.obs_rms.mean)
    assert curve(a.history) == curve(b.history)
    c = train(dist_i, risk_aware_reward, PPOConfig(**{**TINY.to_dict(), "seed": 1}), progress=False)
    assert not torch.equal(a.policy.actor_mean[0].weight, c.policy.actor_mean[0].weight)
    assert a.policy.name == "llara"
    assert {"reward/tail_backlog", "reward/throughput", "reward/approach"} <= set(a.history[1])


def test_resume_continues_the_same_curve(dist_i, tmp_path: Path) -> None:
    straight = train(dist_i, bottleneck_reward, TINY, out_dir=tmp_path / "straight", progress=False)

    def stop_after_two(row: dict) -> None:
        if row["iteration"] == 2:
            raise KeyboardInterrupt

    run_dir = tmp_path / "interrupted"
    with pytest.raises(KeyboardInterrupt):
        train(dist_i, bottleneck_reward, TINY, out_dir=run_dir, progress=False, on_iteration=stop_after_two)
    assert torch.load(run_dir / CHECKPOINT_FILE, weights_only=True)["iteration"] == 2
    assert not (run_dir / POLICY_FILE).exists()
    resumed = train(dist_i, bottleneck_reward, TINY, out_dir=run_dir, progress=False, resume=True)
    assert resumed.iterations == straight.iterations == 4
    assert_same_parameters(straight.policy.actor_mean, resumed.policy.actor_mean)
    assert curve(straight.history) == curve(resumed.history)
    assert (run_dir / "metrics.csv").read_text().count("\n") == 1 + 5
    with pytest.raises(LaenetError, match="other PPO settings"):
        train(
            dist_i,
            bottleneck_reward,
            PPOConfig(**{**TINY.to_dict(), "seed": 3}),
            out_dir=run_dir,
            progress=False,
            resume=True,
        )


def interrupted_then_resumed(scenario, config: PPOConfig, run_dir: Path, stop_at: int):
    """Train until iteration ``stop_at``, interrupt (Ctrl-C), resume from the checkpoint to the end."""

    def stop(row: dict) -> None:
        if row["iteration"] == stop_at:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(scenario, bottleneck_reward, config, out_dir=run_dir, progress=False, on_iteration=stop)
    return train(scenario, bottleneck_reward, config, out_dir=run_dir, progress=False, resume=True)


@pytest.mark.parametrize(
    "name, zeta", [("dist-i", 200.0), ("random", 0.0), ("random", 200.0), ("multi-batch", 0.0), ("multi-batch", 200.0)]
)
def test_resume_is_bitwise_on_every_layout(name: str, zeta: float, tmp_path: Path) -> None:
    # a horizon of 12 slots ends and restarts episodes inside every rollout of 16 slots, so the resets after the
    # resume write the per-user parameters (random layouts, batches, ARPO powers) that the checkpoint restored
    scenario = load_scenario(name).with_updates(objective={"zeta": zeta}, horizon_slots=12)
    config = PPOConfig(**{**TINY.to_dict(), "checkpoint_every": 3})
    straight = train(scenario, bottleneck_reward, config, progress=False)
    resumed = interrupted_then_resumed(scenario, config, tmp_path / "run", stop_at=2)
    assert_same_parameters(straight.policy.actor_mean, resumed.policy.actor_mean)
    assert torch.equal(straight.policy.obs_rms.mean, resumed.policy.obs_rms.mean)
    assert curve(straight.history) == curve(resumed.history)


def test_env_state_dict_restores_the_views_of_the_per_user_parameters() -> None:
    scenario = load_scenario("random").with_updates(objective={"zeta": 200.0})
    env = BatchedUAVEnv(scenario, 4, seed=5)
    twin = BatchedUAVEnv(scenario, 4, seed=99)
    for _ in range(7):
        env.step(torch.ones(4, 3, dtype=env.dtype))
    twin.load_state_dict(env.state_dict())
    for name in ("power", "bandwidth", "processing", "downlink"):
        assert getattr(twin, name).data_ptr() != getattr(env, name).data_ptr()
        assert getattr(twin, name)._base is twin.params.per_user  # a view again, updated by automatic resets
    generator = torch.Generator().manual_seed(0)
    for _ in range(60):  # several automatic resets (horizon 50) with new random layouts and ARPO powers
        action = torch.rand(4, 3, generator=generator, dtype=env.dtype) * 2 - 1
        a, b = env.step(action), twin.step(action)
        assert torch.equal(a.obs, b.obs) and torch.equal(a.reward, b.reward)
        assert torch.equal(env.power, twin.power) and torch.equal(env.users, twin.users)


def test_env_state_of_an_earlier_version_is_refused() -> None:
    env = BatchedUAVEnv(load_scenario("dist-i"), 2)
    earlier = {key: value for key, value in env.state_dict().items() if key != "format"}  # unversioned: /1
    with pytest.raises(ValueError, match="laenet-env-state/1 is of another version"):
        env.load_state_dict(earlier)


def test_cli_resume_refuses_a_checkpoint_of_an_earlier_version(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = {
        "ppo": PPOConfig().to_dict(),
        "reward": "bottleneck",
        "scenario": load_scenario("dist-i").model_dump(mode="json"),
    }
    (tmp_path / "config.json").write_text(json.dumps(config))
    torch.save({"format": "laenet-ppo-checkpoint/3"}, tmp_path / CHECKPOINT_FILE)
    code, _, err = run_cli(capsys, "train", "dist-i", "--out", str(tmp_path), "--resume")
    assert code == 2 and err.count("\n") == 1
    assert "format laenet-ppo-checkpoint/3, this laenet reads laenet-ppo-checkpoint/4" in err


def test_trained_policy_is_a_policy_for_the_evaluator(dist_i, tmp_path: Path) -> None:
    train(dist_i, bottleneck_reward, TINY, out_dir=tmp_path, progress=False)
    policy = make_policy(str(tmp_path), dist_i)
    assert isinstance(policy, PPOPolicy) and policy.name == "ppo" and policy.resources == "arpo"
    result = evaluate_policy(dist_i, policy, episodes=4, seed=10_000)
    assert result.latency_s.shape == (4,)
    env = BatchedUAVEnv(dist_i, 3)
    action = policy.act(env.reset(), env)
    assert action.shape == (3, 3) and float(action.abs().max()) <= 1.0
    three_users = dist_i.with_updates(users=[u.model_dump() for u in dist_i.users[:3]])
    small = BatchedUAVEnv(three_users, 2)
    with pytest.raises(LaenetError, match="observations of size 29"):
        policy.act(small.reset(), small)


def test_load_policy_without_a_policy_is_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(LaenetError, match="no policy"):
        load_policy(tmp_path)


def test_training_on_a_random_layout(tmp_path: Path) -> None:
    result = train(load_scenario("random"), risk_aware_reward, TINY, progress=False)
    assert result.iterations == 4 and result.final_eval_latency_s > 0


# ----------------------------------------------------------------------------------------------- CLI


@pytest.mark.parametrize(
    "body, message",
    [
        (None, "does not exist"),
        ("def other(ctx):\n    return ctx.slot * 1.0\n", "has no function 'reward'"),
        ("def reward(ctx):\n    return ctx.backlog_after\n", "shape (2, 4), expected (2,)"),
        ("def reward(ctx):\n    return ctx.slot * float('nan')\n", "NaN"),
        ("def reward(ctx):\n    return ctx.no_such_field\n", "raised AttributeError"),
    ],
)
def test_cli_bad_reward_exits_2_and_writes_nothing(
    body: str | None, message: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    reward_file = tmp_path / "my_reward.py"
    if body is not None:
        reward_file.write_text(body)
    run_dir = tmp_path / "run"
    code, out, err = run_cli(capsys, "train", "dist-i", "--reward", f"{reward_file}:reward", "--out", str(run_dir))
    assert code == 2
    assert err.count("\n") == 1 and message in err
    assert not run_dir.exists()


def test_cli_train_resume_and_interrupt(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    run_dir = tmp_path / "run"
    args = [
        "train",
        "dist-i",
        "--reward",
        "risk_aware",
        "--steps",
        "384",
        "--envs",
        "8",
        "--eval-every",
        "1",
        "--out",
        str(run_dir),
        "--quiet",
    ]
    with ctrl_c_at_iteration(monkeypatch):
        code, _, err = run_cli(capsys, *args)
    assert code == 130 and err.count("\n") == 1 and "--resume" in err
    assert torch.load(run_dir / CHECKPOINT_FILE, weights_only=True)["iteration"] == 1

    code, _, err = run_cli(capsys, *args)
    assert code == 2 and "not empty" in err
    code, _, err = run_cli(capsys, *args, "--resume", "--steps", "1024")
    assert code == 2 and "--steps" in err

    code, out, _ = run_cli(capsys, *args, "--resume", "--json")
    assert code == 0
    summary = json.loads(out)
    assert summary["policy"] == "llara" and summary["iterations"] == 3
    config = json.loads((run_dir / "config.json").read_text())
    assert config["reward"] == "risk_aware" and config["ppo"]["num_envs"] == 8
    assert load_policy(run_dir).name == "llara"


def test_cli_compile_trains_the_eager_policy_within_float_tolerance_and_resumes_with_it(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    # --compile: torch.compile of the loss and its gradient; the same algorithm, so the same policy up to the
    # compiled kernels' rounding, and a run interrupted and resumed keeps the setting of its checkpoint
    def args(out: Path) -> list[str]:
        return ["train", "dist-i", "--reward", "bottleneck", "--steps", "384", "--envs", "8", "--out", str(out)]

    eager, compiled = tmp_path / "eager", tmp_path / "compiled"
    assert run_cli(capsys, *args(eager), "--quiet")[0] == 0
    with ctrl_c_at_iteration(monkeypatch):
        assert run_cli(capsys, *args(compiled), "--quiet", "--compile")[0] == 130
    assert json.loads((compiled / "config.json").read_text())["ppo"]["compile"] is True
    assert run_cli(capsys, *args(compiled), "--quiet", "--resume")[0] == 0
    a, b = load_policy(eager).actor_mean.state_dict(), load_policy(compiled).actor_mean.state_dict()
    for name in a:
        torch.testing.assert_close(b[name], a[name], rtol=1e-4, atol=1e-5, msg=name)


class Killed(BaseException):
    """A kill -9: no handler runs, nothing more is written."""


def test_a_run_killed_before_its_first_checkpoint_starts_afresh(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    run_dir = tmp_path / "run"
    args = [
        "train",
        "dist-i",
        "--reward",
        "bottleneck",
        "--steps",
        "1024",
        "--envs",
        "8",
        "--out",
        str(run_dir),
        "--quiet",
    ]
    original = PPOTrainer.run_iteration

    def killed(self: PPOTrainer) -> list[dict]:
        raise Killed

    monkeypatch.setattr(PPOTrainer, "run_iteration", killed)
    with pytest.raises(Killed):
        main(args)
    assert (run_dir / "config.json").is_file() and not (run_dir / CHECKPOINT_FILE).exists()
    monkeypatch.setattr(PPOTrainer, "run_iteration", original)
    code, _, err = run_cli(capsys, *args)
    assert code == 0
    assert err.count("\n") == 1 and "stopped before its first checkpoint; starting afresh" in err
    assert load_policy(run_dir).name == "ppo"
    code, _, err = run_cli(capsys, *args)  # a finished run is kept ...
    assert code == 2 and "not empty" in err and "--overwrite" in err
    code, _, err = run_cli(capsys, *args, "--overwrite")  # ... unless asked
    assert code == 0 and "(--overwrite); starting afresh" in err
    (run_dir / "notes.txt").write_text("mine")  # a folder with files of the user's is never emptied
    code, _, err = run_cli(capsys, *args, "--overwrite")
    assert code == 2 and "not empty" in err and (run_dir / "notes.txt").exists()


def test_the_first_checkpoint_follows_the_first_iteration(dist_i, tmp_path: Path) -> None:
    config = PPOConfig(**{**TINY.to_dict(), "checkpoint_every": 10})

    def kill_in_second(row: dict) -> None:
        if row["iteration"] == 2:
            raise Killed

    with pytest.raises(Killed):
        train(dist_i, bottleneck_reward, config, out_dir=tmp_path, progress=False, on_iteration=kill_in_second)
    assert torch.load(tmp_path / CHECKPOINT_FILE, weights_only=True)["iteration"] == 1


def test_training_never_plays_an_evaluation_episode() -> None:
    # the lowest training episode seed of any run is above every seed an evaluation can name plus its episodes
    lowest = training_episode_seed(TRAINING_SEED_MIN)
    assert lowest == 2**62 > EPISODE_SEED_MAX + MAX_EPISODES
    assert training_episode_seed(-1) + TRAINING_EPISODES_PER_SEED == training_episode_seed(0)
    highest = training_episode_seed(TRAINING_SEED_MAX) + TRAINING_EPISODES_PER_SEED - 1
    assert highest < 2**63  # int64 episode seeds
    trainer = PPOTrainer(load_scenario("dist-i"), bottleneck_reward, PPOConfig(**{**TINY.to_dict(), "seed": -1}))
    assert int(trainer.env.seed.min()) == training_episode_seed(-1) >= 2**62
    with pytest.raises(LaenetError, match="PPO seed must lie in"):
        PPOConfig(seed=2**31)


def test_cli_resume_needs_a_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "config.json").write_text(
        json.dumps(
            {
                "ppo": PPOConfig().to_dict(),
                "reward": "bottleneck",
                "scenario": load_scenario("dist-i").model_dump(mode="json"),
            }
        )
    )
    code, _, err = run_cli(capsys, "train", "dist-i", "--out", str(tmp_path), "--resume")
    assert code == 2 and "no checkpoint" in err


@pytest.mark.slow
@pytest.mark.parametrize(
    "scenario_name, reward",
    [
        ("dist-i", bottleneck_reward),
        ("dist-i", risk_aware_reward),
        ("dist-ii", bottleneck_reward),
        ("dist-ii", risk_aware_reward),
    ],
)
def test_budget_training_beats_gh(scenario_name: str, reward, tmp_path: Path) -> None:
    scenario = load_scenario(scenario_name)
    result = train(scenario, reward, PPOConfig(), progress=False)
    gh = evaluate_policy(scenario, make_policy("gh", scenario), episodes=200, seed=0).latency_mean_s
    assert evaluate_policy(scenario, result.policy, episodes=200, seed=0).latency_mean_s < gh


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_training_on_cuda_is_deterministic(dist_i) -> None:
    config = PPOConfig(**{**TINY.to_dict(), "device": "cuda"})
    a = train(dist_i, bottleneck_reward, config, progress=False)
    b = train(dist_i, bottleneck_reward, config, progress=False)
    assert_same_parameters(a.policy.actor_mean, b.policy.actor_mean)
    assert a.policy.device.type == "cuda"


def test_cli_tensorboard_without_the_package_exits_2_before_writing(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "tensorboard" else real(name, *a))
    run_dir = tmp_path / "run"
    code, out, err = run_cli(
        capsys,
        "train",
        "dist-i",
        "--reward",
        "bottleneck",
        "--steps",
        "256",
        "--envs",
        "4",
        "--out",
        str(run_dir),
        "--tensorboard",
    )
    assert (code, out) == (2, "")
    assert err.count("\n") == 1 and "pip install 'laenet[tensorboard]'" in err
    assert not run_dir.exists()


def test_tensorboard_event_files_hold_the_metrics_rows(tmp_path: Path) -> None:
    pytest.importorskip("tensorboard", reason="the optional tensorboard package is not installed")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    config = PPOConfig(total_steps=512, num_envs=4, num_steps=64, eval_every=1, eval_episodes=4)
    train(load_scenario("dist-i"), bottleneck_reward, config, out_dir=tmp_path, progress=False, tensorboard=True)
    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    header, *rows = [line.split(",") for line in (tmp_path / "metrics.csv").read_text().splitlines()]
    for name in ("eval_latency_s", "policy_loss", "steps_per_s"):
        logged = {event.step: event.value for event in events.Scalars(name)}
        column = header.index(name)
        expected = {int(row[1]): float(row[column]) for row in rows if row[column]}
        assert logged.keys() == expected.keys() and expected
        assert all(abs(logged[step] - value) <= 1e-6 * max(1.0, abs(value)) for step, value in expected.items())


def test_log_prob_and_entropy_are_those_of_the_normal_distribution() -> None:
    agent = Agent(29, 3, seed=3)
    with torch.no_grad():
        agent.actor_logstd.copy_(torch.tensor([[-0.5, 0.0, 0.7]]))
    obs = torch.randn(16, 29, generator=torch.Generator().manual_seed(0))
    action, log_prob, entropy, value = agent.get_action_and_value(obs, generator=torch.Generator().manual_seed(1))
    dist = agent.distribution(obs)
    assert torch.equal(log_prob, dist.log_prob(action).sum(dim=1))
    assert torch.equal(entropy, dist.entropy().sum(dim=1))
    assert torch.equal(value, agent.get_value(obs))


def reference_loss(agent: Agent, mb: Minibatch, config: PPOConfig) -> torch.Tensor:
    """CleanRL's loss of one agent on one member's minibatch, written with torch.distributions.Normal and the
    agent's nn.Linear modules: the independent reference of the population's loss and its gradient."""
    obs, actions, old_logprobs, advantages, returns, old_values, states = mb
    mean = agent.actor_mean(obs)
    dist = torch.distributions.Normal(mean, agent.actor_logstd.expand_as(mean).exp())
    logratio = dist.log_prob(actions).sum(1) - old_logprobs
    ratio = logratio.exp()
    if config.norm_adv:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    eps = config.clip_coef
    policy_loss = torch.max(-advantages * ratio, -advantages * torch.clamp(ratio, 1 - eps, 1 + eps)).mean()
    value = agent.critic(obs if states is None else states)
    value = value.reshape(returns.shape)
    if config.clip_vloss:
        clipped = old_values + torch.clamp(value - old_values, -eps, eps)
        value_loss = 0.5 * torch.max((value - returns) ** 2, (clipped - returns) ** 2).mean()
    else:
        value_loss = 0.5 * ((value - returns) ** 2).mean()
    return policy_loss - config.ent_coef * dist.entropy().sum(1).mean() + config.vf_coef * value_loss


@pytest.mark.parametrize(
    "clip_vloss, ent_coef, value_dim, hidden_layers",
    [(True, 0.0, 1, 2), (False, 0.01, 1, 2), (True, 0.0, 2, 2), (True, 0.01, 1, 1), (True, 0.0, 2, 3)],
)
def test_population_gradient_is_each_members_gradient_of_the_reference_loss(
    clip_vloss: bool, ent_coef: float, value_dim: int, hidden_layers: int
) -> None:
    # three members, K = 2 UAVs sharing each actor (one row per UAV), a centralised critic on a state of another
    # size: autograd through the batched forward and loss gives each member the gradient of its own loss
    p, n, k, obs_dim, state_dim = 3, 48, 2, 11, 7
    gen = torch.Generator().manual_seed(3)
    randn = lambda *shape: torch.randn(*shape, generator=gen, dtype=torch.float64)  # noqa: E731
    agents = [
        Agent(obs_dim, 3, seed=s, state_dim=state_dim, value_dim=value_dim, hidden_layers=hidden_layers).double()
        for s in (5, 6, 7)
    ]
    with torch.no_grad():
        for agent in agents:
            agent.actor_logstd.copy_(0.3 * randn(1, 3))
    population = PopulationAgent(agents)
    obs, state, actions = randn(p, n * k, obs_dim), randn(p, n, state_dim), randn(p, n * k, 3)
    with torch.no_grad():
        _, logprobs, _, values = population.get_action_and_value(obs, actions, state=state)
    old_logprobs = logprobs + 0.3 * randn(*logprobs.shape)
    old_values = values + 0.3 * randn(*values.shape)
    minibatch = Minibatch(
        obs, actions, old_logprobs, randn(p, n * k), old_values + randn(*values.shape), old_values, state
    )
    config = PPOConfig(clip_vloss=clip_vloss, ent_coef=ent_coef)
    terms = ppo_loss(population, minibatch, config, population.parameters(grad=True))
    assert bool(((terms.clip_fraction > 0.05) & (terms.clip_fraction < 0.95)).all())  # both branches exercised
    (grad,) = torch.autograd.grad(terms.loss.sum(), population.flat)
    for m, agent in enumerate(agents):
        loss = reference_loss(agent, Minibatch(*(x[m] for x in minibatch)), config)
        torch.testing.assert_close(terms.loss[m], loss.detach(), rtol=1e-12, atol=1e-14)
        expected = torch.autograd.grad(loss, list(agent.parameters()))
        for (name, _), want, got in zip(
            agent.named_parameters(), expected, population.views(grad).values(), strict=True
        ):
            torch.testing.assert_close(got[m], want, rtol=1e-10, atol=1e-13, msg=name)
    assert terms.diagnostics().shape == (p, len(DIAGNOSTICS))


# ------------------------------------------------------------------------------------------------- MAPPO
def test_one_uav_written_as_a_fleet_trains_bit_for_bit_the_single_uav_policy(dist_i) -> None:
    data = dist_i.model_dump()
    data["uavs"] = [dict(data["uav"])]
    fleet_of_one = Scenario.model_validate(data)
    assert fleet_of_one.num_uavs == 1
    a = train(dist_i, bottleneck_reward, TINY, progress=False)
    b = train(fleet_of_one, bottleneck_reward, TINY, progress=False)
    assert_same_parameters(a.policy.actor_mean, b.policy.actor_mean)
    assert curve(a.history) == curve(b.history)


def test_mappo_on_fleet_2_shares_one_actor_and_resumes_bitwise(tmp_path: Path) -> None:
    fleet = load_scenario("fleet-2")
    config = PPOConfig(**{**TINY.to_dict(), "checkpoint_every": 3})
    trainer = PPOTrainer(fleet, bottleneck_reward, config)
    assert trainer.agent.template.actor_mean[0].in_features == trainer.env.obs_dim  # one UAV's observation
    assert trainer.agent.template.critic[0].in_features == trainer.env.state_dim != trainer.env.obs_dim
    rollout = trainer.collect_rollout()
    shape = (config.num_steps, 1, config.num_envs)  # slots, members, envs
    assert rollout.logprobs.shape == (*shape, 2)
    assert rollout.states.shape == (*shape, trainer.env.state_dim)
    assert rollout.values.shape == rollout.rewards.shape == shape  # team reward
    straight = train(fleet, bottleneck_reward, config, progress=False)
    resumed = interrupted_then_resumed(fleet, config, tmp_path / "run", stop_at=2)
    assert_same_parameters(straight.policy.actor_mean, resumed.policy.actor_mean)
    assert curve(straight.history) == curve(resumed.history)
    env = BatchedUAVEnv(fleet, 3, seed=0)
    action = resumed.policy.act(env.reset(), env)
    assert action.shape == (3, 2, 3)  # the one saved actor acts for every UAV
    policy = load_policy(tmp_path / "run")
    assert torch.equal(policy.act(env.reset(), env), action)


def test_mappo_with_rewards_per_uav_has_a_value_per_uav() -> None:
    fleet = load_scenario("fleet-2")

    def per_uav(ctx: RewardContext) -> torch.Tensor:
        return -ctx.backlog_after.max(dim=1).values[:, None].expand(-1, ctx.num_uavs) / 1e6

    trainer = PPOTrainer(fleet, per_uav, TINY, label="per_uav")
    assert trainer.agent.template.critic[-1].out_features == 2
    rollout = trainer.collect_rollout()
    assert rollout.values.shape == rollout.advantages.shape == (TINY.num_steps, 1, TINY.num_envs, 2)
    (stats,) = trainer.update(rollout)
    assert all(math.isfinite(v) for v in stats.values())


@pytest.mark.parametrize("reward", ["bottleneck", "risk_aware"])
def test_cli_trains_mappo_on_fleet_2_and_its_run_directory_is_a_policy(
    reward: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    run_dir = tmp_path / "run"
    code, out, _ = run_cli(
        capsys,
        "train",
        "fleet-2",
        "--reward",
        reward,
        "--steps",
        "256",
        "--envs",
        "8",
        "--out",
        str(run_dir),
        "--quiet",
        "--json",
    )
    assert code == 0 and json.loads(out)["policy"] == POLICY_NAMES[reward]
    code, out, _ = run_cli(capsys, "evaluate", "fleet-2", "--policy", str(run_dir), "--episodes", "4", "--json")
    summary = json.loads(out)
    assert code == 0 and summary["num_uavs"] == 2 and len(summary["per_uav"]) == 2
    assert summary["separation_violations"] >= 0 and math.isfinite(summary["latency_mean_s"])
