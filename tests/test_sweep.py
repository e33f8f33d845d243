"""``laenet sweep``: the tidy CSV, figures and report of a small grid, the cache on a second run, paths into
the scenario and the reward, and bad paths and values as one-line user errors."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from cli_runner import run_cli

from laenet.env.evaluation import evaluate_policy
from laenet.errors import LaenetError
from laenet.experiments.sweep import parse_setting, point_scenario
from laenet.model.scenario import load_scenario
from laenet.rl.methods import make_policy


def read_rows(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def test_zeta_sweep_writes_rows_figures_report_and_caches(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sweep"
    argv = (
        "sweep",
        "dist-i",
        "--set",
        "objective.zeta=100,500",
        "--methods",
        "gh,hover",
        "--episodes",
        "20",
        "--out",
        str(out),
        "--json",
    )
    code, stdout, err = run_cli(capsys, *argv)
    assert code == 0, err
    first = json.loads(stdout)
    assert first["executed"] == 6 and first["cached"] == 0  # 2 points x 2 methods + 2 bounds
    assert "[sweep] runs: 6/6 (100 %)" in err  # progress lines for logs
    rows = read_rows(out / "results.csv")
    assert len(rows) == 4
    assert {
        "objective.zeta",
        "method",
        "latency_mean_s",
        "latency_ci95_s",
        "objective_mean",
        "sum_power_w",
        "objective_bound",
        "bound_s",
    } <= set(rows[0])
    assert sorted((r["objective.zeta"], r["method"]) for r in rows) == [
        ("100", "gh"),
        ("100", "hover"),
        ("500", "gh"),
        ("500", "hover"),
    ]
    for r in rows:  # the objective is latency + zeta * sum P, and the bound lies below it
        assert float(r["objective_mean"]) == pytest.approx(
            float(r["latency_mean_s"]) + float(r["objective.zeta"]) * float(r["sum_power_w"]), rel=1e-4
        )
        assert float(r["objective_bound"]) < float(r["objective_mean"])
        assert r["bound_violations"] == "0"
    assert (out / "fig_objective-zeta.png").is_file()
    report = (out / "report.md").read_text()
    assert "objective.zeta" in report and "fig_objective-zeta.png" in report
    code, stdout, err = run_cli(capsys, *argv)
    assert code == 0, err
    second = json.loads(stdout)
    assert second["executed"] == 0 and second["cached"] == 6
    assert read_rows(out / "results.csv") == rows


def test_resource_modes_reach_the_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--resources start,path``: each row is the evaluator's result in its own mode (path-aware gh spends
    less power at zeta 500 on dist-i and is better)."""
    out = tmp_path / "modes"
    code, _, err = run_cli(
        capsys,
        "sweep",
        "dist-i",
        "--set",
        "objective.zeta=500",
        "--resources",
        "start,path",
        "--methods",
        "gh",
        "--episodes",
        "8",
        "--out",
        str(out),
    )
    assert code == 0, err
    rows = {r["objective.resources"]: r for r in read_rows(out / "results.csv")}
    for mode, row in rows.items():
        scenario = load_scenario("dist-i").with_updates(objective={"zeta": 500.0, "resources": mode})
        expected = evaluate_policy(scenario, make_policy("gh", scenario), episodes=8)
        assert float(row["objective_mean"]) == pytest.approx(expected.objective.mean(), rel=1e-6)
    assert float(rows["path"]["objective_mean"]) < float(rows["start"]["objective_mean"])


def test_paths_into_lists_and_presets() -> None:
    base = load_scenario("dist-i")
    point = point_scenario(
        base, {"users[*].bandwidth_hz": 2e6, "users[2].position": [10.0, 20.0, 0.0], "channel.preset": "urban"}
    )
    assert all(u.bandwidth_hz == 2e6 for u in point.users)
    assert point.users[2].position == (10.0, 20.0, 0.0) and point.users[1].position == base.users[1].position
    assert point.channel.los_a == pytest.approx(9.61)
    assert parse_setting("users[2].position=[1, 2, 0],[3, 4, 0]").values == ([1, 2, 0], [3, 4, 0])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (("--set", "objective.zetta=1,2"), "no field 'objective.zetta'"),
        (("--set", "objective.zeta=1,-5"), "objective.zeta"),
        (("--set", "users[9].bandwidth_hz=1e6"), "no [9]"),
        (("--set", "reward.q=0.5,1.5"), "reward.q"),
        (("--set", "reward.nu=1"), "parameters"),
        (("--set", "channel.preset=paper,moon"), "channel.preset"),
        (("--set", "objective.zeta"), "PATH=V1,V2"),
        (("--set", "objective.zeta=1", "--methods", "gh,nope"), "nope"),
    ],
)
def test_bad_sets_exit_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: tuple[str, ...], message: str
) -> None:
    methods = () if "--methods" in argv else ("--methods", "gh")
    code, stdout, err = run_cli(capsys, "sweep", "dist-i", *argv, *methods, "--out", str(tmp_path / "o"))
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and message in err
    assert not (tmp_path / "o" / "results.csv").exists()


def test_point_errors_name_the_setting() -> None:
    with pytest.raises(LaenetError, match="uav.start"):
        point_scenario(load_scenario("dist-i"), {"uav.start": [0, 0, 1000]})
