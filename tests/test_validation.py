"""Bad input never crashes nor is silently accepted: every class of mistake in a scenario file, a VLM table or a
flag ends in exit status 2 with exactly one line per problem on stderr, no traceback, within a time and a
memory bound; close matches are suggested; Gymnasium registration and observation bounds."""

from __future__ import annotations

import argparse
import math
import resource
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import pytest
import yaml
from cli_runner import run_cli
from gymnasium.utils.env_checker import check_env

from laenet.cli import build_parser
from laenet.commands.common import Bounded
from laenet.env.gym_env import UAVInferenceEnv
from laenet.files import MAX_INPUT_BYTES
from laenet.model.scenario import Channel

REPO = Path(__file__).resolve().parents[1]
MEMORY_LIMIT = 2 * 1024**3  # address space of a CLI run that must fail fast (the bomb took 3 GB before)
TIME_LIMIT_S = 20  # generous on a loaded machine; the point is "not 30 s at 3 GB"


def base(name: str = "dist-i") -> dict[str, Any]:
    return yaml.safe_load((REPO / "scenarios" / f"{name}.yaml").read_text())


def assert_error_lines(err: str, count: int = 1, *needles: str) -> None:
    lines = err.splitlines()
    assert err.endswith("\n") and len(lines) == count, f"expected {count} line(s) on stderr, got {err!r}"
    assert all(line.startswith("laenet: error: ") for line in lines), err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err, f"{needle!r} missing from {err!r}"


def limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def run_bounded(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    """The CLI in a fresh process with at most MEMORY_LIMIT of address space and TIME_LIMIT_S of time."""
    return subprocess.run(
        [sys.executable, "-m", "laenet.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=TIME_LIMIT_S,
        preexec_fn=limit_memory,
    )


# --------------------------------------------------------------------------------------------------
# One of every class, in a real process with a memory and a time bound
# --------------------------------------------------------------------------------------------------


def alias_bomb() -> str:
    """24 KB of YAML that expands to 9**8 = 43 M users through aliases."""
    lines = ["u0: &u0 [{position: [0, 0, 0]}, {position: [0, 0, 0]}, {position: [0, 0, 0]}]"]
    lines += [f"u{i}: &u{i} [" + ", ".join([f"*u{i - 1}"] * 9) + "]" for i in range(1, 9)]
    return "\n".join(lines) + "\nusers: *u8\n"


def scenario_text(path: list[str | int], value: Any, name: str = "dist-i") -> str:
    data = base(name)
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return yaml.safe_dump(data)


FILE_CLASSES: dict[str, tuple[str | bytes, list[str]]] = {
    "nan": (scenario_text(["channel", "noise_dbm"], math.nan), ["channel.noise_dbm", "finite"]),
    "inf": (scenario_text(["slot_s"], math.inf), ["slot_s", "finite"]),
    "outside-area": (
        scenario_text(["users", 1, "position"], [50_000, 0, 0]),
        ["users[1].position", "outside the area"],
    ),
    "duplicate-key": ((REPO / "scenarios" / "dist-i.yaml").read_text() + "slot_s: 2.0\n", ["duplicate key 'slot_s'"]),
    "alias-bomb": (alias_bomb(), ["aliases", "not accepted"]),
    "binary": (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(range(256)) * 4, ["not a UTF-8 text file"]),
    "oversized": ("users:\n" + "  - {position: [0, 0, 0]}\n" * (MAX_INPUT_BYTES // 24 + 1), ["larger than 10 MB"]),
    "deep-nesting": ("users: " + "[" * 50_000 + "]" * 50_000 + "\n", ["line 1"]),
    "too-many-values": ("users:\n" + "  - {position: [0, 0, 0], queries: 1}\n" * 20_000, ["more than 100000"]),
}

FLAG_CLASSES: dict[str, tuple[list[str], list[str]]] = {
    "episodes": (["evaluate", "dist-i", "--policy", "gh", "--episodes", "1000000000"], ["--episodes", "100000"]),
    "envs": (["train", "dist-i", "--reward", "bottleneck", "--out", "run", "--envs", "1000000000"], ["--envs"]),
    "seed-64-bit": (["evaluate", "dist-i", "--policy", "gh", "--seed", "18446744073709551616"], ["--seed"]),
    "zeta-nan": (["solve", "dist-i", "--zeta", "nan"], ["--zeta", "finite"]),
    "zeta-inf": (["optimize-trajectory", "dist-i", "--zeta", "inf"], ["--zeta", "finite"]),
    "timeout-nan": (["design-reward", "dist-i", "--out", "d", "--train-timeout", "nan"], ["--train-timeout"]),
    "steps-huge": (
        ["train", "dist-i", "--reward", "bottleneck", "--out", "run", "--steps", "1e12"],
        ["--steps", "whole number"],
    ),
}


@pytest.mark.parametrize("name", sorted(FILE_CLASSES))
def test_every_class_of_bad_file_fails_fast_in_bounded_memory(name: str, tmp_path: Path) -> None:
    content, needles = FILE_CLASSES[name]
    path = tmp_path / f"{name}.yaml"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    proc = run_bounded(["solve", path.name, "--json"], tmp_path)
    assert proc.returncode == 2 and proc.stdout == ""
    assert_error_lines(proc.stderr, 1, path.name, *needles)


@pytest.mark.parametrize("name", sorted(FLAG_CLASSES))
def test_every_class_of_bad_flag_fails_fast_in_bounded_memory(name: str, tmp_path: Path) -> None:
    args, needles = FLAG_CLASSES[name]
    proc = run_bounded(args, tmp_path)
    assert proc.returncode == 2 and proc.stdout == ""
    assert_error_lines(proc.stderr, 1, *needles)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "args",
    [
        ["evaluate", "crowd.yaml", "--policy", "gh", "--episodes", "100000"],
        ["train", "crowd.yaml", "--reward", "bottleneck", "--out", "run", "--envs", "16384"],
    ],
)
def test_flags_within_limits_that_would_not_fit_in_memory_are_refused(args: list[str], tmp_path: Path) -> None:
    (tmp_path / "crowd.yaml").write_text(scenario_text(["num_users"], 1000, name="random"))
    proc = run_bounded(args, tmp_path)
    assert proc.returncode == 2
    assert_error_lines(proc.stderr, 1, args[-2], "GB for 1000 users")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["crowd.yaml"]


def test_a_character_device_is_capped_not_read_whole(tmp_path: Path) -> None:
    proc = run_bounded(["solve", "/dev/zero"], tmp_path)
    assert proc.returncode == 2
    assert_error_lines(proc.stderr, 1, "/dev/zero", "larger than 10 MB")


# --------------------------------------------------------------------------------------------------
# NaN and inf in every numeric field, in process
# --------------------------------------------------------------------------------------------------


def numeric_paths(node: Any, prefix: tuple[str | int, ...] = ()) -> list[tuple[str | int, ...]]:
    if isinstance(node, dict):
        return [p for key, value in node.items() for p in numeric_paths(value, (*prefix, key))]
    if isinstance(node, list):
        return [p for i, value in enumerate(node) for p in numeric_paths(value, (*prefix, i))]
    return [prefix] if isinstance(node, (int, float)) and not isinstance(node, bool) else []


def with_every_field(name: str) -> dict[str, Any]:
    """A built-in scenario with every optional numeric field written out (the channel's preset values too)."""
    data = base(name)
    data["channel"] = {**Channel().model_dump(), **data["channel"]}
    if name == "random":
        data["user_defaults"] = {
            "position": [0, 0, 0],
            "queries": 1,
            "min_accuracy": 0.6,
            "bandwidth_hz": 1e6,
            "max_power_w": 0.1,
            "downlink_s": 0.1,
        }
    return data


NUMERIC_FIELDS = [
    (name, path) for name in ("dist-i", "multi-batch", "random") for path in numeric_paths(with_every_field(name))
]


def loc(path: tuple[str | int, ...]) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else ("." if i else "") + p for i, p in enumerate(path))


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("name, path", NUMERIC_FIELDS, ids=[f"{n}:{loc(p)}" for n, p in NUMERIC_FIELDS])
def test_nan_or_inf_in_any_numeric_field_is_one_error_line(
    name: str,
    path: tuple[str | int, ...],
    value: float,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    data = with_every_field(name)
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(data))
    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli(capsys, "solve", "s.yaml", "--json")
    assert (code, out) == (2, "")
    assert_error_lines(err, 1, "s.yaml", loc(path), "finite")


# --------------------------------------------------------------------------------------------------
# Several errors, suggestions, warnings, tables
# --------------------------------------------------------------------------------------------------


def test_a_file_with_several_errors_lists_them_all(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    data = base()
    data["uav"]["max_speed_xy"] = math.inf
    data["channel"]["noise_dbm"] = math.nan
    data["users"][0]["bandwith_hz"] = 2e6
    data["users"][3]["queries"] = 0
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(data))
    monkeypatch.chdir(tmp_path)
    code, _, err = run_cli(capsys, "solve", "s.yaml")
    assert code == 2
    assert_error_lines(
        err,
        4,
        "s.yaml: uav.max_speed_xy",
        "s.yaml: channel.noise_dbm",
        "s.yaml: users[0]: unknown field 'bandwith_hz' (did you mean 'bandwidth_hz'?)",
        "s.yaml: users[3].queries",
    )


def test_every_user_outside_the_area_is_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    data = base("multi-batch")
    data["batches"][1][2]["position"] = [0, 50_000, 0]
    data["batches"][2][0]["position"] = [0, 0, 60]  # above the UAV's lowest altitude
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(data))
    monkeypatch.chdir(tmp_path)
    code, _, err = run_cli(capsys, "solve", "s.yaml")
    assert code == 2
    assert_error_lines(
        err, 2, "batches[1][2].position: (0, 50000) is outside the area", "batches[2][0].position: height 60 m"
    )


@pytest.mark.parametrize(
    "args, needle",
    [
        (["solve", "dist_ii"], "file not found (did you mean 'dist-ii'?)"),
        (["evaluate", "dist-i", "--policy", "hovr"], "unknown policy 'hovr' (did you mean 'hover'?)"),
        (["train", "dist-i", "--reward", "risk-aware", "--out", "r"], "(did you mean 'risk_aware'?)"),
    ],
)
def test_close_names_are_suggested(
    args: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    code, _, err = run_cli(capsys, *args)
    assert code == 2
    assert_error_lines(err, 1, needle)


def test_unknown_nested_field_suggests_the_closest(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    data = base("multi-batch")
    data["batches"][2][1]["max_power"] = 0.2
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(data))
    monkeypatch.chdir(tmp_path)
    code, _, err = run_cli(capsys, "solve", "s.yaml")
    assert code == 2
    assert_error_lines(err, 1, "batches[2][1]: unknown field 'max_power' (did you mean 'max_power_w'?)")


def test_a_horizon_too_short_at_full_power_warns_and_names_the_users(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # dist-i at full power from the start: users 0 and 1 need 13.7 and 15.1 s, users 2 and 3 less than 7 s
    (tmp_path / "s.yaml").write_text(scenario_text(["horizon_slots"], 10))
    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli(capsys, "solve", "s.yaml", "--json")
    assert code == 0 and out
    assert err.count("\n") == 1 and err.startswith("laenet: warning: s.yaml: user 0 (13.7 s), user 1 (15.1 s) ")
    assert "user 2" not in err and "10 slots x 1 s" in err
    code, _, err = run_cli(capsys, "solve", "dist-i", "--json")
    assert code == 0 and err == ""


TABLE = "side,accuracy,tokens_per_s,payload_bytes\n384,0.6,23.8,442368\n768,0.7,19.9,1769472\n"


@pytest.mark.parametrize(
    "table, suffix, count, needles",
    [
        (TABLE.replace("19.9", "nan"), ".csv", 1, ["row 1: tokens_per_s = 'nan' is not a finite number"]),
        (
            TABLE.replace("0.6,", "inf,").replace("1769472", "-1"),
            ".csv",
            2,
            ["row 0: accuracy = 'inf' is not a finite number", "row 1: payload_bytes = -1 must be positive"],
        ),
        (
            "resolutions:\n  - {side: 384, accuracy: 0.6, tokens_per_s: 20, payload_bytes: 442368, side: 512}\n",
            ".yaml",
            1,
            ["duplicate key 'side'"],
        ),
        (
            "resolutions:\n  - {side: 384, acuracy: 0.6, tokens_per_s: 20, payload_bytes: 442368}\n",
            ".yaml",
            2,
            ["row 0 lacks accuracy", "row 0: unknown column 'acuracy' (did you mean 'accuracy'?)"],
        ),
    ],
)
def test_bad_vlm_tables_list_every_problem(
    table: str,
    suffix: str,
    count: int,
    needles: list[str],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    (tmp_path / f"table{suffix}").write_text(table)
    (tmp_path / "s.yaml").write_text(scenario_text(["vlm", "profile"], f"table{suffix}"))
    monkeypatch.chdir(tmp_path)
    code, _, err = run_cli(capsys, "solve", "s.yaml")
    assert code == 2
    assert_error_lines(err, count, "s.yaml: vlm.profile:", *needles)


# --------------------------------------------------------------------------------------------------
# Every numeric flag at its limits and past them
# --------------------------------------------------------------------------------------------------

COMMAND_ARGS = {
    "solve": ["dist-i"],
    "evaluate": ["dist-i", "--policy", "gh"],
    "train": ["dist-i", "--out", "run"],
    "design-reward": ["dist-i", "--out", "d"],
    "optimize-trajectory": ["dist-i"],
    "reproduce": ["--out", "r"],
    "sweep": ["dist-i", "--methods", "gh", "--out", "s"],
}


def numeric_flags() -> list[tuple[str, str, Bounded]]:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    flags = []
    for command, parser in sub.choices.items():
        for action in parser._actions:
            assert action.type not in (int, float), f"{command} {action.option_strings}: unchecked number"
            if isinstance(action.type, Bounded):
                flags.append((command, action.option_strings[-1], action.type))
    return flags


FLAGS = numeric_flags()


def test_every_command_has_its_numeric_flags_checked() -> None:
    assert {command for command, _, _ in FLAGS} == set(COMMAND_ARGS)
    assert len(FLAGS) >= 25


def limits(kind: Bounded) -> tuple[list[str], list[str]]:
    """Values at the limits (accepted) and just past them, or not finite (refused)."""
    if kind.kind is int:
        return [str(kind.low), str(kind.high)], [str(kind.low - 1), str(kind.high + 1), "1.5", "nan"]
    inside = [str(kind.low) if not kind.low_open else str(np.nextafter(kind.low, math.inf))]
    outside = [str(np.nextafter(kind.low, -math.inf)), "nan", "inf", "-inf"] + (
        [str(kind.low)] if kind.low_open else []
    )
    if math.isfinite(kind.high):
        inside.append(str(kind.high))
        outside.append(str(np.nextafter(kind.high, math.inf)))
    return inside, outside


@pytest.mark.parametrize("command, flag, kind", FLAGS, ids=[f"{c} {f}" for c, f, _ in FLAGS])
def test_numeric_flag_limits(
    command: str,
    flag: str,
    kind: Bounded,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    inside, outside = limits(kind)
    parser = build_parser()
    for value in inside:  # parsed, so the limits hold
        args = parser.parse_args([command, *COMMAND_ARGS[command], f"{flag}={value}"])
        assert getattr(args, flag.lstrip("-").replace("-", "_")) == kind.kind(value)
    monkeypatch.chdir(tmp_path)
    for value in outside:
        code, out, err = run_cli(capsys, command, *COMMAND_ARGS[command], f"{flag}={value}")
        assert (code, out) == (2, "")
        assert_error_lines(err, 1, flag)
    assert list(tmp_path.iterdir()) == []


def test_the_limits_are_in_the_help(capsys: pytest.CaptureFixture[str]) -> None:
    for command, flag, kind in FLAGS:
        code, out, _ = run_cli(capsys, command, "--help")
        text = " ".join(out.split())
        assert code == 0 and str(kind) in text, (command, flag, str(kind))


# --------------------------------------------------------------------------------------------------
# Gymnasium: registration on `import laenet.env`, finite observation bounds
# --------------------------------------------------------------------------------------------------


def test_import_laenet_env_registers_the_env_and_import_laenet_imports_neither_torch_nor_gymnasium() -> None:
    code = (
        "import sys, laenet\n"
        "assert 'torch' not in sys.modules and 'gymnasium' not in sys.modules\n"
        "import gymnasium\n"
        "env = gymnasium.make('laenet.env:laenet/UAVInference-v0', scenario='dist-ii')\n"  # imports laenet.env
        "print(env.reset(seed=3)[0].shape)\n"
        "print(gymnasium.make(laenet.ENV_ID, scenario='dist-ii').reset(seed=3)[0].shape)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "(29,)\n(29,)\n"


@pytest.mark.parametrize("scenario", ["dist-i", "random", "multi-batch"])
def test_observations_lie_in_finite_bounds_and_check_env_is_silent(scenario: str) -> None:
    env = UAVInferenceEnv(scenario)
    space = env.observation_space
    assert np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=True)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    for _ in range(120):
        assert space.contains(obs), obs
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 3).astype(np.float32))
        if terminated or truncated:
            assert space.contains(obs)
            obs, _ = env.reset()
    assert gymnasium.spec("laenet/UAVInference-v0").entry_point == "laenet.env.gym_env:UAVInferenceEnv"
