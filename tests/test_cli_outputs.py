"""What the commands print for a researcher: --version, JSON provenance and inputs, evaluate's per-episode
numbers, a warning for a policy trained elsewhere, figure names for --only, one-line usage errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from cli_runner import run_cli

from laenet import __version__
from laenet.commands.reproduce import experiment_name
from laenet.model.rewards import bottleneck_reward
from laenet.model.scenario import load_scenario
from laenet.rl.config import PPOConfig
from laenet.rl.trainer import train


def test_version_and_usage_errors_name_laenet_once(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(capsys, "--version")
    assert code == 0 and out.strip() == f"laenet {__version__}"
    code, _, err = run_cli(capsys, "--no-such-flag")
    assert code == 2 and err == "laenet: error: unrecognized arguments: --no-such-flag\n"
    code, _, err = run_cli(capsys, "solve")
    assert code == 2 and err.startswith("laenet: error: solve: ") and err.count("laenet") == 1


def test_evaluate_help_prints_a_single_percent(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(capsys, "evaluate", "--help")
    assert code == 0 and "95 % CI" in " ".join(out.split()) and "%%" not in out


def test_solve_json_echoes_the_drawn_users_and_its_provenance(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(capsys, "solve", "random", "--seed", "3", "--json", "--bandwidth-hz", "2e6")
    data = json.loads(out)
    assert code == 0 and data["laenet_version"] == __version__ and data["seed"] == 3
    drawn = load_scenario("random").with_users(bandwidth_hz=2e6).episode_users(3)
    assert [u["position"] for u in data["inputs"]["users"]] == [list(u.position) for u in drawn]
    assert {u["bandwidth_hz"] for u in data["inputs"]["users"]} == {2e6}
    assert data["inputs"]["uav_start"] == [-500.0, -500.0, 150.0]
    _, other, _ = run_cli(capsys, "solve", "random", "--seed", "3", "--json")
    assert json.loads(other)["scenario_hash"] != data["scenario_hash"]  # the override is part of the hash
    _, again, _ = run_cli(capsys, "solve", "random", "--seed", "3", "--json", "--bandwidth-hz", "2e6")
    assert json.loads(again)["scenario_hash"] == data["scenario_hash"]


def test_solve_table_caption_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(capsys, "solve", "dist-i", "--zeta", "500")
    assert code == 0 and any(line.startswith("tau* = ") and "(zeta = 500)" in line for line in out.splitlines())


def test_evaluate_json_per_episode_spread_and_users(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(
        capsys, "evaluate", "multi-batch", "--policy", "gh", "--episodes", "5", "--seed", "7", "--json"
    )
    data = json.loads(out)
    rows = data["per_episode"]
    assert code == 0 and len(rows) == 5 * 3  # every batch of every episode
    assert [r["episode_seed"] for r in rows[:4]] == [7, 7, 7, 8] and [r["batch"] for r in rows[:4]] == [0, 1, 2, 0]
    latency = np.array([r["latency_s"] for r in rows])
    assert np.isclose(latency.mean(), data["latency_mean_s"])
    assert np.isclose(latency.std(ddof=1), data["latency_std_s"])
    assert np.isclose(np.median(latency), data["latency_percentiles_s"]["p50"])
    assert data["latency_percentiles_s"]["p5"] <= data["latency_percentiles_s"]["p95"]
    assert len(data["per_user"]) == 3
    assert max(u["total_mean_s"] for u in data["per_user"]) <= data["latency_mean_s"] + 1e-9  # mean of a max
    assert data["trajectory_episode"] == 0 and data["trajectory_episode_seed"] == 7
    assert data["sum_power_w"] == pytest.approx(np.mean([r["sum_power_w"] for r in rows]))


def test_a_policy_trained_on_another_scenario_warns(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = PPOConfig(
        total_steps=256, num_envs=4, num_steps=64, num_minibatches=2, update_epochs=1, eval_every=1, eval_episodes=2
    )
    train(load_scenario("dist-i"), bottleneck_reward, config, out_dir=tmp_path / "run", progress=False)
    code, _, err = run_cli(capsys, "evaluate", "dist-ii", "--policy", str(tmp_path / "run"), "--episodes", "2")
    assert code == 0 and err == (
        f"laenet: warning: the policy in {tmp_path / 'run'} was trained on scenario "
        "'dist-i', which differs from 'dist-ii' in: users\n"
    )
    code, _, err = run_cli(capsys, "evaluate", "dist-i", "--policy", str(tmp_path / "run"), "--episodes", "2")
    assert code == 0 and err == ""


def test_only_accepts_figure_names(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert [experiment_name(n) for n in ("fig8", "Fig. 9", "FIG4", "zeta")] == [
        "zeta",
        "multi_round",
        "resolution",
        "zeta",
    ]
    code, _, err = run_cli(capsys, "reproduce", "--only", "fig11", "--out", str(tmp_path / "out"))
    assert code == 2 and "unknown experiment or figure 'fig11'" in err and err.count("\n") == 1


def test_train_usage_shows_the_reward_as_required(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(capsys, "train", "--help")
    usage = out.split("\n\n")[0]
    assert code == 0 and "--reward REWARD" in usage and "[--reward REWARD]" not in usage and "--resume" in usage


def test_train_help_states_the_trainer_s_own_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    from laenet.rl.config import PPOConfig

    code, out, _ = run_cli(capsys, "train", "--help")
    text = " ".join(out.split())  # argparse wraps the help
    config = PPOConfig()
    assert code == 0
    assert f"environment steps in total (1 to 268435456, default {config.total_steps})" in text
    assert f"parallel episodes (1 to 16384, default {config.num_envs})" in text
    assert f"iterations between deterministic evaluations (1 to 1000000, default {config.eval_every})" in text
    assert "trained with its own defaults (hidden 32, learning_rate 0.0005, init_log_std -1:" in text


def test_design_reward_s_defaults_are_the_loop_s_own() -> None:
    from laenet.cli import build_parser
    from laenet.design.config import DesignConfig, EvaluationConfig

    args = build_parser().parse_args(["design-reward", "dist-i", "--out", "d"])
    loop, evaluation = DesignConfig(), EvaluationConfig()
    given = (args.candidates, args.rounds, args.retries, args.finalists, args.final_seeds, args.seed)
    assert given == (loop.candidates, loop.rounds, loop.retries, loop.finalists, loop.final_seeds, loop.seed)
    assert args.check_timeout == loop.check_time_s
    assert (args.train_steps, args.envs, args.eval_episodes, args.train_timeout) == (
        evaluation.train_steps,
        evaluation.num_envs,
        evaluation.eval_episodes,
        evaluation.train_timeout_s,
    )


def test_train_and_optimize_json_carry_version_hash_and_seed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, _ = run_cli(
        capsys,
        "train",
        "dist-i",
        "--reward",
        "bottleneck",
        "--steps",
        "256",
        "--envs",
        "4",
        "--seed",
        "5",
        "--out",
        str(tmp_path / "run"),
        "--json",
    )
    trained = json.loads(out)
    code2, out2, _ = run_cli(
        capsys, "optimize-trajectory", "dist-i", "--iterations", "2", "--episodes", "2", "--seed", "9", "--json"
    )
    planned = json.loads(out2)
    assert code == 0 and code2 == 0
    assert trained["laenet_version"] == planned["laenet_version"] == __version__
    assert trained["scenario_hash"] == planned["scenario_hash"]  # the same scenario, the same hash
    assert (trained["seed"], planned["seed"]) == (5, 9)
