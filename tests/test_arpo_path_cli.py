"""What path-aware resources must show (docs/beyond-the-paper.md "Path-aware ARPO"): ``optimize-trajectory --resources
path`` never worse than ``start`` and strictly better when power has a price and the users are far from the
start; ``evaluate --policy gh --resources path`` never worse on the same episodes; the objective bound below
every method in every episode, in both modes."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from cli_runner import run_cli

from laenet.env.evaluation import evaluate_policy
from laenet.model.rewards import bottleneck_reward
from laenet.model.scenario import load_scenario
from laenet.offline import (
    POWER_GRID,
    SELECTION_EPISODES,
    SELECTION_SEED,
    OfflinePolicy,
    OptimiserSettings,
    PlanProblem,
    SampledChannel,
    fixed_layout,
    objective_bound,
    plan_batch,
)
from laenet.rl.config import PPOConfig
from laenet.rl.methods import make_policy
from laenet.rl.trainer import train

EPISODES = 16


def optimise(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    code, out, err = run_cli(
        capsys, "optimize-trajectory", *argv, "--iterations", "25", "--episodes", str(EPISODES), "--json"
    )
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
def test_optimize_trajectory_path_no_worse(
    capsys: pytest.CaptureFixture[str], layout: int, zeta: float, fading: str
) -> None:
    check_path_no_worse(capsys, layout, zeta, fading)


@pytest.mark.slow
@pytest.mark.parametrize(("layout", "zeta", "fading"), SLOW_CASES)
def test_optimize_trajectory_path_no_worse_many(
    capsys: pytest.CaptureFixture[str], layout: int, zeta: float, fading: str
) -> None:
    check_path_no_worse(capsys, layout, zeta, fading)


@pytest.mark.parametrize("zeta", [100.0, 500.0])
def test_optimize_trajectory_path_strictly_better_far_users(
    tmp_path, capsys: pytest.CaptureFixture[str], zeta: float
) -> None:
    """Users in the far corner from the start: powers tuned to the start are much too high for the path."""
    base = load_scenario("dist-i")
    far = base.with_updates(
        users=[{**u.model_dump(), "position": (300.0 + 50 * i, 350.0 - 40 * i, 0.0)} for i, u in enumerate(base.users)]
    )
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
        code, out, err = run_cli(
            capsys,
            "evaluate",
            "random",
            "--policy",
            "gh",
            "--episodes",
            "12",
            "--resources",
            mode,
            "--fading",
            fading,
            "--json",
        )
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
    config = PPOConfig(
        total_steps=512,
        num_envs=8,
        num_steps=32,
        num_minibatches=2,
        update_epochs=2,
        eval_every=100,
        eval_episodes=2,
        seed=0,
    )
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


# ------------------------------------------------------------------ the joint offline plan under fading
def two_mhz_path(scenario, zeta: float):
    return scenario.with_updates(
        users=[{**u.model_dump(), "bandwidth_hz": 2e6} for u in scenario.users],
        objective={"zeta": zeta, "resources": "path"},
    )


def test_sampled_objective_is_what_the_evaluator_measures() -> None:
    """The planner's closed-form objective on its own draws equals the environment's, episode for episode."""
    scenario = two_mhz_path(load_scenario("dist-i"), 500.0)
    users, start = scenario.fixed_user_sets[0], np.asarray(scenario.uav.start, dtype=np.float64)
    plan = plan_batch(PlanProblem.from_scenario(scenario, users, start), OptimiserSettings(iterations=10))
    draws = SampledChannel.draw(scenario, users)
    result = evaluate_policy(
        scenario,
        OfflinePolicy([plan], 0.0, allocator_from_plans=True),
        episodes=SELECTION_EPISODES,
        seed=SELECTION_SEED,
    )
    times = draws.user_times(plan, plan.power_w.numpy()[None])
    assert times.max(axis=-1) == pytest.approx(result.latency_s, rel=1e-9)
    assert draws.objective(plan) == pytest.approx(result.objective.mean(), rel=1e-9)


def test_sampled_power_search_is_coordinatewise_optimal() -> None:
    """No candidate beats the search's powers, and no single user's grid power does (each checked with the
    whole-vector objective)."""
    scenario = two_mhz_path(load_scenario("dist-ii"), 300.0)
    users, start = scenario.fixed_user_sets[0], np.asarray(scenario.uav.start, dtype=np.float64)
    plan = plan_batch(PlanProblem.from_scenario(scenario, users, start), OptimiserSettings(iterations=10))
    draws = SampledChannel.draw(scenario, users)
    p_max = draws.fields["max_power_w"][0]
    candidates = [plan.power_w.numpy(), 0.5 * p_max]
    best = draws.best_power(plan, candidates)

    def objective(power: np.ndarray) -> float:
        return draws.objective(dataclasses.replace(plan, power_w=torch.as_tensor(power)))

    value = objective(best)
    assert all(value <= objective(c) for c in candidates)
    for n in range(len(users)):
        for p in p_max[n] * np.logspace(-5.0, 0.0, POWER_GRID)[::10]:
            assert value <= objective(np.where(np.arange(len(users)) == n, p, best)) * (1 + 1e-12)


@pytest.mark.parametrize(("layout", "zeta"), [(11, 100.0), (12, 1000.0), ("dist-i", 500.0)])
def test_offline_path_beats_gh_path_and_the_start_plan_under_fading(layout: int | str, zeta: float) -> None:
    """Hidden-like layouts under Rayleigh fading: the joint plan no worse than path-aware gh (which it
    contains as an iterate) nor than the plan with the paper's resources, on the evaluation episodes."""
    base = load_scenario(layout) if isinstance(layout, str) else fixed_layout(load_scenario("random"), layout)
    scenario = two_mhz_path(base, zeta)
    settings = OptimiserSettings(iterations=25)
    offline = evaluate_policy(scenario, OfflinePolicy.plan(scenario, settings), episodes=EPISODES).objective
    gh = evaluate_policy(scenario, make_policy("gh", scenario), episodes=EPISODES).objective
    start = scenario.with_resources("start")
    paper = evaluate_policy(start, OfflinePolicy.plan(start, settings), episodes=EPISODES).objective
    assert offline.mean() <= gh.mean() and offline.mean() <= paper.mean()
