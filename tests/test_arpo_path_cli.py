"""What path-aware resources must show (docs/model.md "Path-aware ARPO"): ``optimize-trajectory --resources
path`` never worse than ``start`` and strictly better when power has a price and the users are far from the
start; ``evaluate --policy gh --resources path`` never worse on the same episodes; the objective bound below
every method in every episode, in both modes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cli_runner import run_cli

from laenet.evaluate import evaluate_policy
from laenet.methods import make_policy
from laenet.offline import OfflinePolicy, OptimiserSettings, objective_bound
from laenet.ppo import PPOConfig, train
from laenet.rewards import bottleneck_reward
from laenet.scenario import load_scenario

EPISODES = 16


def optimise(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    code, out, err = run_cli(capsys, "optimize-trajectory", *argv, "--iterations", "25", "--episodes",
                             str(EPISODES), "--json")
    assert code == 0, err
    return json.loads(out)


CASES = [(3, 0.0, "rayleigh"), (5, 50.0, "rayleigh"), (8, 1000.0, "none")]
SLOW_CASES = [(k, z, f) for k in (1, 2, 4) for z in (0.0, 10.0, 100.0, 300.0, 1000.0) for f in ("rayleigh", "none")]


def check_path_no_worse(capsys: pytest.CaptureFixture[str], layout: int, zeta: float, fading: str) -> None:
    common = ("random", "--layout-seed", str(layout), "--zeta", str(zeta), "--fading", fading)
    start = optimise(capsys, *common, "--resources", "start")
    path = optimise(capsys, *common, "--resources", "path")
    assert start["resources"] == "start" and path["resources"] == "path"
    for result in (start, path):
        assert result["objective_bound"] <= result["objective"]
        assert result["objective"] == pytest.approx(result["objective_mean"])
    assert path["objective_bound"] == pytest.approx(start["objective_bound"])  # the bound ignores the mode
    # without fading the planner's model is exact, so the best iterate cannot lose; with fading the iterates
    # are compared on draws of their own, so allow the evaluation episodes' noise around a tie
    slack = 1e-9 if fading == "none" else 0.02
    assert path["objective"] <= start["objective"] * (1 + slack)


@pytest.mark.parametrize(("layout", "zeta", "fading"), CASES)
def test_optimize_trajectory_path_no_worse(capsys: pytest.CaptureFixture[str], layout: int, zeta: float,
                                           fading: str) -> None:
    check_path_no_worse(capsys, layout, zeta, fading)


@pytest.mark.slow
@pytest.mark.parametrize(("layout", "zeta", "fading"), SLOW_CASES)
def test_optimize_trajectory_path_no_worse_many(capsys: pytest.CaptureFixture[str], layout: int, zeta: float,
                                                fading: str) -> None:
    check_path_no_worse(capsys, layout, zeta, fading)


@pytest.mark.parametrize("zeta", [100.0, 500.0])
def test_optimize_trajectory_path_strictly_better_far_users(tmp_path, capsys: pytest.CaptureFixture[str],
                                                            zeta: float) -> None:
    """Users in the far corner from the start: powers tuned to the start are much too high for the path."""
    base = load_scenario("dist-i")
    far = base.with_updates(users=[{**u.model_dump(), "position": (300.0 + 50 * i, 350.0 - 40 * i, 0.0)}
                                   for i, u in enumerate(base.users)])
    file = tmp_path / "far.yaml"
    file.write_text(json.dumps(far.model_dump(mode="json")))
    common = (str(file), "--zeta", str(zeta))
    start = optimise(capsys, *common, "--resources", "start")
    path = optimise(capsys, *common, "--resources", "path")
    assert path["objective"] < 0.9 * start["objective"]


@pytest.mark.parametrize("zeta", [0.0, 100.0, 700.0])
@pytest.mark.parametrize("fading", ["rayleigh", "none"])
def test_evaluate_gh_path_no_worse(capsys: pytest.CaptureFixture[str], zeta: float, fading: str) -> None:
    results = {}
    for mode in ("start", "path"):
        code, out, err = run_cli(capsys, "evaluate", "random", "--policy", "gh", "--episodes", "12",
                                 "--resources", mode,
                                 "--fading", fading, "--json")
        assert code == 0, err
        results[mode] = json.loads(out)
    # the random scenario has zeta 0; other weights through a scenario file of the same layout
    if zeta == 0:
        assert results["path"]["objective_mean"] == pytest.approx(results["start"]["objective_mean"])
        return
    base = load_scenario("random")
    scenario = base.with_updates(objective={"zeta": zeta}, channel={**base.channel.model_dump(), "fading": fading})
    start = evaluate_policy(scenario, make_policy("gh", scenario), episodes=12)
    path_scenario = scenario.with_updates(objective={"zeta": zeta, "resources": "path"})
    path = evaluate_policy(path_scenario, make_policy("gh", path_scenario), episodes=12)
    assert path.objective.mean() <= start.objective.mean()
    assert np.mean(path.objective <= start.objective * (1 + 1e-9)) >= 0.5  # episode by episode, mostly


@pytest.fixture(scope="module")
def brief_ppo():
    scenario = load_scenario("dist-i")
    config = PPOConfig(total_steps=512, num_envs=8, num_steps=32, num_minibatches=2, update_epochs=2, eval_every=100,
                       eval_episodes=2, seed=0)
    return train(scenario, bottleneck_reward, config, progress=False).policy


@pytest.mark.parametrize("zeta", [0.0, 300.0])
@pytest.mark.parametrize("mode", ["start", "path"])
def test_objective_bound_below_every_method(brief_ppo, zeta: float, mode: str) -> None:
    scenario = load_scenario("dist-i").with_updates(objective={"zeta": zeta, "resources": mode})
    bound = objective_bound(scenario, EPISODES, 0)
    policies = [make_policy(name, scenario) for name in ("rp", "hover", "gh")]
    policies.append(OfflinePolicy.plan(scenario, OptimiserSettings(iterations=20)))
    if mode == "path":
        from laenet.offline import learned_path_resources

        learned_path_resources(brief_ppo, scenario)
    else:
        brief_ppo.allocator = None
    policies.append(brief_ppo)
    for policy in policies:
        result = evaluate_policy(scenario, policy, episodes=EPISODES)
        assert np.all(result.objective >= bound), policy.name
    brief_ppo.allocator = None
