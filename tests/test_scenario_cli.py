"""Scenario files (docs/scenario.md) and the ``laenet solve`` command line: built-ins load, every bad
input is one line on stderr with exit status 2 and no output, and the JSON numbers are the model's."""

from __future__ import annotations

import copy
import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from cli_runner import run_cli

from laenet.cli import main
from laenet.env.evaluation import evaluate_policy
from laenet.errors import ScenarioError
from laenet.model.scenario import builtin_scenarios, load_scenario
from laenet.model.vlm import load_profile
from laenet.rl.methods import make_policy

REPO = Path(__file__).resolve().parents[1]
SCENARIO_DIR = REPO / "scenarios"
LAENET = Path(sys.executable).parent / "laenet"

H = {"queries": 2, "min_accuracy": 0.67}
L = {"queries": 1, "min_accuracy": 0.60}
# the built-in scenarios (docs/scenario.md)
EXPECTED_USERS = {
    "dist-i": [[((-400, 350), H), ((-250, 450), H), ((-350, -300), L), ((-200, -400), L)]],
    "dist-ii": [[((-350, -300), H), ((-200, -400), H), ((300, 400), L), ((400, 250), L)]],
    "multi-batch": [
        [((-250, -150), H), ((-100, -300), L), ((-300, -350), L)],
        [((250, -200), H), ((350, 0), H), ((150, -350), L)],
        [((0, 350), H), ((250, 300), L), ((-200, 250), L)],
    ],
}


# --------------------------------------------------------------------------------------------------
# Built-in scenarios
# --------------------------------------------------------------------------------------------------


def test_every_builtin_scenario_is_shipped_and_loads() -> None:
    names = builtin_scenarios()
    assert set(names) >= {"dist-i", "dist-ii", "multi-batch", "random"}
    assert sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml")) == names
    for name in names:
        by_name = load_scenario(name)
        by_path = load_scenario(SCENARIO_DIR / f"{name}.yaml")
        assert by_name == by_path  # the packaged copy is the repository's file
        assert by_name.name == name
        if name.startswith("fleet-"):
            continue  # the fleets (beyond the paper) are checked in tests/test_fleet.py
        assert by_name.uav.start == (-500.0, -500.0, 150.0)
        assert by_name.uav.altitude == (50.0, 300.0)
        assert (by_name.slot_s, by_name.horizon_slots) == (1.0, 50)
        assert by_name.channel.preset == "paper"
        assert (by_name.channel.los_a, by_name.channel.los_b) == (4.88, 0.43)
        assert by_name.vlm.profile == "llava-hr-paper"


@pytest.mark.parametrize("name", sorted(EXPECTED_USERS))
def test_builtin_user_layouts_follow_the_spec(name: str) -> None:
    sc = load_scenario(name)
    got = [[(u.position, u.queries, u.min_accuracy) for u in users] for users in sc.fixed_user_sets]
    want = [
        [((float(x), float(y), 0.0), d["queries"], d["min_accuracy"]) for (x, y), d in users]
        for users in EXPECTED_USERS[name]
    ]
    assert got == want
    for users in sc.fixed_user_sets:
        assert all((u.bandwidth_hz, u.max_power_w, u.downlink_s) == (1e6, 0.1, 0.1) for u in users)


def test_random_layout_scenario() -> None:
    sc = load_scenario("random")
    assert sc.layout == "random" and sc.num_users == 4 and sc.high_demand_fraction == 0.5
    assert sc.fixed_user_sets == []


# --------------------------------------------------------------------------------------------------
# Bad inputs through the command line
# --------------------------------------------------------------------------------------------------


def base() -> dict[str, Any]:
    return yaml.safe_load((SCENARIO_DIR / "dist-i.yaml").read_text())


def edit(path: list[str | int], value: Any) -> dict[str, Any]:
    data = base()
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return data


def fleet(**changes: Any) -> dict[str, Any]:
    return {**yaml.safe_load((SCENARIO_DIR / "fleet-2.yaml").read_text()), **changes}


BROKEN_CSV = "side,accuracy,tokens_per_s,payload_bytes\n384,0.6,23.8,442368\n768,high,19.9,1769472\n"

# name -> (scenario mapping or raw text, extra files, substrings the error line must contain)
BAD_INPUTS: dict[str, tuple[Any, dict[str, str], list[str]]] = {
    "unknown-key": ({**base(), "horizon": 30}, {}, ["unknown field 'horizon' (did you mean 'horizon_slots'?)"]),
    "unknown-nested-key": (
        edit(["channel", "fadding"], "rician"),
        {},
        ["channel: unknown field 'fadding' (did you mean 'fading'?)"],
    ),
    "wrong-type": (edit(["slot_s"], "fast"), {}, ["slot_s", "valid number"]),
    "wrong-type-user": (edit(["users", 0, "queries"], "two"), {}, ["users[0].queries", "integer"]),
    "negative-bandwidth": (edit(["users", 1, "bandwidth_hz"], -1.0e6), {}, ["users[1].bandwidth_hz", "greater than 0"]),
    "h-min-above-h-max": (edit(["uav", "altitude"], [300, 50]), {}, ["uav.altitude", "h_min", "h_max"]),
    "start-outside-altitude": (edit(["uav", "start"], [-500, -500, 400]), {}, ["uav", "start altitude", "400"]),
    "unreachable-accuracy": (edit(["users", 2, "min_accuracy"], 0.9), {}, ["users[2].min_accuracy", "0.9", "0.6796"]),
    "empty-users": (edit(["users"], []), {}, ["users", "empty"]),
    "malformed-yaml": ("name: broken\nusers:\n  - {position: [0, 0, 0], queries: 2\n", {}, ["line", "YAML"]),
    "broken-profile-csv": (
        edit(["vlm", "profile"], "table.csv"),
        {"table.csv": BROKEN_CSV},
        ["vlm.profile", "table.csv", "accuracy", "high"],
    ),
    "missing-profile-csv": (edit(["vlm", "profile"], "nowhere.csv"), {}, ["vlm.profile", "nowhere.csv"]),
    "fleet-empty": (fleet(uavs=[]), {}, ["uavs", "at least one UAV"]),
    "fleet-uav-outside": (
        fleet(uavs=[{"start": [-500, -500, 150]}, {"start": [900, 0, 150]}]),
        {},
        ["uavs[1].start", "outside the area"],
    ),
    "fleet-uav-altitude": (fleet(uavs=[{"start": [-500, -500, 400]}]), {}, ["uavs[0]", "start altitude", "400"]),
    "association-wrong-length": (fleet(association=[0, 1]), {}, ["association", "2 UAV indices for 8 users"]),
    "association-out-of-range": (
        fleet(association=[0, 1, 2, 0, 0, 0, 0, 0]),
        {},
        ["association", "UAV index 2", "fleet of 2"],
    ),
    "association-list-random": (
        {**yaml.safe_load((SCENARIO_DIR / "fleet-random.yaml").read_text()), "association": [0] * 16},
        {},
        ["association", "fixed layout"],
    ),
    "association-unknown": (fleet(association="kmean"), {}, ["association", "did you mean 'kmeans'"]),
    "min-separation-negative": (fleet(min_separation_m=-1), {}, ["min_separation_m", "greater than or equal to 0"]),
    "separation-penalty-negative": (fleet(separation_penalty=-2), {}, ["separation_penalty", "greater than or equal"]),
    "compression-below-one": (
        edit(["vlm", "compression_ratio"], 0.5),
        {},
        ["vlm.compression_ratio", "greater than or equal to 1"],
    ),
}


def write_case(tmp_path: Path, name: str) -> Path:
    content, extra, _ = BAD_INPUTS[name]
    scenario = tmp_path / f"{name}.yaml"
    scenario.write_text(content if isinstance(content, str) else yaml.safe_dump(content))
    for file, text in extra.items():
        (tmp_path / file).write_text(text)
    return scenario


def assert_one_line_error(err: str, *needles: str) -> None:
    assert err.endswith("\n") and err.count("\n") == 1, f"expected one line on stderr, got {err!r}"
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err, f"{needle!r} missing from {err!r}"


@pytest.mark.parametrize("name", sorted(BAD_INPUTS))
def test_bad_input_is_one_line_exit_2_and_writes_nothing(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    scenario = write_case(tmp_path, name)
    before = sorted(os.listdir(tmp_path))
    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli(capsys, "solve", scenario.name, "--json")
    assert code == 2
    assert out == ""
    assert_one_line_error(err, scenario.name, *BAD_INPUTS[name][2])
    assert sorted(os.listdir(tmp_path)) == before


def test_missing_scenario_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli(capsys, "solve", "no-such-scenario.yaml", "--json")
    assert (code, out) == (2, "")
    assert_one_line_error(err, "no-such-scenario.yaml", "not found")
    assert os.listdir(tmp_path) == []


def test_the_loader_raises_scenario_error_not_a_traceback(tmp_path: Path) -> None:
    scenario = write_case(tmp_path, "negative-bandwidth")
    with pytest.raises(ScenarioError, match=r"users\[1\]\.bandwidth_hz"):
        load_scenario(scenario)


@pytest.mark.parametrize(
    "args,needles",
    [
        (["solve", "dist-i", "--zeta", "-1"], ["--zeta", "-1"]),
        (["solve", "dist-i", "--bandwidth-hz", "0"], ["--bandwidth-hz"]),
        (["solve", "dist-i", "--frobnicate"], ["--frobnicate"]),
        (["solve"], ["scenario"]),
    ],
)
def test_bad_command_line_is_one_line_exit_2(
    args: list[str],
    needles: list[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli(capsys, *args)
    assert (code, out) == (2, "")
    assert_one_line_error(err, *needles)
    assert os.listdir(tmp_path) == []


def test_bad_input_in_a_real_process(tmp_path: Path) -> None:
    # the installed console script in a process of its own
    scenario = write_case(tmp_path, "h-min-above-h-max")
    proc = subprocess.run(
        [str(LAENET), "solve", scenario.name, "--json"], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert_one_line_error(proc.stderr, scenario.name, "uav.altitude")
    assert sorted(os.listdir(tmp_path)) == [scenario.name]


# --------------------------------------------------------------------------------------------------
# laenet solve --json
# --------------------------------------------------------------------------------------------------


def hand_latencies_dist_i(bandwidth: float = 1e6) -> list[float]:
    """dist-i at the start pose, full power: beta = 1e-5 / d^2, SNR = 0.1 beta / 1e-13, eqs. 5 and 8."""
    out = []
    for (x, y), m, side, speed in [
        ((-400, 350), 2, 1024, 19.7),
        ((-250, 450), 2, 1024, 19.7),
        ((-350, -300), 1, 768, 19.9),
        ((-200, -400), 1, 768, 19.9),
    ]:
        d2 = (x + 500.0) ** 2 + (y + 500.0) ** 2 + 150.0**2
        rate = bandwidth * math.log2(1.0 + 0.1 * 1e-5 / d2 / 1e-13)
        out.append(8 * 3 * side**2 * m / rate + 10.0 / speed + 0.1)
    return out


def solve_json(args: list[str], capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    main(["solve", *args, "--json"])
    out, err = capsys.readouterr()
    assert err == ""
    return json.loads(out)


def test_solve_json_keys_and_numbers(capsys: pytest.CaptureFixture[str]) -> None:
    out = solve_json([str(SCENARIO_DIR / "dist-i.yaml")], capsys)
    assert {"tau_s", "objective", "sum_power_w", "users"} <= set(out)
    assert len(out["users"]) == 4
    for user in out["users"]:
        assert {"resolution", "power_w", "latency_s"} <= set(user)
    assert [u["resolution"] for u in out["users"]] == [1024, 1024, 768, 768]
    assert [u["power_w"] for u in out["users"]] == [0.1] * 4
    lat = hand_latencies_dist_i()
    assert [u["latency_s"] for u in out["users"]] == pytest.approx(lat, rel=1e-12)
    assert out["tau_s"] == pytest.approx(max(lat), rel=1e-12)
    assert out["objective"] == pytest.approx(max(lat), rel=1e-12)  # zeta = 0 in the file
    assert out["sum_power_w"] == pytest.approx(0.4, rel=1e-12)


def test_bandwidth_override_by_hand(capsys: pytest.CaptureFixture[str]) -> None:
    out = solve_json(["dist-i", "--bandwidth-hz", "2e6"], capsys)
    assert out["tau_s"] == pytest.approx(max(hand_latencies_dist_i(2e6)), rel=1e-12)


def test_zeta_sweep_trades_power_for_latency(capsys: pytest.CaptureFixture[str]) -> None:
    sweep = [
        solve_json([str(SCENARIO_DIR / "dist-i.yaml"), "--zeta", str(z), "--bandwidth-hz", "2e6"], capsys)
        for z in range(100, 1001, 100)
    ]
    powers = [s["sum_power_w"] for s in sweep]
    taus = [s["tau_s"] for s in sweep]
    assert all(a > b for a, b in zip(powers, powers[1:])), powers
    assert all(a < b for a, b in zip(taus, taus[1:])), taus
    for z, s in zip(range(100, 1001, 100), sweep):
        assert s["objective"] == pytest.approx(s["tau_s"] + z * s["sum_power_w"], rel=1e-12)
        assert s["sum_power_w"] == pytest.approx(sum(u["power_w"] for u in s["users"]), rel=1e-12)
        assert all(0 < u["power_w"] < 0.1 for u in s["users"])
        # every user meets tau* exactly (all deadlines active at an interior optimum)
        assert [u["latency_s"] for u in s["users"]] == pytest.approx([s["tau_s"]] * 4, rel=1e-9)
    zero = solve_json(["dist-i", "--zeta", "0", "--bandwidth-hz", "2e6"], capsys)
    assert zero["sum_power_w"] == pytest.approx(0.4) and zero["tau_s"] < taus[0]


def test_exact_solver_from_the_command_line(capsys: pytest.CaptureFixture[str]) -> None:
    arpo_out = solve_json(["dist-ii", "--zeta", "300"], capsys)
    exact_out = solve_json(["dist-ii", "--zeta", "300", "--exact"], capsys)
    assert exact_out["objective"] == pytest.approx(arpo_out["objective"], rel=1e-12)
    assert [u["resolution"] for u in exact_out["users"]] == [u["resolution"] for u in arpo_out["users"]]


SOLVE_WITHOUT_TORCH = """
import json, sys
from laenet.cli import main
main(["solve", "dist-i", "--json"])
sys.stderr.write(json.dumps(sorted(m for m in sys.modules if m.split(".")[0] == "torch")))
"""


def test_solve_runs_without_importing_torch() -> None:
    # ARPO is numpy/scipy: a fresh process solves dist-i and has loaded no torch module at the end
    proc = subprocess.run(
        [sys.executable, "-c", SOLVE_WITHOUT_TORCH], capture_output=True, text=True, timeout=120, check=True
    )
    out = json.loads(proc.stdout)
    assert [u["latency_s"] for u in out["users"]] == pytest.approx(hand_latencies_dist_i(), rel=1e-12)
    assert json.loads(proc.stderr) == []


def test_solve_human_table(capsys: pytest.CaptureFixture[str]) -> None:
    main(["solve", "dist-i"])
    out, err = capsys.readouterr()
    assert err == "" and "tau*" in out and "1024" in out


def test_multi_batch_reports_every_batch(capsys: pytest.CaptureFixture[str]) -> None:
    out = solve_json(["multi-batch"], capsys)
    assert len(out["batches"]) == 3
    assert [len(b["users"]) for b in out["batches"]] == [3, 3, 3]
    assert out["tau_s"] == out["batches"][0]["tau_s"]


def test_scenario_file_round_trip_keeps_defaults(tmp_path: Path) -> None:
    # a scenario that gives only users gets the defaults of docs/scenario.md everywhere else
    path = tmp_path / "minimal.yaml"
    path.write_text(yaml.safe_dump({"users": [{"position": [0, 0, 0]}]}))
    sc = load_scenario(path)
    assert sc.uav.start == (-500.0, -500.0, 150.0) and sc.channel.beta0_db == -50.0
    assert sc.channel.noise_dbm == -100.0 and sc.channel.fading == "rayleigh" and sc.vlm.output_tokens == 10.0
    assert sc.users is not None and sc.users[0].min_accuracy == 0.60 and sc.users[0].queries == 1
    # and a copy of a built-in stays equal after a dump/load cycle
    data = copy.deepcopy(base())
    (tmp_path / "copy.yaml").write_text(yaml.safe_dump(data))
    assert load_scenario(tmp_path / "copy.yaml") == load_scenario("dist-i")


def test_compression_ratio_is_a_profile_with_smaller_payloads(tmp_path: Path) -> None:
    """``vlm.compression_ratio: c`` gives what a profile file with every payload divided by c gives (ARPO and
    the evaluated gh episodes), and 1 is the raw profile itself."""
    raw = load_scenario("dist-i")
    assert raw.vlm.compression_ratio == 1.0 and raw.profile() == load_profile(raw.vlm.profile)
    table = load_profile(raw.vlm.profile)
    rows = "\n".join(
        f"{int(s)},{a},{v},{d / 8.0}"
        for s, a, v, d in zip(table.side, table.accuracy, table.tokens_per_s, table.payload_bytes)
    )
    (tmp_path / "eighth.csv").write_text("side,accuracy,tokens_per_s,payload_bytes\n" + rows + "\n")
    by_file = raw.with_updates(
        vlm={**raw.vlm.model_dump(), "profile": str(tmp_path / "eighth.csv")}, objective={"zeta": 100.0}
    )
    by_ratio = raw.with_updates(vlm={**raw.vlm.model_dump(), "compression_ratio": 8.0}, objective={"zeta": 100.0})
    assert np.array_equal(by_ratio.profile().payload_bytes, by_file.profile().payload_bytes)
    results = [evaluate_policy(sc, make_policy("gh", sc), episodes=4) for sc in (by_file, by_ratio, raw)]
    assert np.array_equal(results[0].objective, results[1].objective)
    assert results[1].latency_mean_s < results[2].latency_mean_s
