"""``laenet reproduce``: every experiment with the tiny budget (``--budget tiny``), its files and the trends
that must hold whatever the budget, resuming from the cache, the executor's backends and the HTML report
in a headless browser.

The tiny budget trains PPO for two iterations and evaluates a handful of episodes: its numbers mean
nothing, so only model-level trends are checked (ζ, bandwidth and power sweeps, RP vs ARPO-GH).
"""

from __future__ import annotations

import csv
import io
import json
import re
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pytest

from laenet.cli import main
from laenet.experiments import EXPERIMENTS
from laenet.experiments.executor import Executor, Run, RunFailed
from laenet.experiments.tasks import evaluate_task, scenario_params
from laenet.model.scenario import load_scenario

FIGURES = {
    "convergence": ["convergence/fig5_convergence"],
    "trajectories": ["trajectories/fig6_dist_i", "trajectories/fig7_dist_ii"],
    "zeta": ["zeta/fig8_zeta"],
    "multi_round": ["multi_round/fig9_multi_round"],
    "power_bandwidth": ["power_bandwidth/fig10_power_bandwidth"],
    "resolution": ["resolution/fig4_resolution"],
    "complexity": ["complexity/complexity"],
    "fleet": ["fleet/fleet_latency"],
}
CSVS = {
    "convergence": "convergence/convergence.csv",
    "trajectories": "trajectories/latency.csv",
    "zeta": "zeta/zeta.csv",
    "multi_round": "multi_round/multi_round.csv",
    "power_bandwidth": "power_bandwidth/power_bandwidth.csv",
    "resolution": "resolution/profile.csv",
    "complexity": "complexity/complexity.csv",
    "fleet": "fleet/fleet.csv",
}
PAPER_NUMBERS = (
    "45 %",
    "25 %",
    "13.7 %",
    "27.4 %",
    "10.8 %",
    "11.7 %",
    "0.20 W",
    "0.07 W",
    "8.5 s",
    "10 s",
    "6.48 s",
    "10.29 s",
)


def reproduce(*args: str) -> dict:
    """``laenet reproduce --budget tiny --workers 1 ARGS --json`` in this process; its JSON summary."""
    out = io.StringIO()
    with redirect_stdout(out):
        main(["reproduce", "--budget", "tiny", "--workers", "1", "--json", *args])
    return json.loads(out.getvalue())


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, dict]]:
    """Every experiment, one ``--only`` invocation each, into one folder."""
    out = tmp_path_factory.mktemp("reproduce")
    summaries = {name: reproduce("--only", name, "--out", str(out)) for name in EXPERIMENTS}
    return out, summaries


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_writes_csv_and_figures(reproduced: tuple[Path, dict[str, dict]], name: str) -> None:
    out, summaries = reproduced
    assert summaries[name]["experiments"][name]["status"] == "ok", summaries[name]["experiments"][name]["error"]
    assert summaries[name]["experiments"][name]["figures"] == FIGURES[name]
    for figure in FIGURES[name]:
        assert (out / f"{figure}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (out / f"{figure}.pdf").read_bytes()[:5] == b"%PDF-"
    assert read_csv(out / CSVS[name])
    assert json.loads((out / name / "result.json").read_text())["status"] == "ok"


def test_zeta_power_falls_and_latency_rises(reproduced: tuple[Path, dict[str, dict]]) -> None:
    rows = read_csv(reproduced[0] / CSVS["zeta"])
    assert [int(r["zeta"]) for r in rows] == list(range(100, 1001, 100))
    power = np.array([float(r["sum_power_w"]) for r in rows])
    latency = np.array([float(r["latency_mean_s"]) for r in rows])
    assert np.all(np.diff(power) < 0)
    assert np.all(np.diff(latency) > 0)


def test_latency_falls_with_bandwidth_and_power(reproduced: tuple[Path, dict[str, dict]]) -> None:
    rows = read_csv(reproduced[0] / CSVS["power_bandwidth"])
    grid = {(float(r["bandwidth_mhz"]), float(r["max_power_w"])): float(r["latency_mean_s"]) for r in rows}
    bandwidths, powers = sorted({b for b, _ in grid}), sorted({p for _, p in grid})
    assert bandwidths == [1.0, 2.0, 3.0] and powers == [0.1, 0.2, 0.3, 0.4, 0.5]
    for b in bandwidths:
        assert np.all(np.diff([grid[(b, p)] for p in powers]) < 0)
    for p in powers:
        assert np.all(np.diff([grid[(b, p)] for b in bandwidths]) < 0)


def test_random_policy_is_slower_than_geometric_heuristic(reproduced: tuple[Path, dict[str, dict]]) -> None:
    rows = read_csv(reproduced[0] / CSVS["trajectories"])
    latency = {(r["distribution"], r["method"]): float(r["latency_mean_s"]) for r in rows}
    for dist in ("dist-i", "dist-ii"):
        assert latency[(dist, "rp")] > latency[(dist, "gh")]
        assert {(dist, m) for m in ("rp", "gh", "ppo", "llara", "offline")} <= set(latency)


def test_multi_round_serves_three_batches(reproduced: tuple[Path, dict[str, dict]]) -> None:
    rows = read_csv(reproduced[0] / CSVS["multi_round"])
    assert {r["method"] for r in rows} == {"gh", "llara", "offline"}
    assert sorted({int(r["batch"]) for r in rows}) == [1, 2, 3]


def test_resolution_and_complexity_tables(reproduced: tuple[Path, dict[str, dict]]) -> None:
    profile = read_csv(reproduced[0] / CSVS["resolution"])
    assert [int(r["side_px"]) for r in profile] == [384, 768, 1024, 1536]
    assert float(profile[0]["accuracy"]) == pytest.approx(0.5963)
    timing = read_csv(reproduced[0] / CSVS["complexity"])
    assert [int(r["users"]) for r in timing] == [2, 16, 32]
    assert all(float(r["arpo_s"]) > 0 and float(r["batch_per_instance_s"]) > 0 for r in timing)


def test_fleet_sweeps_uavs_and_users(reproduced: tuple[Path, dict[str, dict]]) -> None:
    rows = read_csv(reproduced[0] / CSVS["fleet"])
    points = {(r["sweep"], int(r["uavs"]), int(r["users"])) for r in rows}
    assert points == {("uavs", k, 16) for k in (1, 2, 3, 4)} | {("users", 4, n) for n in (4, 8, 16, 32, 64)}
    assert {r["method"] for r in rows} >= {"rp", "hover", "gh", "mappo", "transfer"}  # transfer: one policy
    gh = {
        (r["sweep"], int(r["uavs"]), int(r["users"])): float(r["latency_mean_s"]) for r in rows if r["method"] == "gh"
    }
    assert gh[("uavs", 4, 16)] < gh[("uavs", 1, 16)]  # four UAVs from the corners beat one on the same users
    same = [r for r in rows if (int(r["uavs"]), int(r["users"])) == (4, 16)]  # on both sweeps, run once
    assert {r["method"]: r["latency_mean_s"] for r in same if r["sweep"] == "uavs"} == {
        r["method"]: r["latency_mean_s"] for r in same if r["sweep"] == "users"
    }
    result = json.loads((reproduced[0] / "fleet" / "result.json").read_text())
    assert "beyond the paper" in result["title"] and not result["comparisons"]
    assert result["settings"]["marl_eval"] == "fleet/marl_eval.json"


def test_fleet_writes_every_evaluation_in_marl_eval_s_layout(reproduced: tuple[Path, dict[str, dict]]) -> None:
    # fleet/marl_eval.json: marl-eval's layout (laenet's check), every point a task and every evaluated method an
    # algorithm with the episodes whose mean fleet.csv reports, the trained ones logged at their training slots
    from laenet.env.marl_eval import check_layout

    data = json.loads((reproduced[0] / "fleet" / "marl_eval.json").read_text())
    check_layout(data)
    assert list(data) == ["fleet-random"]
    tasks = data["fleet-random"]
    rows = read_csv(reproduced[0] / CSVS["fleet"])
    points = {(int(r["uavs"]), int(r["users"])) for r in rows}
    assert set(tasks) == {f"fleet-random-k{k}-n{n}" for k, n in points}
    labels = {"rp": "rp", "hover": "hover", "gh": "arpo-gh", "untrained": "set actor (untrained)"}
    labels |= {"mappo": "arpo-mappo (taught)", "transfer": "arpo-mappo (taught; one policy)"}
    for row in rows:
        if row["method"] not in labels:  # the offline plan and ARPO-GH on its episodes: the bound's comparison
            continue
        run = tasks[f"fleet-random-k{row['uavs']}-n{row['users']}"][labels[row["method"]]]["0"]
        latency = run["step_0"]["latency_s"]
        assert len(latency) == int(row["episodes"]) and run["absolute_metrics"]["latency_s"] == latency
        assert float(np.mean(latency)) == pytest.approx(float(row["latency_mean_s"]), rel=1e-5)
        assert (run["step_0"]["step_count"] > 0) == (row["method"] in ("mappo", "transfer"))
    assert {a for algorithms in tasks.values() for a in algorithms} == set(labels.values())


def test_marl_eval_reads_back_the_fleet_experiment_s_file(reproduced: tuple[Path, dict[str, dict]]) -> None:
    from marl_eval_check import read_back

    processed = read_back(json.loads((reproduced[0] / "fleet" / "marl_eval.json").read_text()), "fleet-random")
    assert len(processed["extra"]["environment_list"]["fleet-random"]) == 8


def test_report_puts_every_paper_number_next_to_ours(reproduced: tuple[Path, dict[str, dict]]) -> None:
    out = reproduced[0]
    report = (out / "report.md").read_text()
    for number in PAPER_NUMBERS:
        assert number in report, number
    for name in EXPERIMENTS:
        for figure in FIGURES[name]:
            assert f"({figure}.png)" in report
    page = (out / "report.html").read_text()
    assert page.count('src="data:image/png;base64,') == sum(len(f) for f in FIGURES.values())
    assert "<img" in page and 'src="convergence/' not in page  # self-contained


def test_report_verdicts_contents_run_time_and_csv_links(reproduced: tuple[Path, dict[str, dict]]) -> None:
    out = reproduced[0]
    report = (out / "report.md").read_text()
    header = next(line for line in report.splitlines() if line.startswith("| figure |"))
    assert "| trend agrees | value within tolerance | tolerance |" in header
    gain = next(line for line in report.splitlines() if "latency gain of ARPO-LLaRA over RP" in line).split(" | ")
    assert gain[6] == "±10 % of the paper's value"  # a gain has a trend verdict and a value verdict
    headings = {line[3:] for line in report.splitlines() if line.startswith("## ")}
    links = re.findall(r"^- \[(.+)\]\(#([^)]+)\)$", report, flags=re.M)
    assert {title for title, _ in links} == headings - {"Contents"}
    for name, csv_path in CSVS.items():
        assert f"[{Path(csv_path).name}]({csv_path})" in report and (out / csv_path).is_file()
        result = json.loads((out / name / "result.json").read_text())
        assert (result["runs"] >= 1 and result["run_seconds"] > 0) or name in ("resolution", "complexity"), name
    assert "its 10 runs took" in report  # the ζ sweep: 10 points, each with its own run time
    page = (out / "report.html").read_text()
    for _, target in links:
        assert f'id="{target}"' in page and f'href="#{target}"' in page
    first = json.loads((out / "reproduce.json").read_text())[0]
    assert "0 from the cache of earlier invocations" in first["runs"]  # a fresh folder has no cache hits


def test_interrupted_run_resumes_from_the_cache(reproduced: tuple[Path, dict[str, dict]]) -> None:
    out, summaries = reproduced
    assert summaries["zeta"]["executed"] == 10 and summaries["zeta"]["cached"] == 0
    before = read_csv(out / CSVS["zeta"])
    lost = [
        p
        for p in (out / "cache").glob("*.json")
        if json.loads(p.read_text())["label"].startswith(("ζ = 100:", "ζ = 200:"))
    ]
    assert len(lost) == 2
    for path in lost:  # as if the first reproduction had stopped before these two runs finished
        path.unlink()
    resumed = reproduce("--only", "zeta", "--out", str(out))
    assert (resumed["executed"], resumed["cached"]) == (2, 8)
    again = reproduce("--only", "zeta", "--out", str(out))
    assert (again["executed"], again["cached"]) == (0, 10)
    assert read_csv(out / CSVS["zeta"]) == before


def test_start_resources_are_the_default_and_reuse_its_cache(reproduced: tuple[Path, dict[str, dict]]) -> None:
    out, summaries = reproduced
    assert summaries["zeta"]["resources"] == "start"
    before = read_csv(out / CSVS["zeta"])
    start = reproduce("--only", "zeta", "--resources", "start", "--out", str(out))
    assert start["resources"] == "start" and (start["executed"], start["cached"]) == (0, 10)  # the same keys
    assert read_csv(out / CSVS["zeta"]) == before
    assert json.loads((out / "zeta" / "result.json").read_text())["settings"]["resources"] == "start"


def test_path_resources_change_the_zeta_sweep(reproduced: tuple[Path, dict[str, dict]], tmp_path: Path) -> None:
    summary = reproduce("--only", "fig8", "--resources", "path", "--out", str(tmp_path))
    assert summary["resources"] == "path" and summary["experiments"]["zeta"]["status"] == "ok"
    assert (summary["executed"], summary["cached"]) == (10, 0)
    start = {r["zeta"]: r for r in read_csv(reproduced[0] / CSVS["zeta"])}
    path = {r["zeta"]: r for r in read_csv(tmp_path / CSVS["zeta"])}
    assert set(path) == set(start)
    for z in start:  # ζ > 0 everywhere: ARPO-GH's powers for its own path beat the start pose's on the objective
        assert float(path[z]["objective_mean"]) < float(start[z]["objective_mean"]), z
        assert float(path[z]["sum_power_w"]) != float(start[z]["sum_power_w"]), z
        assert path[z]["arpo_tau_s"] == start[z]["arpo_tau_s"]  # the table's reference: ARPO at the start pose
    report = (tmp_path / "report.md").read_text()
    assert "- resources: path: (r, P) by path-aware ARPO" in report
    assert "Settings: budget = tiny, resources = path," in report
    assert "Settings: budget = tiny, resources = start," in (reproduced[0] / "report.md").read_text()


def test_context_gives_runs_the_resource_mode(tmp_path: Path) -> None:
    from laenet.experiments.common import BUDGETS, Context, random_three_users

    dist_i = load_scenario("dist-i")
    contexts = {
        mode: Context(
            out=tmp_path, budget=BUDGETS["tiny"], executor=Executor(tmp_path / "cache"), seeds=1, resources=mode
        )
        for mode in ("start", "path")
    }
    start = contexts["start"].eval_run(dist_i, "gh", "gh")
    assert start.params["scenario"] == scenario_params(dist_i)  # the paper's runs: the parameters of before
    path = contexts["path"].eval_run(dist_i, "gh", "gh")
    assert path.params["scenario"]["objective"]["resources"] == "path" and path.key != start.key
    assert {k: v for k, v in path.params["scenario"].items() if k != "objective"} == {
        k: v for k, v in start.params["scenario"].items() if k != "objective"
    }
    assert contexts["path"].train_run(dist_i, "llara", 0).params["scenario"]["objective"]["resources"] == "path"
    random_layouts = contexts["path"].train_run(random_three_users(), "llara", 0)  # trains at the start pose
    assert random_layouts.key == contexts["start"].train_run(random_three_users(), "llara", 0).key


def test_multi_round_with_path_resources_says_how_it_trained(tmp_path: Path) -> None:
    summary = reproduce("--only", "fig9", "--resources", "path", "--out", str(tmp_path))
    assert summary["experiments"]["multi_round"]["status"] == "ok", summary["experiments"]["multi_round"]["error"]
    result = json.loads((tmp_path / "multi_round" / "result.json").read_text())
    assert result["settings"]["resources"] == "path" and result["settings"]["training_resources"] == "start"
    assert any(n.startswith("Resources: path-aware on multi-batch") for n in result["notes"])


def test_a_failing_experiment_fails_only_itself(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from laenet.experiments import convergence

    def broken(ctx: object) -> None:
        raise RuntimeError("a bug in the convergence experiment")

    monkeypatch.setattr(convergence, "run", broken)
    with pytest.raises(SystemExit) as exit_info:
        main(
            ["reproduce", "--budget", "tiny", "--workers", "1", "--json", "--only", "convergence", "zeta"]
            + ["--out", str(tmp_path)]
        )
    assert exit_info.value.code == 1
    captured = capsys.readouterr()
    assert "convergence not reproduced" in captured.err
    summary = json.loads(captured.out)
    assert summary["experiments"]["convergence"]["status"] == "failed"
    error = summary["experiments"]["convergence"]["error"]
    assert error.startswith("RuntimeError: a bug in the convergence experiment (traceback in convergence/error.log")
    assert "a bug in the convergence experiment" in (tmp_path / "convergence" / "error.log").read_text()
    assert summary["experiments"]["zeta"]["status"] == "ok"
    assert "Not reproduced" in (tmp_path / "report.md").read_text()


def test_sweeps_can_train_llara_at_every_point(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from dataclasses import replace

    from laenet.experiments import zeta
    from laenet.experiments.common import BUDGETS
    from laenet.experiments.runner import reproduce as run_reproduction

    monkeypatch.setattr(zeta, "ZETAS", (100, 700, 1000))  # the points the report quotes
    result = run_reproduction(tmp_path, budget=replace(BUDGETS["tiny"], sweep_policy="llara"), only=["zeta"], workers=1)
    outcome = result.results[0]
    assert outcome.status == "ok", outcome.error
    assert outcome.settings["policy"].startswith("ARPO-LLaRA trained at every point")
    assert result.executed == 3  # one training per point; each evaluates its own policy
    assert [int(r["zeta"]) for r in read_csv(tmp_path / CSVS["zeta"])] == [100, 700, 1000]
    assert not list((tmp_path / "runs").glob("*.partial"))


def test_user_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["reproduce", "--budget", "tiny", "--out", str(tmp_path), "--llara-reward", "missing.py:reward"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.count("\n") == 1
    with pytest.raises(SystemExit) as exit_info:
        main(["reproduce", "--budget", "tiny", "--out", str(tmp_path), "--resources", "flown"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.count("\n") == 1


# ------------------------------------------------------------------------------------------ executor
def sweep_runs() -> list[Run]:
    """A two-point bandwidth sweep of ARPO-GH on distribution I."""
    base = load_scenario("dist-i")
    return [
        Run(
            evaluate_task,
            {"scenario": scenario_params(base.with_users(bandwidth_hz=b)), "policy": "gh", "episodes": 4, "seed": 0},
            f"B = {b:g}",
        )
        for b in (1e6, 3e6)
    ]


def test_pool_matches_in_process_and_caches(tmp_path: Path) -> None:
    serial = Executor(tmp_path / "serial", workers=1).map(sweep_runs())
    pool = Executor(tmp_path / "pool", workers=2)
    try:
        parallel = pool.map(sweep_runs())
        assert pool.executed == 2 and pool.cached == 0
        assert [r["latency_s"] for r in parallel] == [r["latency_s"] for r in serial]
        assert parallel[0]["latency_s"] != parallel[1]["latency_s"]
        again = pool.map(sweep_runs())
        assert pool.executed == 2 and pool.reused == 2 and pool.cached == 0 and again == parallel
    finally:
        pool.close()
    assert len(list((tmp_path / "pool").glob("*.json"))) == 2
    assert not list((tmp_path / "pool").glob(".*.tmp"))


def failing_task(params: dict, attachments: dict) -> dict:
    raise ValueError(f"bad point {params['point']}")


def test_a_failing_run_does_not_cost_the_others(tmp_path: Path) -> None:
    good = sweep_runs()
    executor = Executor(tmp_path, workers=1)
    with pytest.raises(RunFailed, match="1 run\\(s\\) failed; 'broken': ValueError: bad point 3"):
        executor.map([good[0], Run(failing_task, {"point": 3}, "broken"), good[1]])
    assert executor.executed == 2
    executor.map(good)
    assert executor.reused == 2 and executor.cached == 0 and executor.executed == 2
    assert Executor(tmp_path, workers=1).map(good) and len(list(tmp_path.glob("*.json"))) == 2
    later = Executor(tmp_path, workers=1)  # a later invocation finds them in the cache
    later.map(good)
    assert later.cached == 2 and later.executed == 0 and later.reused == 0
    assert set(later.used) == {r.key for r in good} and all(s > 0 for s in later.used.values())


def test_run_key_covers_parameters_and_model_code(monkeypatch: pytest.MonkeyPatch) -> None:
    from laenet.experiments import executor

    a, b = sweep_runs()
    assert a.key != b.key
    assert Run(a.task, dict(a.params), "another label", {"x": 1}).key == a.key
    before = a.key
    monkeypatch.setattr(executor, "code_fingerprint", lambda: "edited model")
    assert a.key != before


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """One torch thread, as in the executor's workers (tiny networks run fastest so)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.usefixtures("one_torch_thread")
def test_interrupted_training_resumes_from_its_checkpoint(tmp_path: Path) -> None:
    from laenet.experiments.common import BUDGETS, Context
    from laenet.experiments.tasks import train_task
    from laenet.model.rewards import load_reward
    from laenet.rl.config import PPOConfig
    from laenet.rl.trainer import train

    ctx = Context(out=tmp_path, budget=BUDGETS["tiny"], executor=Executor(tmp_path / "cache"), seeds=1)
    run = ctx.train_run(load_scenario("dist-ii"), "llara", 0)
    params = {**run.params, "ppo": {**run.params["ppo"], "total_steps": 4 * 256, "checkpoint_every": 1}}
    complete = train_task(params, {})

    def stop_after_two(row: dict) -> None:
        if row["iteration"] == 2:
            raise KeyboardInterrupt

    run_dir = tmp_path / "partial"
    with pytest.raises(KeyboardInterrupt):
        train(
            load_scenario("dist-ii"),
            load_reward("risk_aware"),
            PPOConfig.from_dict(params["ppo"]),
            out_dir=run_dir,
            progress=False,
            on_iteration=stop_after_two,
            label="llara",
        )
    resumed = train_task(params, {"run_dir": str(run_dir)})
    assert resumed["resumed"] and not complete["resumed"]
    assert [r["eval_latency_s"] for r in resumed["history"]] == [r["eval_latency_s"] for r in complete["history"]]
    assert resumed["evaluation"]["latency_s"] == complete["evaluation"]["latency_s"]
    assert not run_dir.exists()


@pytest.mark.slow
def test_ray_matches_local_pool(tmp_path: Path) -> None:
    ray = pytest.importorskip("ray")
    local = Executor(tmp_path / "local", workers=2)
    try:
        expected = local.map(sweep_runs())
    finally:
        local.close()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = Executor(tmp_path / "ray", workers=2, ray_address="auto")
        got = on_ray.map(sweep_runs())
        assert on_ray.executed == 2
    finally:
        ray.shutdown()
    assert [r["latency_s"] for r in got] == [r["latency_s"] for r in expected]
    assert [r["sum_power_w"] for r in got] == [r["sum_power_w"] for r in expected]


# ------------------------------------------------------------------------------------------- browser
@pytest.mark.browser
def test_report_figures_load_in_headless_chromium(reproduced: tuple[Path, dict[str, dict]]) -> None:
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("chromium is not installed (apt-get install -y chromium)")
    page = reproduced[0] / "report.html"
    with tempfile.TemporaryDirectory() as profile:
        dom = subprocess.run(
            [
                chromium,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--no-first-run",
                f"--user-data-dir={profile}",
                "--virtual-time-budget=5000",
                "--dump-dom",
                page.as_uri(),
            ],
            capture_output=True,
            text=True,
            timeout=120,
            check=True,
        ).stdout
    assert 'data-figures="ok"' in dom, dom[:500]
    assert f'data-figure-count="{sum(len(f) for f in FIGURES.values())}"' in dom
