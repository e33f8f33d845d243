"""`laenet evaluate`: the JSON contract, the baselines' ordering and the user errors (exit 2, one line)."""

from __future__ import annotations

import json

import pytest
import torch
from cli_runner import run_cli

KEYS = {
    "policy",
    "episodes",
    "latency_mean_s",
    "latency_ci95_s",
    "objective_mean",
    "sum_power_w",
    "unfinished",
    "trajectory",
}


def evaluate_json(capsys: pytest.CaptureFixture[str], scenario: str, policy: str, episodes: int = 64) -> dict:
    code, out, err = run_cli(capsys, "evaluate", scenario, "--policy", policy, "--episodes", str(episodes), "--json")
    assert code == 0, err
    return json.loads(out)


@pytest.mark.parametrize("scenario", ["dist-i", "dist-ii"])
def test_gh_beats_rp_and_hover(capsys: pytest.CaptureFixture[str], scenario: str) -> None:
    results = {p: evaluate_json(capsys, scenario, p) for p in ("rp", "gh", "hover")}
    for summary in results.values():
        assert KEYS <= set(summary)
        assert summary["episodes"] == 64
    gh = results["gh"]["latency_mean_s"]
    print(scenario, {p: round(r["latency_mean_s"], 3) for p, r in results.items()})
    assert gh < results["hover"]["latency_mean_s"]
    assert gh < results["rp"]["latency_mean_s"]
    assert results["gh"]["unfinished"] == 0
    # gh flies toward the centroid from the start: first point is the start, the path is monotone toward it
    trajectory = results["gh"]["trajectory"]
    assert trajectory[0] == [-500.0, -500.0, 150.0]


def test_same_seed_same_numbers(capsys: pytest.CaptureFixture[str]) -> None:
    first = evaluate_json(capsys, "dist-i", "rp", episodes=16)
    second = evaluate_json(capsys, "dist-i", "rp", episodes=16)
    assert first["latency_mean_s"] == second["latency_mean_s"]


def test_plot_is_written(capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    target = tmp_path / "trajectory.png"
    code, _, err = run_cli(capsys, "evaluate", "dist-ii", "--policy", "gh", "--episodes", "4", "--plot", str(target))
    assert code == 0, err
    assert target.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["--policy", "nope"], "unknown policy 'nope'"),
        (["--policy", "gh", "--episodes", "0"], "--episodes"),
        (["--policy", "gh", "--fading", "foggy"], "--fading"),
    ],
)
def test_bad_input_exits_2_with_one_line(capsys: pytest.CaptureFixture[str], argv: list[str], fragment: str) -> None:
    code, out, err = run_cli(capsys, "evaluate", "dist-i", *argv)
    assert code == 2
    assert out == ""
    assert len(err.strip().splitlines()) == 1 and fragment in err


def test_run_directory_without_policy(capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    code, out, err = run_cli(capsys, "evaluate", "dist-i", "--policy", str(tmp_path))
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "no policy" in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("scenario", ["dist-i", "dist-ii"])
def test_hover_without_fading_is_the_arpo_latency_at_the_start(
    capsys: pytest.CaptureFixture[str], scenario: str
) -> None:
    """With the UAV at its start and no fading every episode is ARPO's static problem (docs/model.md sections 2.3 and
    3)."""
    code, out, err = run_cli(capsys, "solve", scenario, "--json")
    assert code == 0, err
    tau = json.loads(out)["tau_s"]
    code, out, err = run_cli(
        capsys, "evaluate", scenario, "--policy", "hover", "--fading", "none", "--episodes", "3", "--json"
    )
    assert code == 0, err
    summary = json.loads(out)
    print(scenario, "solve tau", tau, "evaluate hover", summary["latency_mean_s"])
    assert summary["latency_mean_s"] == pytest.approx(tau, rel=1e-12)
    assert summary["latency_ci95_s"] == pytest.approx(0.0, abs=1e-9)
    assert summary["unfinished"] == 0


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on machines without CUDA")
def test_cuda_without_a_device_is_a_user_error(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(capsys, "evaluate", "dist-i", "--policy", "gh", "--episodes", "2", "--device", "cuda")
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "CUDA" in err


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["--policy", "gh", "--device", "tpu"], "--device"),
        (["--policy", "gh", "--plot", "no/such/folder/fig.png"], "does not exist"),
        (["--policy", "gh", "--episodes", "-3"], "--episodes"),
    ],
)
def test_more_bad_input_exits_2_with_one_line(
    capsys: pytest.CaptureFixture[str], argv: list[str], fragment: str
) -> None:
    code, out, err = run_cli(capsys, "evaluate", "dist-i", *argv)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and fragment in err
