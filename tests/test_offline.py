"""The offline planner and the latency lower bound (issue 7): a known one-user answer, never worse than gh or
hover, a bound below every method episode by episode, and a plan that the environment replays exactly."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from laenet.cli import main
from laenet.env.core import BatchedUAVEnv
from laenet.env.evaluation import evaluate_policy
from laenet.model.scenario import Scenario, load_scenario
from laenet.offline import (
    OfflinePolicy,
    OptimiserSettings,
    PlanProblem,
    fixed_layout,
    gap_to_bound,
    gap_to_offline,
    latency_bound,
    optimise,
    plan_batch,
    rollout,
    squash,
    start_targets,
    straight_paths,
    unsquash,
    user_latency,
    worst_latency,
)
from laenet.rl.methods import make_policy

EPISODES = 50


def one_user(position: tuple[float, float] = (300.0, 200.0)) -> Scenario:
    return load_scenario("dist-i").with_updates(
        name="one-user", horizon_slots=20, users=[{"position": (*position, 0.0), "queries": 2, "min_accuracy": 0.67}]
    )


def problem_of(scenario: Scenario) -> PlanProblem:
    return PlanProblem.from_scenario(scenario, scenario.fixed_user_sets[0], np.asarray(scenario.uav.start))


# ------------------------------------------------------------------------------------------ known answer
def test_one_user_plan_flies_straight_at_the_user_and_descends() -> None:
    """From the hover start alone, the optimiser finds the known optimum: full speed on the bearing to the
    user (every slot as close as possible) and full-speed descent to h_min."""
    scenario = one_user()
    problem = problem_of(scenario)
    actions, _ = optimise(problem, torch.zeros(1, problem.horizon, 3, dtype=torch.float64))
    positions = rollout(actions, problem)[0]
    _, k = user_latency(positions[None], problem)
    slots = int(k.max())
    assert 5 <= slots < problem.horizon
    user_xy = problem.users[0, :2]
    for t in range(slots):
        move = positions[t + 1, :2] - positions[t, :2]
        bearing = user_xy - positions[t, :2]
        cos = float(move @ bearing / (move.norm() * bearing.norm()))
        assert math.degrees(math.acos(min(cos, 1.0))) < 3.0, f"slot {t}: heading off the user"
        assert float(move.norm()) > 0.95 * problem.step_xy, f"slot {t}: not at full speed"
    altitude = positions[: slots + 1, 2]
    assert bool((altitude.diff() <= 1e-9).all())
    assert float(altitude[-1]) < scenario.uav.altitude[0] + 1.0


def test_squash_keeps_moves_inside_the_speed_limits_and_inverts() -> None:
    w = 5.0 * torch.randn(64, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    a = squash(w)
    assert bool((a[:, :2].norm(dim=1) <= 1.0).all()) and bool((a[:, 2].abs() <= 1.0).all())
    small = 0.5 * a
    assert torch.allclose(squash(unsquash(small)), small, atol=1e-12)


def test_exact_objective_matches_the_environment_without_fading() -> None:
    """With fading 'none' the ergodic rate is the rate, so the planned latency is the evaluated one."""
    scenario = load_scenario("dist-ii").with_updates(channel={"preset": "paper", "fading": "none"})
    plan = OfflinePolicy.plan(scenario)
    result = evaluate_policy(scenario, plan, episodes=1)
    assert result.latency_s[0] == pytest.approx(plan.planned_latency_s, rel=1e-9)


# ------------------------------------------------------------------------------------------ reference
@pytest.mark.parametrize("name", ["dist-i", "dist-ii"])
def test_offline_beats_gh_and_hover_and_the_bound_holds_episode_by_episode(name: str) -> None:
    scenario = load_scenario(name)
    plan = make_policy("offline", scenario)
    assert plan.runtime_s < 30.0
    bound = latency_bound(scenario, EPISODES, seed=0)
    latency = {
        spec: evaluate_policy(scenario, make_policy(spec, scenario), episodes=EPISODES).latency_s
        for spec in ("rp", "gh", "hover")
    }
    latency["offline"] = evaluate_policy(scenario, plan, episodes=EPISODES).latency_s
    assert latency["offline"].mean() <= latency["gh"].mean()
    assert latency["offline"].mean() <= latency["hover"].mean()
    for spec, values in latency.items():
        assert bool((bound <= values).all()), f"{spec}: the bound is above the latency in some episode"


def test_gh_start_is_the_gh_path() -> None:
    """The planner's 'gh' start is exactly the path the gh policy flies (fading off: no early end)."""
    scenario = load_scenario("dist-i").with_updates(channel={"preset": "paper", "fading": "none"})
    problem = problem_of(scenario)
    flown = evaluate_policy(scenario, make_policy("gh", scenario), episodes=1).trajectory
    start = straight_paths(problem, start_targets(problem)["gh"][None])
    planned = rollout(start, problem)[0, : len(flown)].numpy()
    assert np.allclose(planned, flown, rtol=0.0, atol=1e-9)


@pytest.mark.parametrize(
    "channel", [{"preset": "highrise"}, {"preset": "urban", "fading": "rician"}, {"preset": "paper", "fading": "none"}]
)
def test_bound_holds_for_other_channels_and_batches(channel: dict[str, str]) -> None:
    for name in ("dist-i", "multi-batch"):
        scenario = load_scenario(name).with_updates(channel=channel)
        bound = latency_bound(scenario, 20, seed=3)
        for spec in ("rp", "gh", "hover"):
            latency = evaluate_policy(scenario, make_policy(spec, scenario), episodes=20, seed=3).latency_s
            assert latency.shape == bound.shape
            assert bool((bound <= latency).all()), f"{name}, {channel}, {spec}"


def test_bound_is_attained_when_the_plan_flies_full_speed_at_the_bottleneck_user() -> None:
    """On dist-i the plan flies at full speed straight at the farther high-demand user, which is exactly
    the reachable-gain envelope of the bound: in every episode where that user is the bottleneck the plan
    meets the bound, so the plan is optimal there."""
    scenario = load_scenario("dist-i")
    bound = latency_bound(scenario, EPISODES, seed=0)
    offline = evaluate_policy(scenario, OfflinePolicy.plan(scenario), episodes=EPISODES).latency_s
    assert np.isclose(bound, offline, rtol=1e-9).mean() > 0.2


def test_bound_is_tight_for_a_user_under_the_start() -> None:
    """A user directly below a start at h_min is served at the best gain from slot 0: hover meets the bound."""
    scenario = one_user((-500.0, -500.0)).with_updates(uav={"start": (-500.0, -500.0, 50.0)})
    bound = latency_bound(scenario, 10, seed=0)
    hover = evaluate_policy(scenario, make_policy("hover", scenario), episodes=10).latency_s
    assert np.allclose(bound, hover, rtol=1e-9)


# ------------------------------------------------------------------------------------------ policy
@pytest.mark.parametrize("name", ["dist-ii", "multi-batch"])
def test_policy_replays_the_plan_exactly(name: str) -> None:
    scenario = load_scenario(name)
    plan = OfflinePolicy.plan(scenario)
    first = plan.batches[0]
    env = BatchedUAVEnv(scenario, 4, record_trajectory=True)
    obs = env.reset()
    for t in range(first.completion_slot + 1):
        assert torch.equal(env.pos, first.positions[t].expand(4, 3))
        action = plan.act(obs, env)
        assert torch.equal(action, first.actions[t].expand(4, 3))
        out = env.step(action)
        obs = out.obs
        if out.episodes is not None:
            break
    assert bool((first.actions.abs() <= 1.0).all())
    assert bool((first.actions[:, :2].norm(dim=1) <= 1.0).all())


def test_later_batches_track_their_plan() -> None:
    """A later batch starts wherever the fading ended the previous one and rejoins its plan."""
    scenario = load_scenario("multi-batch")
    plan = OfflinePolicy.plan(scenario)
    result = evaluate_policy(scenario, plan, episodes=10)
    assert int(result.unfinished.sum()) == 0
    gh = evaluate_policy(scenario, make_policy("gh", scenario), episodes=10)
    assert result.latency_mean_s <= gh.latency_mean_s


def test_random_layout_needs_a_fixed_layout() -> None:
    scenario = load_scenario("random")
    with pytest.raises(Exception, match="fixed layout"):
        OfflinePolicy.plan(scenario)
    fixed = fixed_layout(scenario, 4)
    assert fixed.layout == "fixed" and len(fixed.fixed_user_sets[0]) == scenario.num_users
    assert fixed.fixed_user_sets[0] == scenario.episode_users(4)


def test_gaps() -> None:
    assert gap_to_offline(11.0, 10.0) == pytest.approx(0.1)
    assert gap_to_offline(9.0, 10.0) == pytest.approx(-0.1)
    assert gap_to_bound(10.0, 5.0) == pytest.approx(1.0)


def test_plan_batch_is_no_worse_than_any_start() -> None:
    problem = problem_of(load_scenario("dist-ii"))
    plan = plan_batch(problem, OptimiserSettings(iterations=5))
    starts = straight_paths(problem, torch.stack(list(start_targets(problem).values())))
    assert plan.planned_latency_s <= float(worst_latency(starts, problem).min()) + 1e-9


# ------------------------------------------------------------------------------------------ command line
def test_cli_json(capsys: pytest.CaptureFixture[str]) -> None:
    main(["optimize-trajectory", "dist-ii", "--episodes", "8", "--compare", "--json"])
    out = json.loads(capsys.readouterr().out)
    for key in ("latency_s", "latency_ci95_s", "bound_s", "planned_latency_s", "runtime_s", "trajectory"):
        assert key in out
    assert out["bound_s"] <= out["latency_s"]
    assert [row["policy"] for row in out["compare"]] == ["rp", "gh", "hover", "offline"]
    assert all(row["bound_violations"] == 0 for row in out["compare"])
    assert out["compare"][-1]["gap_to_offline"] == 0.0
    assert np.asarray(out["trajectory"]).shape[1] == 3


def test_cli_random_layout_is_a_user_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["optimize-trajectory", "random", "--episodes", "2"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "fixed layout" in err and err.count("\n") == 1
